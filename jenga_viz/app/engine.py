"""Which backend moves a game's blocks: pybullet in a child process, or the rules view.

Kept apart from ``backends`` (the backends themselves) and ``physics_process`` (the child
process), which builds on ``backends``: choosing between them here keeps the imports
one-way.
"""

from __future__ import annotations

from jenga_viz.app.backends import PHYSICS, RULES, Backend, RulesBackend
from jenga_viz.extraction import Extraction
from jenga_viz.tower import Tower

__all__ = ["make_backend", "physics_available"]


def physics_available() -> str | None:
    """``None`` when pybullet games can be made, else why not."""
    try:
        import jenga_viz.physics  # noqa: F401
    except ImportError as exc:
        return f"the physics module is not available ({exc})"
    return None


def make_backend(kind: str, tower: Tower, extraction: Extraction = Extraction.TELEPORT, seed: int = 0) -> Backend:
    """A backend of ``kind`` (``"pybullet"`` or ``"rules"``) mirroring ``tower``, taking blocks out by ``extraction``."""
    if kind == PHYSICS:
        # In a child process: pybullet holds the GIL while it steps (see physics_process).
        from jenga_viz.app.physics_process import ProcessPhysicsBackend

        return ProcessPhysicsBackend(tower, extraction, seed)
    if kind == RULES:
        return RulesBackend(tower, extraction=extraction)
    raise ValueError(f"unknown physics {kind!r}: choose pybullet or rules")
