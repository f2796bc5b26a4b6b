"""Where solo games start: the fresh tower, or a reachable position off the fresh tower's line.

A user of the page pulls a few blocks, then asks the agent; an agent that knows the game
must play the optimum from there too. A *random reachable position* of ``levels`` levels is
a fresh tower after ``k`` random moves that stand (uniform over the safe moves, one at a
time, each checked by :meth:`Tower.play`), with ``k`` drawn uniformly from
``1 .. max_prefix(levels)``; the walk stops early rather than end the game, so the position
still holds a safe move. Every position is
produced by legal moves from the fresh tower, so it is reachable by construction, and the
same seed gives the same positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jenga_viz.tower import Tower

__all__ = ["RandomStart", "max_prefix", "random_start", "random_starts"]


def max_prefix(levels: int) -> int:
    """The most random moves before a position: ``6 * levels - 12``, two short of the fresh
    tower's optimum ``6 * levels - 10`` (at least 1)."""
    return max(1, 6 * int(levels) - 12)


@dataclass(frozen=True)
class RandomStart:
    """A reachable position and the moves that reached it from the fresh tower."""

    tower: Tower
    moves: tuple[tuple[int, int], ...]

    @property
    def prefix(self) -> int:
        """Moves played from the fresh tower."""
        return len(self.moves)


def random_start(levels: int, rng: np.random.Generator, prefix: int | None = None,
                 stability: str = "zwick") -> RandomStart:
    """One random reachable position with a safe move left (see the module docstring).

    ``prefix``: the most random moves (default: drawn from ``1 .. max_prefix(levels)``). Random
    play wastes blocks, so a walk can run out of safe moves sooner: it stops at the last
    position that still has one (a walk never ends on a finished game).
    """
    k = int(rng.integers(1, max_prefix(levels) + 1)) if prefix is None else int(prefix)
    if k < 0:
        raise ValueError(f"prefix must be >= 0, got {k}")
    tower, moves = Tower.initial(levels, stability), []
    for _ in range(k):
        safe = tower.safe_moves()
        move = safe[int(rng.integers(len(safe)))]
        after = tower.play(move)
        if not after.has_safe_move():
            break
        tower = after
        moves.append(move)
    return RandomStart(tower, tuple(moves))


def random_starts(levels: int, count: int, seed: int, stability: str = "zwick") -> list[RandomStart]:
    """``count`` random reachable positions of ``levels`` levels, reproducible from ``seed``."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count must be a whole number >= 1, got {count!r}")
    rng = np.random.default_rng([int(seed), int(levels)])
    return [random_start(levels, rng, stability=stability) for _ in range(int(count))]
