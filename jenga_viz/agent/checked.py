"""The physics-checked agent: the network's best move that the physics preview says stands.

The seed checked each move in a local simulation before making it; here the check is the
real simulator. The network ranks the legal moves; :meth:`PhysicsTower.preview` plays the
top few (in parallel copies of the world) and the first that neither topples the tower
nor, in careful push mode, is abandoned is played. When no move stands, and a careful
push would only stop where the rest would topple, the agent is *stuck*: it never topples
the tower to move. It tries the best-ranked push that would only stop instead: that push
stops, the block is put back, and the tower is nudged, which can free another block; the
caller then checks again without it (``exclude``), until a move comes out or every push
has been tried (when only toppling moves are left besides those, ``exhausted`` tells the
caller to stop: the agent is stuck for good). The agent knows nothing of the physics beyond those verdicts: the
preview answers, the agent reads.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from ..physics import PhysicsTower
    from ..physics_preview import ExtractMode, MovePreview
    from ..tower import Move, Tower

#: How many of the network's choices are previewed at a time: one per core, so a round
#: costs one preview's wall time (the first choice usually stands, and the move waits for
#: the round). The move chosen does not depend on it: always the best-ranked that stands.
TOP = max(2, os.cpu_count() or 1)


class RatesMoves(Protocol):
    """Anything that gives the Q-value of every legal move of a tower (an :class:`~jenga_viz.agent.api.Agent`)."""

    def q_values(self, tower: "Tower") -> dict["Move", float]: ...


class Previews(Protocol):
    """A game whose moves can be previewed (the page's physics backend, or :func:`previewer`)."""

    @property
    def tower(self) -> "Tower": ...

    def preview(self, moves: list["Move"]) -> dict["Move", "MovePreview"]: ...


@dataclass(frozen=True)
class TowerPreviews:
    """:class:`Previews` for a :class:`~jenga_viz.physics.PhysicsTower`, moves played as ``mode`` (and ``careful``)."""

    physics: "PhysicsTower"
    mode: "ExtractMode" = "teleport"
    careful: bool = False

    @property
    def tower(self) -> "Tower":
        return self.physics.tower

    def preview(self, moves: list["Move"]) -> dict["Move", "MovePreview"]:
        return self.physics.preview(moves, mode=self.mode, careful=self.careful)


@dataclass(frozen=True)
class CheckedChoice:
    """The move to play and why: ``overruled`` when the network's first choice was previewed to fail.

    ``stuck``: no move stands, and ``move`` is the best-ranked careful push that would
    only stop (trying it nudges the tower: see the module docstring). ``exhausted``: only
    toppling moves are left besides the ``exclude``d (tried) ones: the agent stops there.
    """

    move: "Move"
    first_choice: "Move"
    overruled: bool
    previews: dict["Move", "MovePreview"]
    rank: int
    stuck: bool = False
    exhausted: bool = False

    def status(self) -> str:
        """One line for the page: what the check did."""
        if self.stuck:
            toppling = sum(p.collapsed for p in self.previews.values())
            stopping = sum(p.abandoned and not p.collapsed for p in self.previews.values())
            return (f"The physics check found no block that comes out cleanly ({stopping} careful pushes "
                    f"would stop at a tight block, {toppling} would topple the tower): the agent tried "
                    f"{self.move}, which would only stop.")
        if not self.overruled:
            return ""
        why = self.previews[self.first_choice]
        what = "would be abandoned (a tight block)" if why.abandoned and not why.collapsed else \
            "would topple the tower"
        return (f"The physics check overruled the network: its first choice {self.first_choice} {what}; "
                f"it played its choice no. {self.rank + 1}, {self.move}.")


def fails(preview: "MovePreview") -> bool:
    """A previewed move the checked agent will not play: it topples, is abandoned, or could not be previewed."""
    return preview.collapsed or preview.abandoned or preview.error is not None


def checked_move(agent: RatesMoves, game: Previews, top: int = TOP,
                 exclude: frozenset["Move"] | set["Move"] = frozenset()) -> CheckedChoice:
    """The highest-ranked legal move (not in ``exclude``) whose preview stands; see the module docstring.

    The network's choices are previewed ``top`` at a time, best first. When every legal
    move fails its preview: ``stuck``, with the best-ranked careful push that would only
    stop, if there is one; else the network's first choice (every move topples: nothing
    better exists). Raises ``ValueError`` when no legal move is left to choose from.
    """
    q = agent.q_values(game.tower)
    ranked = [m for m, _ in sorted(q.items(), key=lambda kv: -kv[1]) if m not in exclude]
    if not ranked:
        raise ValueError("no legal move is left to check")
    previews: dict[Move, MovePreview] = {}
    for start in range(0, len(ranked), top):
        batch = ranked[start:start + top]
        previews.update(game.preview(batch))
        for rank in range(start, start + len(batch)):
            if not fails(previews[ranked[rank]]):
                return CheckedChoice(ranked[rank], ranked[0], rank > 0, previews, rank)
    stops = [rank for rank, m in enumerate(ranked) if previews[m].abandoned and not previews[m].collapsed
             and previews[m].error is None]
    if stops:
        return CheckedChoice(ranked[stops[0]], ranked[0], False, previews, stops[0], stuck=True)
    return CheckedChoice(ranked[0], ranked[0], False, previews, 0, exhausted=bool(exclude))
