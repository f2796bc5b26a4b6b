"""The rules of Jenga: one exact, immutable definition every other part uses.

Conventions (see README "Rules"):

* A level is stored as a 3-bit pattern, bit ``s`` set when slot ``s`` holds a block.
  Level 0 is the bottom; odd levels are rotated 90 degrees.
* Layout notation (the seed's section 3.1): one group of three 0/1 digits per level,
  TOP level first, digit ``i`` being slot ``i``: ``"001 111 011 010 101"``.
* A move is ``(level, slot)``. A block may be taken from any level strictly below the
  highest completed level; the pulled block goes onto the unfinished top level, in the
  lowest free slot (order 0, 1, 2), a new level starting when the top is full.
* The tower must stand with the block in hand, and again once it is placed on top.

Stability models, chosen by name:

* ``"zwick"``: a level below the top left holding one side block (``100``/``001``), or
  empty, topples; everything else stands. Placing a block never topples.
* ``"com"``: the seed's local simulation (section 6.1.1). For every level below the
  top, the centre of mass of everything above it must lie over that level's support
  region, the convex hull of its blocks' footprints; a centre of mass exactly on the
  hull's edge counts as falling (it would tip at the slightest touch), and an empty
  level always fails.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Iterable, Literal, NamedTuple

import numpy as np

Move = tuple[int, int]
Stability = Literal["zwick", "com"]
STABILITY_MODELS: tuple[str, ...] = ("zwick", "com")

FULL = 0b111
#: Level patterns that topple under the zwick model (when below the top level).
ZWICK_TOPPLING = frozenset({0b000, 0b001, 0b100})
#: The seed's heuristic patterns, as bit patterns: [0,1,0] and [1,0,1].
PATTERN_CENTRE_ONLY = 0b010
PATTERN_SIDES_ONLY = 0b101
#: Two blocks with a side gap, layouts "110" and "011": besides a full level, the only
#: pattern with a removal the zwick model lets stand (its other side block).
PATTERN_SIDE_GAPS = (0b011, 0b110)
#: Pattern -> its three slots as 0/1 (one board row, digit ``s`` = slot ``s``): the one
#: pattern-to-bits table every encoding reads.
SLOT_BITS = np.array([[p >> s & 1 for s in range(3)] for p in range(8)], dtype=np.uint8)
SLOT_BITS.setflags(write=False)
_ROW_BYTES = [bytes(row) for row in SLOT_BITS]

_GROUP = re.compile(r"^[01]{3}$")


def pattern_to_digits(pattern: int) -> str:
    """``0b100`` (slot 2 only) -> ``"001"``: digit ``i`` is slot ``i``."""
    return "".join("1" if pattern >> s & 1 else "0" for s in range(3))


def digits_to_pattern(digits: str) -> int:
    """``"001"`` -> ``0b100``; the inverse of :func:`pattern_to_digits`."""
    return sum(1 << s for s, ch in enumerate(digits) if ch == "1")


def parse_layout(text: str) -> tuple[int, ...]:
    """Parse layout notation into level patterns, bottom level first.

    Raises ``ValueError`` naming the offending group for anything but groups of
    three 0/1 digits separated by whitespace.
    """
    if not isinstance(text, str):
        raise ValueError(f"layout must be a string, got {type(text).__name__}")
    groups = text.split()
    if not groups:
        raise ValueError("layout is empty: give one group of three 0/1 digits per level, top first, e.g. '111 111 111'")
    for i, group in enumerate(groups):
        if not _GROUP.match(group):
            bad = [ch for ch in group if ch not in "01"]
            if bad:
                why = f"digit {bad[0]!r} is not 0 or 1"
            else:
                why = f"it has {len(group)} digits, not 3"
            raise ValueError(f"layout group {i + 1} ({group!r}, counting from the top): {why}")
    return tuple(digits_to_pattern(g) for g in reversed(groups))


def format_layout(levels: Iterable[int]) -> str:
    """Level patterns (bottom first) -> layout notation (top first)."""
    return " ".join(pattern_to_digits(p) for p in reversed(tuple(levels)))


def h_max_for(initial_levels: int) -> int:
    """The seed's board height: ``3 * levels - 2`` (section 5.1)."""
    return 3 * initial_levels - 2


# --- stability models ---------------------------------------------------------------

def _zwick_failure(levels: tuple[int, ...]) -> str | None:
    for k, p in enumerate(levels[:-1]):
        if p in ZWICK_TOPPLING:
            return f"level {k} holds {'nothing' if p == 0 else 'one side block'} ({pattern_to_digits(p)})"
    return None


def _com_failure(levels: tuple[int, ...]) -> str | None:
    """Centre-of-mass check in exact integer arithmetic.

    Block centres sit at offset ``s - 1`` block widths across their level (x on even
    levels, y on odd ones), 0 along it. Level ``k``'s support spans
    ``[min_slot - 1.5, max_slot - 0.5]`` across; the centre of mass of the ``n`` blocks
    above must lie strictly inside it: ``(2*min - 3) * n < 2 * sum < (2*max - 1) * n``.
    """
    sum_x = sum_y = count = 0
    for k in range(len(levels) - 1, -1, -1):
        p = levels[k]
        if k < len(levels) - 1:
            if p == 0:
                return f"level {k} is empty"
            slots = [s for s in range(3) if p >> s & 1]
            total = sum_x if k % 2 == 0 else sum_y
            lo, hi = (2 * slots[0] - 3) * count, (2 * slots[-1] - 1) * count
            if not lo < 2 * total < hi:
                return (f"the centre of mass above level {k} lies outside its support "
                        f"({pattern_to_digits(p)})")
        for s in range(3):
            if p >> s & 1:
                if k % 2 == 0:
                    sum_x += s - 1
                else:
                    sum_y += s - 1
                count += 1
    return None


_FAILURE_CHECKS = {"zwick": _zwick_failure, "com": _com_failure}


def stability_failure(levels: tuple[int, ...], stability: str) -> str | None:
    """Why a tower of these level patterns cannot stand, or ``None`` if it stands."""
    try:
        return _FAILURE_CHECKS[stability](levels)
    except KeyError:
        raise ValueError(f"unknown stability model {stability!r}: choose one of {', '.join(STABILITY_MODELS)}") from None


def _zwick_stands_after_removal(pattern: int) -> bool:
    return pattern not in ZWICK_TOPPLING


# --- the tower ----------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Tower:
    """An immutable Jenga position.

    ``levels`` holds one 3-bit pattern per level, bottom first. ``collapsed`` is set on
    the tower returned by a move that toppled it; a collapsed tower has no legal moves.
    Build one with :meth:`initial` or :meth:`from_layout`.
    """

    levels: tuple[int, ...]
    stability: str = "zwick"
    collapsed: bool = False
    #: Why the tower fell (set with ``collapsed``).
    failure: str | None = field(default=None, compare=False)

    # construction ---------------------------------------------------------------
    @classmethod
    def initial(cls, levels: int, stability: str = "zwick") -> "Tower":
        """A fresh tower of ``levels`` full levels."""
        if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
            raise ValueError(f"levels must be a whole number >= 1, got {levels!r}")
        stability_failure((FULL,), stability)  # validates the model name
        return cls((FULL,) * levels, stability)

    @classmethod
    def from_layout(cls, text: str, stability: str = "zwick") -> "Tower":
        """A tower from layout notation; refuses text that is malformed or a tower that could not stand."""
        levels = parse_layout(text)
        if levels[-1] == 0:
            raise ValueError("layout's top level is empty: leave it out")
        why = stability_failure(levels, stability)
        if why is not None:
            raise ValueError(f"layout {text.strip()!r} could not stand under the {stability} model: {why}")
        return cls(levels, stability)

    # views ----------------------------------------------------------------------
    def layout(self) -> str:
        """Layout notation, top level first."""
        return format_layout(self.levels)

    def __str__(self) -> str:
        return self.layout() + (" (collapsed)" if self.collapsed else "")

    @property
    def height(self) -> int:
        """Number of levels, the unfinished top included."""
        return len(self.levels)

    @property
    def top(self) -> int:
        """Index of the top level."""
        return len(self.levels) - 1

    @property
    def block_count(self) -> int:
        return sum(p.bit_count() for p in self.levels)

    @property
    def initial_levels(self) -> int:
        """The starting height this many blocks make: ``ceil(blocks / 3)``."""
        return max(1, math.ceil(self.block_count / 3))

    @property
    def h_max(self) -> int:
        """The seed's board height for this tower: ``3 * initial_levels - 2``."""
        return h_max_for(self.initial_levels)

    @property
    def max_levels(self) -> int:
        """The most levels this tower can ever reach: ``max(height, blocks - 2)``.

        A move adds a level only on top of a full one, and a new level needs blocks from
        below, so a tower of ``b`` blocks never grows past ``b - 2`` levels. A board (or a
        network) of ``h`` rows can play this tower to the end iff ``max_levels <= h``.
        """
        return max(self.height, self.block_count - 2)

    @property
    def top_complete(self) -> bool:
        return self.levels[-1] == FULL

    @property
    def highest_completed(self) -> int:
        """The highest completed level: the top when full, else the one under it (-1 if none)."""
        return self.top if self.top_complete else self.top - 1

    @property
    def takeable_levels(self) -> range:
        """Levels blocks may be taken from: strictly below the highest completed level."""
        return range(0, max(0, self.highest_completed))

    def forbidden_reason(self, move: Move) -> str | None:
        """Why ``move`` is not a legal move here, or ``None`` if it is."""
        if self.collapsed:
            return "the tower has collapsed"
        why = move_shape_error(move)
        if why is not None:
            return why
        level, slot = move
        if not 0 <= slot <= 2:
            return f"slot {slot} is out of range: slots are 0, 1 and 2"
        if not 0 <= level <= self.top:
            return f"level {level} is out of range: this tower has levels 0 to {self.top}"
        if level == self.top:
            return f"level {level} is the top level"
        if level >= self.highest_completed:
            return f"level {level} is under the unfinished top level"
        if not self.levels[level] >> slot & 1:
            return f"there is no block at level {level}, slot {slot}"
        return None

    def is_legal(self, move: Move) -> bool:
        return self.forbidden_reason(move) is None

    def legal_moves(self) -> list[Move]:
        """Every rule-legal move, toppling ones included, bottom level first."""
        if self.collapsed:
            return []
        return [(k, s) for k in self.takeable_levels for s in range(3) if self.levels[k] >> s & 1]

    # moves ----------------------------------------------------------------------
    def play(self, move: Move) -> "Tower":
        """The tower after pulling ``move`` and placing it on top; ``ValueError`` if illegal."""
        why = self.forbidden_reason(move)
        if why is not None:
            raise ValueError(f"illegal move {tuple(move) if isinstance(move, (tuple, list)) else move}: {why}")
        level, slot = int(move[0]), int(move[1])
        levels = list(self.levels)
        levels[level] &= ~(1 << slot)
        # The tower must first stand with the block in hand.
        if self.stability == "zwick":
            if not _zwick_stands_after_removal(levels[level]):
                why = f"level {level} holds {'nothing' if levels[level] == 0 else 'one side block'} ({pattern_to_digits(levels[level])})"
                return Tower(tuple(levels), self.stability, True, why)
        else:
            why = stability_failure(tuple(levels), self.stability)
            if why is not None:
                return Tower(tuple(levels), self.stability, True, why)
        placed, _ = place_on_top(levels)
        if self.stability != "zwick":
            why = stability_failure(placed, self.stability)
            if why is not None:
                return Tower(placed, self.stability, True, why)
        return Tower(placed, self.stability)

    def safe_moves(self) -> list[Move]:
        """Legal moves that leave the tower standing."""
        if self.stability == "zwick":
            return [(k, s) for k, s in self.legal_moves()
                    if _zwick_stands_after_removal(self.levels[k] & ~(1 << s))]
        return [m for m in self.legal_moves() if not self.play(m).collapsed]

    def is_terminal(self) -> bool:
        """Whether the game is over here (OpenSpiel's ``is_terminal``, pgx's ``terminated``): the
        tower fell, or no legal move keeps it standing. Solo and two-player games end alike;
        what the end returns is :func:`solo_outcome`'s and :func:`versus_outcome`'s."""
        return not self.has_safe_move()

    def has_safe_move(self) -> bool:
        """Whether some legal move keeps the tower standing (the game can go on)."""
        if self.collapsed:
            return False
        if self.stability == "zwick":
            # Only a full level or a two-block level with a side gap has a safe removal.
            return any(self.levels[k] in _ZWICK_HAS_SAFE for k in self.takeable_levels)
        return any(not self.play(m).collapsed for m in self.legal_moves())

    # encodings ------------------------------------------------------------------
    def board(self, h_max: int | None = None) -> np.ndarray:
        """The seed's ``H_max x 3`` occupancy array (uint8); row ``i`` is level ``H_max - 1 - i``."""
        return levels_to_board(self.levels, self.h_max if h_max is None else h_max)

    @classmethod
    def from_board(cls, board: np.ndarray, stability: str = "zwick") -> "Tower":
        """Inverse of :meth:`board`: empty rows above the top are dropped."""
        arr = np.asarray(board)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise ValueError(f"board must have shape (H_max, 3), got {arr.shape}")
        try:
            binary = bool(np.isin(arr, (0, 1)).all())
        except TypeError:  # objects numpy cannot compare with numbers
            binary = False
        if not binary:
            raise ValueError("board entries must be 0 (no block) or 1 (a block)")
        levels = [digits_to_pattern("".join(str(int(v)) for v in row)) for row in arr[::-1]]
        while levels and levels[-1] == 0:
            levels.pop()
        if not levels:
            raise ValueError("board is empty")
        return cls.from_layout(format_layout(levels), stability)

    def action_mask(self, h_max: int | None = None) -> np.ndarray:
        """Boolean mask over the ``3 * H_max`` flat actions: True where legal (the moves of
        :meth:`legal_moves`: a present block on a takeable level)."""
        h = self.h_max if h_max is None else h_max
        if self.height > h:
            raise ValueError(f"a tower of {self.height} levels does not fit a board of H_max={h}")
        n = 0 if self.collapsed else self.takeable_levels.stop
        # Flat actions run top row first, so the n takeable levels are the last 3n entries.
        cells = bytearray(3 * (h - n))
        cells += b"".join([_ROW_BYTES[p] for p in self.levels[n - 1::-1]]) if n else b""
        return np.frombuffer(cells, dtype=bool)

    def ros_block(self, move: Move) -> int:
        """The ROS block number of a present block: reading top to bottom, the first is 0."""
        require_move_shape(move)
        level, slot = move
        if not (0 <= level <= self.top and 0 <= slot <= 2 and self.levels[level] >> slot & 1):
            raise ValueError(f"no block at level {level}, slot {slot}")
        above = sum(p.bit_count() for p in self.levels[level + 1:])
        return above + (self.levels[level] & ((1 << slot) - 1)).bit_count()

    def move_from_ros_block(self, block: int) -> Move:
        """Inverse of :meth:`ros_block`."""
        if not is_whole(block):
            raise ValueError(f"a ROS block is a whole number, got {block!r}")
        if not 0 <= block < self.block_count:
            raise ValueError(f"ROS block {block} is out of range: this tower has blocks 0 to {self.block_count - 1}")
        for level in range(self.top, -1, -1):
            for slot in range(3):
                if self.levels[level] >> slot & 1:
                    if block == 0:
                        return level, slot
                    block -= 1
        raise AssertionError("unreachable")

    def level_counts(self) -> tuple[int, int]:
        """How many levels match the seed's patterns [0,1,0] and [1,0,1]."""
        # tuple.count runs in C: this sits on the environment's per-step path.
        return self.levels.count(PATTERN_CENTRE_ONLY), self.levels.count(PATTERN_SIDES_ONLY)


_ZWICK_HAS_SAFE = frozenset({FULL, *PATTERN_SIDE_GAPS})


def _lowest_free_slot(pattern: int) -> int:
    for s in range(3):
        if not pattern >> s & 1:
            return s
    raise ValueError("level is full")


def place_on_top(levels: list[int] | tuple[int, ...]) -> tuple[tuple[int, ...], Move]:
    """Where a pulled block goes: the lowest free slot of the top level, or slot 0 of a new
    level when the top is full. Returns the new level patterns and the ``(level, slot)`` filled."""
    levels = list(levels)
    if levels[-1] == FULL:
        levels.append(0b001)
        return tuple(levels), (len(levels) - 1, 0)
    slot = _lowest_free_slot(levels[-1])
    levels[-1] |= 1 << slot
    return tuple(levels), (len(levels) - 1, slot)


def levels_to_board(levels: tuple[int, ...], h_max: int) -> np.ndarray:
    """Level patterns (bottom first) -> ``H_max x 3`` uint8 board, row 0 the highest level."""
    if len(levels) > h_max:
        raise ValueError(f"a tower of {len(levels)} levels does not fit a board of H_max={h_max}")
    rows = np.zeros(h_max, dtype=np.uint8)
    rows[h_max - len(levels):] = levels[::-1]
    return SLOT_BITS[rows]


def is_whole(value: object) -> bool:
    """An int or numpy integer (not a bool, a float or anything else)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def move_shape_error(move: object) -> str | None:
    """Why ``move`` is not a ``(level, slot)`` pair of whole numbers, or None if it is."""
    # Only sequences: an iterator or a set would unpack and then fail to index later.
    if not isinstance(move, (tuple, list, np.ndarray)):
        return f"a move is a (level, slot) pair, got {move!r}"
    try:
        level, slot = move
    except (TypeError, ValueError):
        return f"a move is a (level, slot) pair, got {move!r}"
    if not (is_whole(level) and is_whole(slot)):
        return f"a move is a pair of whole numbers, got {move!r}"
    return None


def require_move_shape(move: object) -> None:
    """``ValueError`` (saying why) unless ``move`` is a ``(level, slot)`` pair of whole numbers."""
    why = move_shape_error(move)
    if why is not None:
        raise ValueError(why)


def action_index(move: Move, h_max: int) -> int:
    """Flat action index of ``(level, slot)``: ``(H_max - 1 - level) * 3 + slot``."""
    require_move_shape(move)
    level, slot = move
    if not (0 <= level < h_max and 0 <= slot <= 2):
        raise ValueError(f"move {move!r} is outside a board of H_max={h_max}")
    return (h_max - 1 - level) * 3 + slot


def move_from_action(action: int, h_max: int) -> Move:
    """Inverse of :func:`action_index`."""
    if not is_whole(action):
        raise ValueError(f"an action is a whole number, got {action!r}")
    if not 0 <= int(action) < 3 * h_max:
        raise ValueError(f"action {action} is out of range 0..{3 * h_max - 1}")
    row, slot = divmod(int(action), 3)
    return h_max - 1 - row, slot


def direction_channel(h_max: int) -> np.ndarray:
    """The seed's directional map: row ``i`` is 1 when level ``H_max - 1 - i`` is even, else 0."""
    rows = (h_max - 1 - np.arange(h_max)) % 2 == 0
    return np.repeat(rows[:, None], 3, axis=1).astype(np.uint8)


# --- the end of a game ----------------------------------------------------------------
# Solo and two-player games end at the same positions (the tower fell, or no legal move keeps
# it standing); what differs is what the end returns. Every loop in the project asks here
# (OpenSpiel's ``is_terminal``/``returns``, pgx's ``terminated``/``rewards``); the batched
# engine's ``collapsed``/``goal`` are the vectorised form (``tests/test_batched.py``).

#: A two-player game's returns, from one player's view: lost, won, still going on.
VERSUS_LOSS, VERSUS_WIN, VERSUS_ONGOING = -1.0, 1.0, 0.0


class SoloOutcome(NamedTuple):
    """The single-player verdict on one move: the game ends when the tower falls, or when it
    stands with no safe move left (the goal state, which the seed's reward pays for)."""

    #: the game ended with this move
    over: bool
    #: ... because the tower fell (False: it stands)
    fell: bool
    #: ... standing, with no safe move left (the seed's goal)
    goal: bool
    #: why the tower fell (None when it stands)
    reason: str | None


SOLO_GOES_ON = SoloOutcome(False, False, False, None)


def solo_outcome(after: Tower, fell: bool | None = None) -> SoloOutcome:
    """How a solo game stands once a move left the tower as ``after``.

    ``fell`` overrides ``after.collapsed`` when something else decided the fall (the
    physics); whether a safe move is left is the rules'.
    """
    if after.collapsed if fell is None else fell:
        return SoloOutcome(True, True, False, after.failure)
    if not after.has_safe_move():
        return SoloOutcome(True, False, True, None)
    return SOLO_GOES_ON


class VersusOutcome(NamedTuple):
    """The two-player verdict on one move: whoever topples the tower loses, and so does a
    player left with only toppling moves (or none)."""

    #: the game ended with this move
    over: bool
    #: ... and the player who made it lost (False: the opponent lost, or the game goes on)
    mover_lost: bool
    #: why it ended (None while it goes on)
    reason: str | None
    #: the loser's side of it: why the tower fell when the mover toppled it (None: the rules
    #: gave no reason), or what the opponent is left with ("no legal move", "only toppling moves")
    loser_reason: str | None = None

    @property
    def returns(self) -> tuple[float, float]:
        """(the mover's return, the opponent's): -1 for the loser, +1 for the winner, 0 while it goes on."""
        if not self.over:
            return VERSUS_ONGOING, VERSUS_ONGOING
        return (VERSUS_LOSS, VERSUS_WIN) if self.mover_lost else (VERSUS_WIN, VERSUS_LOSS)


VERSUS_GOES_ON = VersusOutcome(False, False, None)


def versus_outcome(after: Tower, fell: bool | None = None) -> VersusOutcome:
    """Who lost, and why, once a move left the tower as ``after``.

    ``fell`` overrides ``after.collapsed`` when something else decided the fall (the
    physics); the rest is the rules'. Every two-player game in the project (the
    environments, evaluation, the web app, games on pybullet) ends here.
    """
    fell = after.collapsed if fell is None else bool(fell)
    if fell:
        why = f" ({after.failure})" if after.failure else ""
        return VersusOutcome(True, True, f"the mover toppled the tower{why}", after.failure)
    if not after.has_safe_move():
        left = "no legal move" if not after.legal_moves() else "only toppling moves"
        return VersusOutcome(True, False, f"the opponent is left with {left}", left)
    return VERSUS_GOES_ON


def versus_illegal(reason: str) -> VersusOutcome:
    """The verdict on an action that is not a legal move: the player who sent it loses."""
    return VersusOutcome(True, True, reason, reason)


# --- reward (seed section 5.3) ------------------------------------------------------

class RewardConfig(NamedTuple):
    """The constants of the seed's reward."""

    fell: float
    goal: float
    pattern_weight: float = 2.0


REWARD_PRESETS: dict[str, RewardConfig] = {
    "local": RewardConfig(fell=-10.0, goal=10.0),
    "ros": RewardConfig(fell=-50.0, goal=100.0),
}


def reward_config(preset: str | RewardConfig) -> RewardConfig:
    if isinstance(preset, RewardConfig):
        return preset
    try:
        return REWARD_PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown reward preset {preset!r}: choose one of {', '.join(REWARD_PRESETS)}") from None


def reward(after: Tower, moves: int, goal_reached: bool, preset: str | RewardConfig = "local") -> float:
    """The seed's reward for the position ``after`` a move.

    fell -> ``fell``; goal reached (the tower stands and no safe move is left) -> ``goal``;
    otherwise ``moves + pattern_weight * (#[0,1,0] levels - #[1,0,1] levels)``, where
    ``moves`` counts the moves made so far, this one included.
    """
    cfg = reward_config(preset)
    if after.collapsed:
        return cfg.fell
    if goal_reached:
        return cfg.goal
    centre, sides = after.level_counts()
    return moves + cfg.pattern_weight * (centre - sides)
