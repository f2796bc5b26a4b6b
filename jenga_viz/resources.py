"""Where the shipped files are: the trained agents (``checkpoints/``) and the page's textures (``static/``).

A wheel carries both folders inside the package, as ``jenga_viz/checkpoints`` and
``jenga_viz/static`` (pyproject.toml's ``sources``), and :func:`shipped_dir` finds them
there through :mod:`importlib.resources`. A source checkout or an editable install has no
such folders in the package: there they are the repository's top-level ``checkpoints/`` and
``static/``, beside ``jenga_viz/``. ``$JENGA_VIZ_CHECKPOINTS`` overrides the first
(:func:`jenga_viz.agent.api.checkpoint_dir`).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["SHIPPED", "shipped_dir"]

#: The folders the package ships beside its code.
SHIPPED = ("checkpoints", "static")


def shipped_dir(name: str) -> Path:
    """The folder ``name`` (one of :data:`SHIPPED`): inside the installed package, else the checkout's.

    Only the folder is looked up: a missing or damaged file in it is reported by whoever
    opens it, naming that file.
    """
    if name not in SHIPPED:
        raise ValueError(f"no shipped folder {name!r}: choose one of {', '.join(SHIPPED)}")
    packaged = resources.files(__package__).joinpath(name)
    if isinstance(packaged, Path) and packaged.is_dir():  # installed from a wheel (unzipped, as pip does)
        return packaged
    return Path(__file__).resolve().parent.parent / name  # the checkout: the repository's top level
