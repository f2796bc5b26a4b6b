"""The physics-checked agent: the network's best move that the physics preview says stands.

The seed checked each move in a local simulation before making it; here the check is the
real simulator. The network ranks the legal moves; :meth:`PhysicsTower.preview` plays the
top few (in parallel copies of the world) and the first that neither topples the tower
nor, in careful push mode, is abandoned is played. The agent knows nothing of the
physics beyond that verdict: the preview answers, the agent reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Protocol

if TYPE_CHECKING:
    from ..physics import MovePreview, PhysicsTower
    from ..tower import Move, Tower

#: How many of the network's choices are previewed at a time (one round per core pair).
TOP = 4


class RatesMoves(Protocol):
    """Anything that gives the Q-value of every legal move of a tower (an :class:`~jenga_viz.agent.api.Agent`)."""

    def q_values(self, tower: "Tower") -> dict["Move", float]: ...


@dataclass(frozen=True)
class CheckedChoice:
    """The move to play and why: ``overruled`` when the network's first choice was previewed to fail."""

    move: "Move"
    first_choice: "Move"
    overruled: bool
    previews: dict["Move", "MovePreview"]
    rank: int

    def status(self) -> str:
        """One line for the page: what the check did."""
        if not self.overruled:
            return f"The physics check agreed with the network's first choice {self.move}."
        why = self.previews[self.first_choice]
        what = "would be abandoned (tight block)" if why.abandoned and not why.collapsed else "would topple the tower"
        return (f"The physics check overruled the network: its first choice {self.first_choice} {what}; "
                f"playing its choice no. {self.rank + 1}, {self.move}.")


def fails(preview: "MovePreview") -> bool:
    """A previewed move the checked agent will not play: it topples, is abandoned, or could not be previewed."""
    return preview.collapsed or preview.abandoned or preview.error is not None


def checked_move(agent: RatesMoves, tower: "PhysicsTower", mode: Literal["teleport", "push"] = "teleport",
                 careful: bool = False, top: int = TOP, exclude: frozenset["Move"] = frozenset()) -> CheckedChoice:
    """The highest-ranked legal move (not in ``exclude``) whose preview stands; see the module docstring.

    The network's choices are previewed ``top`` at a time, best first. When every legal
    move fails its preview the network's first choice is played (nothing better exists).
    Raises ``ValueError`` when the tower has no legal move or is collapsed.
    """
    q = agent.q_values(tower.tower)
    ranked = [m for m, _ in sorted(q.items(), key=lambda kv: -kv[1]) if m not in exclude]
    if not ranked:
        raise ValueError("no legal move to check: the game is over")
    previews: dict[Move, MovePreview] = {}
    for start in range(0, len(ranked), top):
        batch = ranked[start:start + top]
        previews.update(tower.preview(batch, mode=mode, careful=careful))
        for rank, move in enumerate(ranked[:start + len(batch)]):
            if not fails(previews[move]):
                return CheckedChoice(move, ranked[0], rank > 0, previews, rank)
    return CheckedChoice(ranked[0], ranked[0], False, previews, 0)
