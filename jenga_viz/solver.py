"""Exact solver for Jenga under the ``"zwick"`` stability model, from any position.

Two questions, answered by exhaustive search with memoisation:

* :func:`max_moves` -- the most moves one player can still make without toppling;
* :func:`mover_wins` -- whether the player to move wins the two-player game, in which
  whoever topples the tower, or is left with only toppling moves, loses.

:func:`analyse` also names the moves of the actual tower that achieve each, and
:func:`solve_levels` answers both for a fresh tower of ``n`` levels.

Why an abstract state is enough
-------------------------------
Searching :class:`~jenga_viz.tower.Tower` objects directly is exponential. But under
zwick a level's future depends only on its own pattern: a takeable level's safe moves
turn it into another pattern, and no other level is affected. So patterns that lead
to the same *set* of futures are interchangeable. The solver asks ``Tower.play`` what
every removal does to every standing pattern (:func:`pattern_classes`), groups
patterns into classes by the futures they offer, and drops the classes with no safe
move at all (under zwick, ``101`` and ``010``: every removal from them topples).
What is left is the state

    (count of takeable levels per live class, blocks on the top level,
     class of the level under an unfinished top)

-- the level under an unfinished top joins the takeable levels when the top fills.
The transitions between these states are checked against ``Tower.play`` move by move
in ``tests/test_solver.py``; the results against a brute-force search over real towers.

Nothing here is a table or a formula: every number is the result of a search.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Iterator

from jenga_viz.tower import FULL, Move, Tower

__all__ = [
    "Analysis",
    "AbstractState",
    "PatternClasses",
    "abstract_state",
    "analyse",
    "max_moves",
    "mover_wins",
    "pattern_classes",
    "solve_levels",
    "successors",
]

#: Class index of patterns with no safe removal (never worth a move again).
DEAD = -1

#: ``(counts per live class, blocks on top, class of the level under an unfinished top)``.
#: When the top is full the third field is :data:`DEAD` (the level under it is takeable
#: and already counted).
AbstractState = tuple[tuple[int, ...], int, int]


@dataclass(frozen=True)
class PatternClasses:
    """Level patterns grouped by the futures they offer, as learned from ``Tower.play``.

    ``of_pattern[p]`` is the class index of pattern ``p`` (:data:`DEAD` when no
    removal from it is safe); ``moves[c]`` lists, for live class ``c``, the class each
    safe removal leaves behind (one entry per distinct outcome).
    """

    of_pattern: tuple[int, ...]
    moves: tuple[tuple[int, ...], ...]
    #: A representative pattern of each live class (for messages and tests).
    representative: tuple[int, ...]

    @property
    def live(self) -> int:
        return len(self.moves)


def _probe(pattern: int, slot: int) -> Tower:
    """What ``Tower.play`` makes of taking ``slot`` from a takeable level of ``pattern``.

    The level sits at the bottom of a tower with two full levels above it, so it is
    takeable and nothing else can fall.
    """
    return Tower((pattern, FULL, FULL), "zwick").play((0, slot))


@lru_cache(maxsize=None)
def pattern_classes() -> PatternClasses:
    """Group the standing level patterns by what their removals lead to under zwick."""
    # outcome[p]: the patterns the safe removals from p leave (toppling ones dropped).
    outcome: dict[int, frozenset[int]] = {}
    for p in range(8):
        after = []
        for s in range(3):
            if p >> s & 1:
                t = _probe(p, s)
                if not t.collapsed:
                    after.append(t.levels[0])
        outcome[p] = frozenset(after)
    # A pattern's signature is the set of its outcomes' signatures: patterns with equal
    # signatures have identical game trees. Removal strictly lowers the block count, so
    # computing in order of block count reaches every outcome first.
    signature: dict[int, frozenset] = {}
    for p in sorted(range(8), key=int.bit_count):
        signature[p] = frozenset(signature[q] for q in outcome[p])
    dead_sig = frozenset()
    live_sigs: list[frozenset] = []
    for p in sorted(range(8), key=int.bit_count):
        if signature[p] != dead_sig and signature[p] not in live_sigs:
            live_sigs.append(signature[p])
    index = {sig: i for i, sig in enumerate(live_sigs)}
    of_pattern = tuple(index.get(signature[p], DEAD) for p in range(8))
    representative = tuple(next(p for p in range(8) if of_pattern[p] == c) for c in range(len(live_sigs)))
    # Equal signatures mean equal outcome classes, so any representative will do.
    moves = tuple(tuple(sorted({of_pattern[q] for q in outcome[rep]})) for rep in representative)
    return PatternClasses(of_pattern, moves, representative)


def _require_zwick(tower: Tower) -> None:
    if not isinstance(tower, Tower):
        raise ValueError(f"the solver takes a Tower, got {type(tower).__name__}")
    if tower.stability != "zwick":
        raise ValueError(f"the exact solver handles the zwick stability model only, not {tower.stability!r}: "
                         f"build the tower with stability='zwick'")
    if tower.collapsed:
        raise ValueError("the tower has collapsed: the game is over, there is nothing left to solve")


def abstract_state(tower: Tower) -> AbstractState:
    """The solver's state for ``tower`` (see the module docstring); zwick only."""
    _require_zwick(tower)
    classes = pattern_classes()
    counts = [0] * classes.live
    for k in tower.takeable_levels:
        c = classes.of_pattern[tower.levels[k]]
        if c != DEAD:
            counts[c] += 1
    top_blocks = tower.levels[-1].bit_count()
    under = DEAD
    if not tower.top_complete and tower.highest_completed >= 0:
        # Not takeable yet, but it will be once the top fills.
        under = classes.of_pattern[tower.levels[tower.highest_completed]]
    return tuple(counts), top_blocks, under


def successors(state: AbstractState) -> Iterator[AbstractState]:
    """Every distinct state one safe move leads to (none: the mover has only toppling moves)."""
    counts, top_blocks, under = state
    classes = pattern_classes()
    full_class = classes.of_pattern[FULL]
    seen: set[AbstractState] = set()
    for c, n in enumerate(counts):
        if not n:
            continue
        for after in classes.moves[c]:
            new = list(counts)
            new[c] -= 1
            if after != DEAD:
                new[after] += 1
            # The block goes on top: a full top starts a new level and becomes the
            # level under it; a top that fills lets the level under it be taken.
            if top_blocks == 3:
                nxt = (tuple(new), 1, full_class)
            elif top_blocks == 2:
                if under != DEAD:
                    new[under] += 1
                nxt = (tuple(new), 3, DEAD)
            else:
                nxt = (tuple(new), top_blocks + 1, under)
            if nxt not in seen:
                seen.add(nxt)
                yield nxt


#: state -> (max_moves, mover_wins); shared by every call, positions recur across towers.
_memo: dict[AbstractState, tuple[int, bool]] = {}


def _value(state: AbstractState) -> tuple[int, bool]:
    """``(max moves, mover wins)`` of ``state``, by depth-first search.

    Iterative rather than recursive so towers of any height fit Python's stack.
    """
    memo = _memo
    if state in memo:
        return memo[state]
    on_path: set[AbstractState] = {state}
    stack: list[tuple[AbstractState, list[AbstractState]]] = [(state, list(successors(state)))]
    while stack:
        node, children = stack[-1]
        pending = next((ch for ch in children if ch not in memo), None)
        if pending is not None:
            if pending in on_path:  # cannot happen: every move adds a block to the top
                raise RuntimeError(f"solver found a cycle through {pending}")
            on_path.add(pending)
            stack.append((pending, list(successors(pending))))
            continue
        stack.pop()
        on_path.discard(node)
        if children:
            best = 1 + max(memo[ch][0] for ch in children)
            wins = any(not memo[ch][1] for ch in children)
        else:
            best, wins = 0, False
        memo[node] = (best, wins)
    return memo[state]


def max_moves(tower: Tower) -> int:
    """The most moves one player can still make from ``tower`` without toppling it."""
    return _value(abstract_state(tower))[0]


def mover_wins(tower: Tower) -> bool:
    """Whether the player to move wins with perfect play.

    Two players alternate; whoever topples the tower, or has only toppling moves left,
    loses.
    """
    return _value(abstract_state(tower))[1]


@dataclass(frozen=True)
class Analysis:
    """The solver's verdict on one position; moves are ``(level, slot)`` of the actual tower."""

    #: Most moves one player can still make without toppling.
    max_moves: int
    #: Whether the player to move wins the two-player game.
    mover_wins: bool
    #: Legal moves that leave the tower standing.
    safe_moves: list[Move]
    #: Safe moves after which ``max_moves - 1`` moves are still possible (every optimal first move).
    longest_moves: list[Move]
    #: Safe moves after which the opponent loses (empty when the mover loses).
    winning_moves: list[Move]

    def to_json(self) -> dict:
        """Plain JSON types, moves as ``[level, slot]`` lists."""
        return {
            "max_moves": self.max_moves,
            "mover_wins": self.mover_wins,
            "safe_moves": [list(m) for m in self.safe_moves],
            "longest_moves": [list(m) for m in self.longest_moves],
            "winning_moves": [list(m) for m in self.winning_moves],
        }


def analyse(tower: Tower) -> Analysis:
    """Solve ``tower`` and name every move achieving the optimum and every winning move."""
    best, wins = _value(abstract_state(tower))
    safe = tower.safe_moves()
    # Ask Tower what each concrete move does, then look the result up.
    after = {m: _value(abstract_state(tower.play(m))) for m in safe}
    longest = [m for m in safe if after[m][0] == best - 1]
    winning = [m for m in safe if not after[m][1]]
    return Analysis(best, wins, safe, longest, winning)


def solve_levels(n: int) -> dict[str, bool | int]:
    """``{"first_player_wins", "max_moves"}`` for a fresh tower of ``n`` full levels."""
    best, wins = _value(abstract_state(Tower.initial(n)))
    return {"first_player_wins": wins, "max_moves": best}
