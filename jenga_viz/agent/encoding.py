"""What the Q-network reads: positions as arrays, from the rules' own tables.

A batch of positions is given as level patterns ``(B, h_max)`` uint8 (bottom level
first, 0 above the top: the layout of :class:`~jenga_viz.batched.BatchedTowers`) and,
where a feature needs to know which levels may be played, the rules' legal-move masks
``(B, 3 * h_max)`` (``BatchedTowers.action_masks`` or ``Tower.action_mask``). Nothing
here re-decides a rule: the bits table and the *Dir* channel are ``tower.py``'s, and a
level is *takeable* exactly when the rules allow a move on it (in a standing tower every
level below the highest completed one holds a block).

Inputs (switches in :class:`~jenga_viz.agent.network.NetConfig`):

* the seed's board (section 5.1): occupancy, row ``i`` = level ``h_max - 1 - i``;
* *Dir* (section 5.2): rows alternating 1/0 with the level direction;
* *takeable*: 1 on the rows of levels a block may be taken from;
* *Heu* (section 5.2): the number of ``010`` levels divided by ``h_max``, and the sum of
  the heights (``level + 1``) of the ``101`` levels divided by ``h_max**2``; both lie in
  ``[0, 1]``;
* *counts*: one-hot counts of takeable full (``111``) and side-gap (``110``/``011``)
  levels -- under the zwick rules the only levels with a safe removal -- the number of
  blocks on the top level and the kind of level under an unfinished top;
* for the shared per-level head: each level's *row code* (pattern, takeable, direction)
  and the two counts, which the head turns into counts after each removal.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Iterable, Protocol

import numpy as np
import torch

from jenga_viz.tower import (
    FULL,
    PATTERN_CENTRE_ONLY,
    PATTERN_SIDE_GAPS,
    PATTERN_SIDES_ONLY,
    SLOT_BITS,
    Tower,
    direction_channel,
)

__all__ = ["EncodingSpec", "Encoded", "encode", "towers_to_arrays", "heuristic_features", "patterns_to_boards", "count_width",
           "removal_table", "TAKEABLE_CODES"]

_SLOT_BITS_F32 = SLOT_BITS.astype(np.float32)
_POPCOUNT = SLOT_BITS.sum(axis=1).astype(np.int64)
#: Row codes ``pattern * 4 + takeable * 2 + parity`` of the levels a move can be made on.
TAKEABLE_CODES = np.array([c for c in range(32) if c >> 1 & 1], dtype=np.int64)


class EncodingSpec(Protocol):
    """The switches an encoding reads (a :class:`~jenga_viz.agent.network.NetConfig` has them all)."""

    h_max: int
    dir: bool
    heu: bool
    takeable: bool
    counts: bool
    head: str


@dataclass
class Encoded:
    """A batch of positions as network inputs (tensors); fields a network does not use are None."""

    board: torch.Tensor                    #: (B, C, H, 3) float32, seed row order
    heu: torch.Tensor | None = None        #: (B, 2) float32
    counts: torch.Tensor | None = None     #: (B, count_width(H)) float32
    row_code: torch.Tensor | None = None   #: (B, H) int64, bottom level first
    n_full: torch.Tensor | None = None     #: (B,) int64: takeable full levels
    n_gap: torch.Tensor | None = None      #: (B,) int64: takeable side-gap levels

    def __len__(self) -> int:
        return int(self.board.shape[0])

    def take(self, index: slice) -> "Encoded":
        """Rows ``index`` of every field (e.g. the second half of a concatenated batch)."""
        return Encoded(*(None if v is None else v[index] for v in
                         (self.board, self.heu, self.counts, self.row_code, self.n_full, self.n_gap)))


def patterns_to_boards(patterns: np.ndarray) -> np.ndarray:
    """``(n, h)`` level patterns (bottom first) -> ``(n, h, 3)`` float32 boards, row 0 the highest level."""
    return _SLOT_BITS_F32.take(np.ascontiguousarray(patterns[:, ::-1]), axis=0)


def heuristic_features(patterns: np.ndarray) -> np.ndarray:
    """The seed's heuristic features, ``(n, 2)`` float32, each in ``[0, 1]``.

    0: number of ``[0,1,0]`` levels / ``h_max``; 1: sum over ``[1,0,1]`` levels of their
    height ``level + 1``, / ``h_max**2`` (at most ``h_max * (h_max + 1) / 2`` before scaling).
    """
    h = patterns.shape[1]
    centre = (patterns == PATTERN_CENTRE_ONLY).sum(axis=1)
    heights = np.arange(1, h + 1, dtype=np.float32)
    sides = ((patterns == PATTERN_SIDES_ONLY) * heights).sum(axis=1)
    return np.stack([centre / h, sides / h / h], axis=1).astype(np.float32)


def count_width(h_max: int) -> int:
    """Width of the count features: two one-hots over 0..h_max, top blocks (3), under kind (4)."""
    return 2 * (h_max + 1) + 3 + 4


@lru_cache(maxsize=None)
def removal_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What taking slot ``s`` from a takeable level of pattern ``p`` does, asked of ``Tower.play``.

    Returns ``(d_full (8, 3), d_gap (8, 3), topples (8, 3))``: the change in the number of
    full and of side-gap levels, and whether the tower falls (0 where no block is there).
    """
    d_full = np.zeros((8, 3), np.int64)
    d_gap = np.zeros((8, 3), np.int64)
    topples = np.zeros((8, 3), bool)
    for p in range(8):
        for slot in range(3):
            if not p >> slot & 1:
                continue
            # The level sits under two full levels: takeable, and nothing else can fall.
            after = Tower((p, FULL, FULL), "zwick").play((0, slot))
            q = after.levels[0]
            topples[p, slot] = after.collapsed
            d_full[p, slot] = int(q == FULL) - int(p == FULL)
            d_gap[p, slot] = int(q in PATTERN_SIDE_GAPS) - int(p in PATTERN_SIDE_GAPS)
    return d_full, d_gap, topples


def towers_to_arrays(towers: Iterable[Tower], h_max: int) -> tuple[np.ndarray, np.ndarray]:
    """Towers -> ``(patterns (n, h_max) uint8, legal masks (n, 3 * h_max) bool)``, both from the rules."""
    towers = list(towers)
    patterns = np.zeros((len(towers), h_max), dtype=np.uint8)
    masks = np.zeros((len(towers), 3 * h_max), dtype=bool)
    for i, t in enumerate(towers):
        if t.height > h_max:
            raise ValueError(f"a tower of {t.height} levels does not fit a board of {h_max} rows")
        patterns[i, : t.height] = t.levels
        masks[i] = t.action_mask(h_max)
    return patterns, masks


def encode(patterns: np.ndarray, cfg: EncodingSpec, masks: np.ndarray | None = None) -> Encoded:
    """Network inputs for ``(B, h_max)`` level patterns; ``masks`` (the rules' legal moves,
    ``(B, 3 * h_max)``) are needed by the takeable channel, the counts and the shared head."""
    pats = np.ascontiguousarray(patterns, dtype=np.uint8)
    if pats.ndim != 2 or pats.shape[1] != cfg.h_max:
        raise ValueError(f"patterns must have shape (n, {cfg.h_max}), got {pats.shape}")
    b, h = pats.shape
    channels = [patterns_to_boards(pats)]                            # (B, H, 3), seed row order
    if cfg.dir:
        channels.append(np.broadcast_to(direction_channel(h).astype(np.float32), (b, h, 3)))
    needs_takeable = cfg.takeable or cfg.counts or cfg.head == "shared"
    takeable = None
    if needs_takeable:
        if masks is None:
            raise ValueError("this network reads which levels are takeable: pass the rules' legal-move masks")
        m = np.asarray(masks, dtype=bool)
        if m.shape != (b, 3 * h):
            raise ValueError(f"masks must have shape ({b}, {3 * h}), got {m.shape}")
        takeable = m.reshape(b, h, 3).any(axis=2)[:, ::-1]          # (B, H), bottom level first
        if cfg.takeable:
            channels.append(np.broadcast_to(takeable[:, ::-1, None], (b, h, 3)).astype(np.float32))
    board = torch.from_numpy(channels[0][:, None] if len(channels) == 1 else
                             np.ascontiguousarray(np.stack(channels, axis=1)))
    enc = Encoded(board)
    if cfg.heu:
        enc.heu = torch.from_numpy(heuristic_features(pats))
    if takeable is None:
        return enc
    n_full = ((pats == FULL) & takeable).sum(axis=1)
    n_gap = (np.isin(pats, PATTERN_SIDE_GAPS) & takeable).sum(axis=1)
    if cfg.counts:
        idx = np.arange(b)
        # Above the top every level is 0 and the top is never empty (a new level starts with a block).
        top = h - 1 - np.argmax(pats[:, ::-1] != 0, axis=1)
        top_pat = pats[idx, top]
        under = pats[idx, np.maximum(top - 1, 0)]
        under_kind = np.where((top_pat == FULL) | (top < 1), 3,
                              np.where(under == FULL, 0, np.where(np.isin(under, PATTERN_SIDE_GAPS), 1, 2)))
        counts = np.zeros((b, count_width(h)), dtype=np.float32)
        counts[idx, n_full] = 1
        counts[idx, h + 1 + n_gap] = 1
        counts[idx, 2 * (h + 1) + np.maximum(_POPCOUNT[top_pat] - 1, 0)] = 1
        counts[idx, 2 * (h + 1) + 3 + under_kind] = 1
        enc.counts = torch.from_numpy(counts)
    if cfg.head == "shared":
        parity = (np.arange(h) % 2)[None, :] if cfg.dir else np.zeros((1, h), np.int64)
        enc.row_code = torch.from_numpy(pats.astype(np.int64) * 4 + takeable.astype(np.int64) * 2 + parity)
        enc.n_full = torch.from_numpy(n_full.astype(np.int64))
        enc.n_gap = torch.from_numpy(n_gap.astype(np.int64))
    return enc
