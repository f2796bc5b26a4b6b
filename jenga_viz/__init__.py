"""jenga-viz: a Jenga AI playground (rules, solver, physics, DQN, web app).

``import jenga_viz`` loads the rules only (numpy): the environments, and with them
gymnasium and pettingzoo, load on first use of ``jenga_viz.JengaEnv`` /
``jenga_viz.versus_env`` or on ``import jenga_viz.envs``, which registers
``jenga_viz/Jenga-v0`` with Gymnasium. When gymnasium is already imported
(``import gymnasium, jenga_viz``) the registration happens at once, so
``gymnasium.make("jenga_viz/Jenga-v0")`` works as the README shows;
``gymnasium.make("jenga_viz.envs:jenga_viz/Jenga-v0")`` works whatever was imported.
"""

from __future__ import annotations

import sys
from typing import Any

from jenga_viz.tower import Tower, action_index, move_from_action

__all__ = ["Tower", "action_index", "move_from_action", "JengaEnv", "VersusEnv", "versus_env", "register_envs",
           "__version__"]
__version__ = "0.1.0"

_FROM_ENVS = ("JengaEnv", "VersusEnv", "versus_env", "register_envs")


def __getattr__(name: str) -> Any:
    """The environments, imported when first asked for (PEP 562)."""
    if name in _FROM_ENVS:
        from jenga_viz import envs

        return getattr(envs, name)
    raise AttributeError(f"module 'jenga_viz' has no attribute {name!r}")


if "gymnasium" in sys.modules:  # gymnasium is loaded already: registering costs nothing more
    from jenga_viz import envs as _envs  # noqa: F401  (importing it registers jenga_viz/Jenga-v0)
