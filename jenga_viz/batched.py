"""Many Jenga towers stepped at once in numpy, for training.

:class:`BatchedTowers` holds ``n`` towers as bit-packed level patterns, one ``uint8``
per level (bit ``s`` set when slot ``s`` holds a block, level 0 the bottom), exactly as
:class:`jenga_viz.tower.Tower` stores them, and plays one move in every tower per
:meth:`BatchedTowers.step` with a fixed number of whole-array numpy operations.

The rules are ``Tower``'s, not re-decided here: a block may be taken from a level
strictly below the highest completed level; the tower must stand with the block in
hand (if it does not, it has collapsed and the block stays out); the block then goes
into the lowest free slot of the top level (a new level when the top is full), and
under the ``"com"`` model the tower is checked once more. ``tests/test_batched.py``
proves the equality against ``Tower.play`` by property tests over random games.

What :meth:`~BatchedTowers.step` does with actions that ``Tower.play`` would refuse
(a single place decides, like pgx):

* actions of the wrong shape or type, or an index outside ``0 .. 3*h_max - 1`` for a
  tower still standing, are a programming error: ``ValueError`` and no tower changes;
* an in-range action that is not a legal move (a forbidden level, an empty slot) ends
  that tower's game as the Gymnasium environment does: the tower is marked collapsed,
  its blocks stay where they are, and ``StepResult.illegal`` and ``.collapsed`` are
  True for it;
* a tower that had already collapsed before the step is left untouched (its action,
  whatever the number, is ignored) and reports False in all three ``StepResult`` fields.

``moves`` counts the legal moves played since the tower's reset, the toppling one
included; an illegal action does not count.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jenga_viz.tower import (
    FULL,
    SLOT_BITS,
    STABILITY_MODELS,
    ZWICK_TOPPLING,
    Tower,
    h_max_for,
)

__all__ = ["BatchedTowers", "StepResult"]


class StepResult(NamedTuple):
    """What one :meth:`BatchedTowers.step` did to each tower (``(n,)`` bool arrays).

    ``collapsed``: this step's action toppled the tower or was illegal.
    ``illegal``: the action was not a legal move (the tower is marked collapsed).
    ``goal``: after this step the tower stands and no safe move is left.
    """

    collapsed: np.ndarray
    illegal: np.ndarray
    goal: np.ndarray


# --- per-pattern lookup tables (index = 3-bit level pattern) ------------------------

def _bits(p: int) -> list[int]:
    return [s for s in range(3) if p >> s & 1]


_PATTERNS = range(8)
#: zwick: the level falls when left with this pattern below the top.
_TOPPLE = np.array([p in ZWICK_TOPPLING for p in _PATTERNS], dtype=bool)
#: zwick: slots whose removal leaves this level standing (bit mask).
_SAFE_SLOTS = np.array([sum(1 << s for s in _bits(p) if (p & ~(1 << s)) not in ZWICK_TOPPLING)
                        for p in _PATTERNS], dtype=np.uint8)
#: zwick: a takeable level with this pattern offers at least one safe removal.
_HAS_SAFE = (_SAFE_SLOTS != 0).astype(np.int32)
#: The top level after placing one block: lowest free slot filled; a full top starts a
#: new level holding slot 0 (written one level higher).
_PLACE = np.array([p | (1 << next(s for s in range(3) if not p >> s & 1)) if p != FULL else 0b001
                   for p in _PATTERNS], dtype=np.uint8)
#: The slot the placed block takes (a full top: slot 0 of a new level).
_PLACE_SLOT = np.array([next((s for s in range(3) if not p >> s & 1), 0) for p in _PATTERNS], dtype=np.int64)
_BECOMES_FULL = np.array([p != FULL and _PLACE[p] == FULL for p in _PATTERNS], dtype=bool)
# com: block count, summed offsets (slot - 1) and the support bounds of each pattern
# (see tower._com_failure: the centre of mass of the n blocks above, with offset sum t,
# stands when lo*n < 2t < hi*n; lo = 2*min_slot - 3, hi = 2*max_slot - 1; an empty
# level gets lo = hi = 0, which always fails).
_COUNT = np.array([len(_bits(p)) for p in _PATTERNS], dtype=np.int32)
_OFFSET = np.array([sum(s - 1 for s in _bits(p)) for p in _PATTERNS], dtype=np.int32)
_LO = np.array([2 * _bits(p)[0] - 3 if p else 0 for p in _PATTERNS], dtype=np.int32)
_HI = np.array([2 * _bits(p)[-1] - 1 if p else 0 for p in _PATTERNS], dtype=np.int32)
#: Pattern -> its three slots as 0/1 bytes (one board row): the rules' table.
_SLOT_BITS = np.ascontiguousarray(SLOT_BITS)
_ROW_DTYPE = np.dtype("V3")
#: Pattern -> its board row as one 3-byte element.
_ROW_CELLS = _SLOT_BITS.view(_ROW_DTYPE).reshape(8)
#: The slot of the k-th block of a pattern (0 where there is none).
_NTH_SLOT = np.array([(_bits(p) + [0, 0, 0])[:3] for p in _PATTERNS], dtype=np.int64)


def _suffix_after(a: np.ndarray) -> np.ndarray:
    """Along axis 0 (levels): the sum over the levels strictly above each one."""
    return np.cumsum(a[::-1], axis=0)[::-1] - a


def _prefix_before(a: np.ndarray) -> np.ndarray:
    """Along axis 0 (levels): the sum over the levels strictly below each one."""
    return np.cumsum(a, axis=0) - a


def _com_stands(patterns: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """Whether each tower (rows of ``patterns``) stands under the com model: ``(m,)`` bool.

    Integer arithmetic, the same inequality as ``tower._com_failure``: level ``k`` below the
    top stands when ``lo * n < 2 * t < hi * n`` for the ``n`` blocks above it, ``t`` their
    summed offsets along ``k``'s axis. Level-major and cropped to the tallest tower, so
    the running sums run across towers.
    """
    m = patterns.shape[0]
    if m == 0:
        return np.zeros(0, dtype=bool)
    h = int(heights.max())
    p = np.ascontiguousarray(patterns[:, :h].T)            # (h, m)
    odd = np.arange(h)[:, None] % 2 == 1
    count, offset = _COUNT[p], _OFFSET[p]
    n = _suffix_after(count)
    even_off = np.where(odd, 0, offset)
    twice_t = 2 * np.where(odd, _suffix_after(offset - even_off), _suffix_after(even_off))
    ok = (_LO[p] * n < twice_t) & (twice_t < _HI[p] * n)
    checked = np.arange(h)[:, None] < (heights - 1)[None, :]
    return ~np.any(checked & ~ok, axis=0)


def _fails(lo: np.ndarray, hi: np.ndarray, n: np.ndarray, twice_t: np.ndarray) -> np.ndarray:
    """Levels whose mass above (``n`` blocks, offsets summing to ``twice_t / 2``) lies off their support."""
    return (lo * n >= twice_t) | (twice_t >= hi * n)


def _none_above(bad: np.ndarray) -> np.ndarray:
    """No level above each one is ``bad`` (level-major arrays)."""
    return _suffix_after(bad.astype(np.int32)) == 0


def _none_below(bad: np.ndarray, odd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(no ``bad`` level below each level k on k's axis, none on the other axis); ``odd``: odd levels."""
    b = bad.astype(np.int32)
    even_bad = np.where(odd, 0, b)
    before_even = _prefix_before(even_bad) == 0
    before_odd = _prefix_before(b - even_bad) == 0
    return np.where(odd, before_odd, before_even), np.where(odd, before_even, before_odd)


def _com_safe_slots(patterns: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """com model, every legal move at once: ``(m, h)`` uint8, bit ``s`` of level ``k`` set when
    pulling ``(k, s)`` is legal and the tower stands both with the block in hand and once
    it is placed on top (the two checks of ``Tower.play``).

    Rather than re-checking each candidate tower (h levels per move), it uses what a move
    changes: pulling ``(k, s)`` takes one block of offset ``c = s - 1`` out of the mass
    above every level below ``k`` (the offset counts on levels sharing ``k``'s axis) and
    changes level ``k``'s own pattern; placing adds one block of offset ``e`` (on the top
    level's axis) above every level. So each level's check is evaluated once per
    possible shift of the mass above it, and prefix/suffix counts of failing levels
    combine them per candidate. Same inequality as ``_com_stands``. Works level-major
    (levels on axis 0) so the running sums run across towers, cropped to the tallest tower.
    """
    m, h_full = patterns.shape
    out = np.zeros((m, h_full), dtype=np.uint8)
    if m == 0:
        return out
    h = int(heights.max())
    p = np.ascontiguousarray(patterns[:, :h].T)            # (h, m)
    lv = np.arange(h)[:, None]
    odd = lv % 2 == 1
    count, offset = _COUNT[p], _OFFSET[p]
    lo, hi = _LO[p], _HI[p]
    n = _suffix_after(count)                               # blocks above each level
    even_off = np.where(odd, 0, offset)
    t = np.where(odd, _suffix_after(offset - even_off), _suffix_after(even_off))
    top_level = (heights - 1)[None, :]
    top = p[heights - 1, np.arange(m)]
    grows = top == FULL
    place_level = top_level + grows                        # L: where the pulled block goes
    e = (_PLACE_SLOT[top] - 1).astype(np.int32)[None, :]   # its offset across its level
    below_top = lv < top_level                             # checked with the block in hand
    below_place = lv < place_level                         # checked once it is placed
    axis_of_place = odd == (place_level % 2 == 1)          # level shares L's axis
    e_here = e * axis_of_place                             # placed offset along each level's axis
    twice_t = 2 * t

    # In hand: levels above k unchanged; below k one block (offset c on k's axis) less.
    above_ok = _none_above(_fails(lo, hi, n, twice_t) & below_top)
    same_rem, other_rem = {}, {}
    for c in (-1, 0, 1):
        same_rem[c], other_rem[c] = _none_below(_fails(lo, hi, n - 1, twice_t - 2 * c) & below_top, odd)
    # Placed: above k one block more (offset e on L's axis) ...
    placed_above_ok = _none_above(_fails(lo, hi, n + 1, twice_t + 2 * e_here) & below_place)
    # ... below k as many blocks, shifted by -c (on k's axis) + e (on L's axis).
    same_sh, other_sh = {}, {}
    for d in (-2, -1, 0, 1, 2):
        same_sh[d], other_sh[d] = _none_below(_fails(lo, hi, n, twice_t + 2 * d) & below_place, odd)
    d_other = e * ~axis_of_place                           # levels off k's axis see only the placement
    other_ok = np.zeros((h, m), dtype=bool)
    for d in (-1, 0, 1):
        other_ok |= (d_other == d) & other_sh[d]
    legal_level = lv < place_level - 1                     # below the highest completed level
    base_ok = above_ok & other_rem[0] & placed_above_ok & other_ok & legal_level
    result = np.zeros((h, m), dtype=np.uint8)
    for s in range(3):
        c = s - 1
        pulled = p & np.uint8(~(1 << s) & 0xFF)
        plo, phi = _LO[pulled], _HI[pulled]
        ok = base_ok & (p >> s & 1).astype(bool) & same_rem[c]
        ok &= ~_fails(plo, phi, n, twice_t) & ~_fails(plo, phi, n + 1, twice_t + 2 * e_here)
        d_same = -c + e_here                               # levels on k's axis: pull and placement
        same_ok = np.zeros((h, m), dtype=bool)
        for d in (-2, -1, 0, 1, 2):
            same_ok |= (d_same == d) & same_sh[d]
        result |= (ok & same_ok).astype(np.uint8) << s
    out[:, :h] = result.T
    return out


class BatchedTowers:
    """``n`` Jenga towers of ``levels`` starting levels, played together.

    Attributes (numpy arrays, updated in place by :meth:`step`):

    * ``patterns`` ``(n, h_max)`` uint8: level patterns, index = level, bottom first,
      bit ``s`` = slot ``s``; levels above a tower's top are 0.
    * ``heights`` ``(n,)`` int64: number of levels, the unfinished top included.
    * ``collapsed`` ``(n,)`` bool.
    * ``moves`` ``(n,)`` int64: legal moves played since the tower's reset.

    Actions are the seed's flat indices ``(h_max - 1 - level) * 3 + slot``, with
    ``h_max = 3 * levels - 2`` unless a larger board is asked for (padding).

    Treat the arrays as read-only: change positions through :meth:`reset` and
    :meth:`set_tower`, which also keep the zwick safe-move count in step.
    Speed: ``step`` costs a fixed number of whole-array operations (no Python loop over
    towers); ``sample_actions`` draws random legal moves without building masks. Under
    ``"com"``, the goal test (any safe move left?) evaluates every legal move at once
    from running sums (:func:`_com_safe_slots`); a com step costs about 100x a zwick one.
    """

    def __init__(self, n: int, levels: int, stability: str = "zwick", h_max: int | None = None) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n (the number of towers) must be a whole number >= 1, got {n!r}")
        if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
            raise ValueError(f"levels must be a whole number >= 1, got {levels!r}")
        if stability not in STABILITY_MODELS:
            raise ValueError(f"unknown stability model {stability!r}: choose one of {', '.join(STABILITY_MODELS)}")
        need = max(int(levels), h_max_for(int(levels)))
        if h_max is None:
            h_max = need
        elif isinstance(h_max, bool) or not isinstance(h_max, (int, np.integer)) or h_max < need:
            raise ValueError(f"h_max must be a whole number >= {need} (3 * levels - 2) for {levels} levels, got {h_max!r}")
        self.n = int(n)
        self.levels = int(levels)
        self.stability = stability
        self.h_max = int(h_max)
        self.n_actions = 3 * self.h_max
        self.patterns = np.zeros((self.n, self.h_max), dtype=np.uint8)
        self.heights = np.zeros(self.n, dtype=np.int64)
        self.collapsed = np.zeros(self.n, dtype=bool)
        self.moves = np.zeros(self.n, dtype=np.int64)
        # zwick: how many takeable levels offer a safe removal (kept up to date by step).
        self._safe_levels = np.zeros(self.n, dtype=np.int32)
        # The seed's boards, kept in step (a move rewrites two levels) so boards() is a copy.
        self._board = np.zeros((self.n, self.h_max, 3), dtype=np.uint8)
        self._init_constants()
        self.reset()

    def _init_constants(self) -> None:
        h = self.h_max
        actions = np.arange(3 * h)
        self._level_of = (h - 1 - actions // 3).astype(np.int64)
        self._bit_of = (1 << (actions % 3)).astype(np.uint8)
        self._base = np.arange(self.n, dtype=np.int64) * h
        self._level_index = np.arange(h, dtype=np.int64)
        #: row k: True on the k lowest levels (the takeable ones when k is the highest completed level).
        self._prefix = (self._level_index[None, :] < np.arange(h + 1)[:, None]).astype(np.uint8)
        self._initial_row = np.zeros(h, dtype=np.uint8)
        self._initial_row[: self.levels] = FULL
        self._initial_safe = int(_HAS_SAFE[FULL]) * max(self.levels - 1, 0)
        self._initial_board = _SLOT_BITS[self._initial_row[::-1]]
        # Board cell (3 bytes) of the level at flat pattern index j: mirror[i] - j.
        self._mirror = 2 * self._base + h - 1
        #: row k: True on the flat actions of the k lowest levels (the board's last 3k cells).
        self._mask_rows = np.arange(3 * h)[None, :] >= 3 * (h - np.arange(h + 1))[:, None]
        self._bind_board()

    def _bind_board(self) -> None:
        # One 3-byte void element per board row, so a level is written in one assignment.
        self._cells = self._board.reshape(-1).view(_ROW_DTYPE)

    # --- state ----------------------------------------------------------------------
    def __len__(self) -> int:
        return self.n

    @property
    def _flat(self) -> np.ndarray:
        return self.patterns.reshape(-1)

    def _which(self, which: np.ndarray | list | slice | None) -> np.ndarray | slice:
        if which is None:
            return slice(None)
        if isinstance(which, slice):
            return which
        arr = np.asarray(which)
        if arr.dtype == bool:
            if arr.shape != (self.n,):
                raise ValueError(f"a boolean 'which' must have shape ({self.n},), got {arr.shape}")
            return arr
        if arr.dtype.kind not in "iu" or arr.ndim != 1:
            raise ValueError("'which' must be None, a boolean mask of shape (n,) or a 1-d array of tower indices")
        if arr.size and (arr.min() < -self.n or arr.max() >= self.n):
            raise ValueError(f"'which' holds tower indices outside 0..{self.n - 1}")
        return arr

    def reset(self, which: np.ndarray | list | slice | None = None) -> None:
        """Start fresh full towers of ``levels`` levels: all of them, or those ``which`` selects
        (a boolean mask of shape ``(n,)`` or an array of indices)."""
        sel = self._which(which)
        if isinstance(sel, np.ndarray) and sel.dtype == bool:
            sel = np.flatnonzero(sel)  # index arrays assign rows faster than boolean masks
            if sel.size == 0:
                return
        self.patterns[sel] = self._initial_row
        self.heights[sel] = self.levels
        self.collapsed[sel] = False
        self.moves[sel] = 0
        self._safe_levels[sel] = self._initial_safe
        self._board[sel] = self._initial_board

    def _check_index(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not -self.n <= i < self.n:
            raise ValueError(f"tower index {i!r} is out of range 0..{self.n - 1}")
        return int(i) % self.n

    def set_tower(self, i: int, tower: Tower, moves: int = 0) -> None:
        """Put the position ``tower`` into slot ``i``; its ``moves`` counter restarts at ``moves``
        (the moves that led there, where the reward counts them)."""
        i = self._check_index(i)
        if not isinstance(tower, Tower):
            raise ValueError(f"set_tower needs a Tower, got {type(tower).__name__}")
        if tower.stability != self.stability:
            raise ValueError(f"tower uses the {tower.stability} model but this batch plays {self.stability}")
        need = tower.max_levels
        if need > self.h_max:
            raise ValueError(f"tower {tower.layout()!r} may reach {need} levels, more than this batch's "
                             f"h_max={self.h_max}: build the batch with a larger h_max")
        row = np.zeros(self.h_max, dtype=np.uint8)
        row[: tower.height] = tower.levels
        self.patterns[i] = row
        self.heights[i] = tower.height
        self.collapsed[i] = tower.collapsed
        self.moves[i] = moves
        self._safe_levels[i] = self._count_safe_levels(i)
        self._board[i] = _SLOT_BITS[row[::-1]]

    def _count_safe_levels(self, i: int) -> int:
        hc = self._highest_completed()[i]
        return int(_HAS_SAFE[self.patterns[i, : max(hc, 0)]].sum())

    def tower(self, i: int) -> Tower:
        """Tower ``i`` as an immutable :class:`Tower` (its ``failure`` text is not kept)."""
        i = self._check_index(i)
        levels = tuple(int(p) for p in self.patterns[i, : self.heights[i]])
        return Tower(levels, self.stability, bool(self.collapsed[i]))

    def copy(self) -> "BatchedTowers":
        """An independent copy (arrays copied)."""
        new = object.__new__(BatchedTowers)
        new.__dict__.update(self.__dict__)
        for name in ("patterns", "heights", "collapsed", "moves", "_safe_levels", "_board"):
            setattr(new, name, getattr(self, name).copy())
        new._bind_board()
        return new

    # --- derived views ----------------------------------------------------------------
    def _top(self) -> np.ndarray:
        return self._flat.take(self._base + self.heights - 1)

    def _highest_completed(self) -> np.ndarray:
        """Per tower: the top when full, else the level under it; levels below it are takeable."""
        return self.heights - 2 + (self._top() == FULL)

    def _takeable(self) -> np.ndarray:
        """``(n, h_max)`` uint8: 1 where level k may be taken from (collapsed towers: nowhere)."""
        hc = np.where(self.collapsed, 0, self._highest_completed())
        return self._prefix.take(np.maximum(hc, 0), axis=0)

    @staticmethod
    def _unpack(patterns: np.ndarray) -> np.ndarray:
        """``(n, h_max)`` patterns -> ``(n, h_max, 3)`` 0/1 bytes, row 0 the highest level."""
        # One table lookup per level beat np.unpackbits and bit shifts.
        return _SLOT_BITS.take(patterns[:, ::-1], axis=0)

    def boards(self, out: np.ndarray | None = None) -> np.ndarray:
        """The seed's boards, ``(n, h_max, 3)`` uint8; row ``i`` is level ``h_max - 1 - i``.

        Equal to ``tower(i).board(h_max)`` for every ``i``. ``out`` may be a preallocated
        C-contiguous array of that shape, of any numeric dtype (float32 for a network), to
        fill instead.
        """
        if out is None:
            return self._board.copy()
        if out.shape != (self.n, self.h_max, 3):
            raise ValueError(f"out must have shape ({self.n}, {self.h_max}, 3), got {out.shape}")
        np.copyto(out, self._board, casting="unsafe")  # 0/1 values fit any numeric dtype
        return out

    def action_masks(self) -> np.ndarray:
        """``(n, 3*h_max)`` bool: True where the flat action is a legal move (toppling ones included)."""
        hc = self._highest_completed()
        hc *= ~self.collapsed
        np.maximum(hc, 0, out=hc)
        # Legal = a block present (the board) on a takeable level (the board's last 3*hc cells).
        return self._board.reshape(self.n, self.n_actions).view(bool) & self._mask_rows.take(hc, axis=0)

    def safe_action_masks(self) -> np.ndarray:
        """``(n, 3*h_max)`` bool: True where the move is legal and leaves the tower standing."""
        if self.stability == "zwick":
            safe = _SAFE_SLOTS.take(self.patterns) * self._takeable()
            return self._unpack(safe).reshape(self.n, self.n_actions).view(bool)
        safe = _com_safe_slots(self.patterns, self.heights) * ~self.collapsed[:, None]
        return self._unpack(safe).reshape(self.n, self.n_actions).view(bool)

    def has_safe_move(self) -> np.ndarray:
        """``(n,)`` bool: the tower stands and some legal move keeps it standing."""
        if self.stability == "zwick":
            return ~self.collapsed & (self._safe_levels > 0)
        return self._com_has_safe(np.arange(self.n))

    def _com_has_safe(self, idx: np.ndarray) -> np.ndarray:
        safe = _com_safe_slots(self.patterns[idx], self.heights[idx])
        return ~self.collapsed[idx] & safe.any(axis=1)

    # --- playing ----------------------------------------------------------------------
    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """Play ``actions[i]`` (a flat action index) in every tower ``i`` at once.

        ``active`` (``(n,)`` bool): only those towers move; the others are left untouched,
        like collapsed ones, and report False in every ``StepResult`` field. See the module
        docstring for illegal actions and collapsed towers.
        """
        a = np.asarray(actions)
        if a.shape != (self.n,):
            raise ValueError(f"actions must have shape ({self.n},), got {a.shape}")
        if a.dtype.kind not in "iu":
            raise ValueError(f"actions must be whole numbers, got dtype {a.dtype}")
        live = ~self.collapsed
        if active is not None:
            act = np.asarray(active)
            if act.shape != (self.n,) or act.dtype != bool:
                raise ValueError(f"active must be a boolean array of shape ({self.n},)")
            live &= act
        if a.min() < 0 or a.max() >= self.n_actions:
            # Only collapsed (or inactive) towers may be sent anything (e.g. sample_actions' -1): they ignore it.
            out_of_range = (a < 0) | (a >= self.n_actions)
            if (out_of_range & live).any():
                raise ValueError(f"actions must lie in 0..{self.n_actions - 1} (3 * h_max - 1) "
                                 "for every tower still standing")
            a = np.where(out_of_range, 0, a)
        flat = self._flat
        level = self._level_of.take(a)
        bit = self._bit_of.take(a)
        at = self._base + level
        p = flat.take(at)
        top_at = self._base + self.heights - 1
        top = flat.take(top_at)
        full = top == FULL
        legal = live & ((p & bit) != 0) & (level < self.heights - 2 + full)
        illegal = live & ~legal
        removed = p ^ (bit * legal)  # unchanged where not legal
        flat[at] = removed
        self._cells[self._mirror - at] = _ROW_CELLS.take(removed)
        if self.stability == "zwick":
            fell = legal & _TOPPLE.take(removed)
            moved = legal & ~fell
            self._safe_levels += _HAS_SAFE.take(removed) - _HAS_SAFE.take(p)
            # Filling the top makes the level under it takeable.
            fills = moved & _BECOMES_FULL.take(top)
            self._safe_levels += _HAS_SAFE.take(flat.take(top_at - 1)) * fills
            self._place(moved, top, top_at, full)
            goal = moved & (self._safe_levels == 0)
        else:
            fell, moved, goal = self._step_com(legal, top, top_at, full)
        collapsed = fell | illegal
        self.collapsed |= collapsed
        self.moves += legal
        return StepResult(collapsed, illegal, goal)

    def _place(self, moved: np.ndarray, top: np.ndarray, top_at: np.ndarray, full: np.ndarray) -> None:
        """Put the pulled block on top where ``moved``; other towers get their top written back."""
        grow = moved & full
        at = top_at + grow
        value = np.where(moved, _PLACE.take(top), top)
        self._flat[at] = value
        self._cells[self._mirror - at] = _ROW_CELLS.take(value)
        self.heights += grow

    def _step_com(self, legal: np.ndarray, top: np.ndarray, top_at: np.ndarray,
                  full: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        fell = np.zeros(self.n, dtype=bool)
        idx = np.flatnonzero(legal)
        # The tower must stand with the block in hand ...
        stands = _com_stands(self.patterns[idx], self.heights[idx])
        fell[idx[~stands]] = True
        moved = legal & ~fell
        self._place(moved, top, top_at, full)
        # ... and again once it is placed on top.
        idx = idx[stands]
        stands = _com_stands(self.patterns[idx], self.heights[idx])
        fell[idx[~stands]] = True
        moved &= ~fell
        goal = np.zeros(self.n, dtype=bool)
        idx = idx[stands]
        goal[idx] = ~self._com_has_safe(idx)
        return fell, moved, goal

    # --- sampling -----------------------------------------------------------------------
    def sample_actions(self, rng: np.random.Generator, rounds: int = 3) -> np.ndarray:
        """A uniformly random legal action per tower, ``(n,)`` int64; -1 where a tower has none
        (collapsed, or no legal move).

        ``rounds`` rounds of rejection sampling over the takeable ``(level, slot)`` cells
        (cheap, no mask built) settle most towers; the rest get an exact draw.
        """
        hc = self._highest_completed()
        hc *= ~self.collapsed
        if rounds < 1:
            out = np.full(self.n, -1, dtype=np.int64)
            todo = np.flatnonzero(hc > 0)
            out[todo] = self._exact_sample(todo, hc.take(todo), rng)
            return out
        # Round one on every tower at once, without index arrays (most towers hit here).
        cell = (rng.random(self.n) * (3 * hc)).astype(np.int64)
        level = cell // 3
        slot = cell - 3 * level
        hit = (self._flat.take(self._base + level) >> slot.astype(np.uint8)) & 1 != 0
        hit &= hc > 0
        out = np.where(hit, (3 * self.h_max - 3) - 3 * level + slot, -1)
        todo = np.flatnonzero(~hit & (hc > 0))
        hc = hc.take(todo)
        for _ in range(rounds - 1):
            if todo.size == 0:
                return out
            cell = (rng.random(todo.size) * (3 * hc)).astype(np.int64)
            level = cell // 3
            slot = cell - 3 * level
            hit = (self._flat.take(self._base.take(todo) + level) >> slot.astype(np.uint8)) & 1 != 0
            out[todo[hit]] = (3 * self.h_max - 3) - 3 * level[hit] + slot[hit]
            miss = ~hit
            todo, hc = todo[miss], hc[miss]
        if todo.size:
            out[todo] = self._exact_sample(todo, hc, rng)
        return out

    def _exact_sample(self, todo: np.ndarray, hc: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Uniform legal actions for towers ``todo`` (highest completed levels ``hc``): pick the
        r-th legal block counting up from level 0; -1 where there is none."""
        legal = self.patterns[todo] * self._prefix.take(hc, axis=0)
        cum = np.cumsum(_COUNT.take(legal), axis=1)
        total = cum[:, -1]
        r = (rng.random(todo.size) * total).astype(np.int64)
        level = (cum <= r[:, None]).sum(axis=1)
        level = np.minimum(level, self.h_max - 1)  # towers with no legal block: ignored below
        rows = np.arange(todo.size)
        before = cum[rows, level] - _COUNT.take(legal[rows, level])
        slot = _NTH_SLOT[legal[rows, level], np.minimum(r - before, 2)]
        return np.where(total > 0, (self.h_max - 1 - level) * 3 + slot, -1)
