"""jenga-viz: a Jenga AI playground (rules, solver, physics, DQN, web app).

``import jenga_viz`` loads the rules only (numpy): the environments, and with them
gymnasium and pettingzoo, load on first use of ``jenga_viz.JengaEnv`` /
``jenga_viz.versus_env`` or on ``import jenga_viz.envs``. ``jenga_viz/Jenga-v0`` is
registered with Gymnasium whichever is imported first: at once when gymnasium is loaded
already, else the moment it is (:mod:`jenga_viz.registration`), so
``import jenga_viz, gymnasium; gymnasium.make("jenga_viz/Jenga-v0")`` works in any order.
"""

from __future__ import annotations

from typing import Any

from jenga_viz.registration import register_on_import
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


register_on_import()
