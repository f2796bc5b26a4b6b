"""The versus Q-network: position -> one Q-value per flat action, from the mover's view.

Whose turn it is never enters the input: every position is evaluated from the
perspective of the player about to move, and the zero-sum target (see
:mod:`jenga_viz.agent.versus`) flips the sign between plies.

Inputs, all computed from the level patterns (nothing from the solver):

* the seed's board (section 5.1): ``H x 3`` occupancy, padded to ``H = h_max`` rows
  (row ``i`` is level ``H - 1 - i``), plus the seed's *Dir* channel (rows alternating
  1/0 by level direction) and a *takeable* channel (1 on levels a block may be taken
  from), through a CNN with kernel (2, 3) and the width padded (seed section 6.3.1);
* the seed's *Heu* features (count of ``010`` levels; count of ``101`` levels weighted
  by height) through a fully connected layer of their own;
* extra *count* features (switchable, ``count_features``): under the zwick rules only
  full (``111``) and two-block side-gap (``110``/``011``) levels offer a safe removal,
  so the network also sees, one-hot, how many takeable levels are full, how many are
  side-gap, how many blocks are on the top level and what kind of level sits under an
  unfinished top. These are counts of board patterns, not solver output; the network
  still has to learn from self-play which counts win.

*move* features (switchable, ``move_features``): for each action, the counts of full
  and side-gap takeable levels the removal leaves, and whether it topples. What a
  removal does to a level's pattern is asked of ``Tower.play`` once per (pattern, slot)
  (:func:`removal_table`), never re-decided here; the effect of the placed block on the
  top is left for the network to learn from the top features. With ``mod3_features``
  the head also sees those counts modulo 3: the game is nim-like, its verdicts repeat
  with period 3 in both counts (beyond the smallest counts), and this lets what is
  learned at one count carry over to others. A hint from the rules' structure, like the
  seed's heuristic features; which residues win is still learned from self-play.

Output head: the Q-value of taking slot ``s`` from level ``k`` is
``out(relu(W2 relu(A g + E[code(k), s] + M_full[n_full'] + M_gap[n_gap'])))``, where ``g``
is the global embedding, ``code(k)`` = (level pattern, takeable, direction) and
``n_full'``/``n_gap'`` the counts after the removal (move features). The same weights
serve every level, which is what lets one model cover towers of 6 to 18 levels on one
padded board. Outputs are in the seed's flat action order: index
``(H - 1 - level) * 3 + slot``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np
import torch
from torch import nn

#: Board rows of the padded board: ``3 * 18 - 2``, enough for any tower from 18 levels.
H_MAX_DEFAULT = 52
#: Value written over masked (illegal) actions: large, negative, finite (an all-false
#: mask on a terminal position must not give -inf or NaN in the target's max).
MASK_VALUE = -1.0e9

_FULL = 0b111
_GAP_PATTERNS = (0b011, 0b110)   # layout "110" and "011": two blocks, a side gap
_CENTRE_ONLY = 0b010
_SIDES_ONLY = 0b101
_POPCOUNT = np.array([bin(p).count("1") for p in range(256)], dtype=np.int64)


@dataclass(frozen=True)
class VersusNetConfig:
    """Architecture switches; stored in every checkpoint's metadata."""

    #: Padded board height (rows). Towers taller than this cannot be encoded.
    h_max: int = H_MAX_DEFAULT
    #: The seed's directional channel.
    dir: bool = True
    #: The seed's heuristic features.
    heu: bool = True
    #: Extra one-hot counts of full / side-gap takeable levels and the top's state.
    count_features: bool = True
    #: Convolution channels.
    conv_channels: int = 4
    #: Width of the global embedding.
    hidden: int = 96
    #: Width of the per-level head's hidden layer.
    row_hidden: int = 32
    #: Counts of full / side-gap takeable levels after each move, as head inputs.
    move_features: bool = True
    #: Those counts modulo 3 as well (the game is nim-like: residues repeat), so what is
    #: learned at one count carries over to counts three apart (needs ``move_features``).
    mod3_features: bool = True

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "VersusNetConfig":
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown network options {sorted(unknown)}")
        return cls(**data)


# --- encoding (numpy, batched) --------------------------------------------------------

@dataclass
class Encoded:
    """A batch of positions as arrays, ready for :meth:`VersusQNet.forward`."""

    board: np.ndarray      # (B, C, H, 3) float32, seed row order
    heu: np.ndarray        # (B, 2) float32
    counts: np.ndarray     # (B, n_counts) float32 (zeros-width when disabled)
    row_code: np.ndarray   # (B, H) int64, bottom level first
    mask: np.ndarray       # (B, 3H) bool, seed flat order: legal actions
    n_full: np.ndarray     # (B,) int64: takeable full levels
    n_gap: np.ndarray      # (B,) int64: takeable side-gap levels

    def to_torch(self) -> dict[str, torch.Tensor]:
        return {
            "board": torch.from_numpy(self.board),
            "heu": torch.from_numpy(self.heu),
            "counts": torch.from_numpy(self.counts),
            "row_code": torch.from_numpy(self.row_code),
            "n_full": torch.from_numpy(self.n_full),
            "n_gap": torch.from_numpy(self.n_gap),
        }


@lru_cache(maxsize=None)
def removal_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What taking slot ``s`` from a takeable level of pattern ``p`` does, asked of ``Tower.play``.

    Returns ``(d_full (8, 3), d_gap (8, 3), topples (8, 3))``: the change in the number of
    full and of side-gap levels, and whether the tower falls (0 where no block is there).
    """
    from jenga_viz.tower import Tower

    d_full = np.zeros((8, 3), np.int64)
    d_gap = np.zeros((8, 3), np.int64)
    topples = np.zeros((8, 3), bool)
    for p in range(8):
        for slot in range(3):
            if not p >> slot & 1:
                continue
            # The level sits under two full levels: takeable, and nothing else can fall.
            after = Tower((p, _FULL, _FULL), "zwick").play((0, slot))
            q = after.levels[0]
            topples[p, slot] = after.collapsed
            d_full[p, slot] = int(q == _FULL) - int(p == _FULL)
            d_gap[p, slot] = int(q in _GAP_PATTERNS) - int(p in _GAP_PATTERNS)
    return d_full, d_gap, topples


def count_width(h_max: int) -> int:
    """Width of the count features: two one-hots over 0..h_max, top blocks (3), under class (4)."""
    return 2 * (h_max + 1) + 3 + 4


def towers_to_arrays(towers, h_max: int = H_MAX_DEFAULT) -> tuple[np.ndarray, np.ndarray]:
    """A list of :class:`~jenga_viz.tower.Tower` -> ``(patterns (n, h_max) uint8, heights (n,))``.

    ``patterns[i, k]`` is level ``k``'s bit pattern (bottom first), the layout
    :class:`~jenga_viz.batched.BatchedTowers` uses.
    """
    n = len(towers)
    patterns = np.zeros((n, h_max), dtype=np.uint8)
    heights = np.zeros(n, dtype=np.int64)
    for i, t in enumerate(towers):
        if t.height > h_max:
            raise ValueError(f"a tower of {t.height} levels does not fit the network's board of {h_max} rows")
        patterns[i, : t.height] = t.levels
        heights[i] = t.height
    return patterns, heights


def legal_mask_levels(patterns: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """``(B, H, 3)`` bool, bottom level first: legal removals by the rules of :class:`Tower`.

    Legal: a block present on a level strictly below the highest completed level (the
    top when it is full, else the level under it). Checked against ``Tower.legal_moves``
    in ``tests/test_versus.py``.
    """
    b, h = patterns.shape
    idx = np.arange(b)
    top = heights - 1
    top_full = patterns[idx, top] == _FULL
    highest_completed = np.where(top_full, top, top - 1)
    takeable = np.arange(h)[None, :] < highest_completed[:, None]
    bits = (patterns[:, :, None] >> np.arange(3)[None, None, :]) & 1
    return takeable[:, :, None] & bits.astype(bool)


def levels_mask_to_flat(mask_levels: np.ndarray) -> np.ndarray:
    """``(B, H, 3)`` bottom-first -> ``(B, 3H)`` in the seed's flat order (row 0 = top of board)."""
    b, h, _ = mask_levels.shape
    return mask_levels[:, ::-1, :].reshape(b, 3 * h)


def encode(patterns: np.ndarray, heights: np.ndarray, cfg: VersusNetConfig) -> Encoded:
    """Encode a batch of positions given as level patterns (bottom first) and heights."""
    patterns = np.asarray(patterns, dtype=np.uint8)
    heights = np.asarray(heights, dtype=np.int64)
    b, h = patterns.shape
    if h != cfg.h_max:
        raise ValueError(f"positions have {h} rows but the network expects {cfg.h_max}")
    idx = np.arange(b)
    lvl = np.arange(h)[None, :]
    exists = lvl < heights[:, None]
    top = heights - 1
    top_pat = patterns[idx, top]
    top_full = top_pat == _FULL
    highest_completed = np.where(top_full, top, top - 1)
    takeable = lvl < highest_completed[:, None]
    bits = ((patterns[:, :, None] >> np.arange(3)[None, None, :]) & 1).astype(np.float32)

    channels = [bits[:, ::-1, :]]                       # occupancy, seed row order
    if cfg.dir:
        direction = ((h - 1 - np.arange(h)) % 2 == 0).astype(np.float32)   # seed row order
        channels.append(np.broadcast_to(direction[None, :, None], (b, h, 3)))
    channels.append(np.broadcast_to(takeable[:, ::-1, None], (b, h, 3)).astype(np.float32))
    board = np.ascontiguousarray(np.stack(channels, axis=1), dtype=np.float32)

    centre = ((patterns == _CENTRE_ONLY) & exists).sum(1)
    sides_weighted = (((patterns == _SIDES_ONLY) & exists) * (lvl + 1)).sum(1) / h
    heu = np.stack([centre / h, sides_weighted], axis=1).astype(np.float32)
    if not cfg.heu:
        heu = np.zeros_like(heu)

    n_full = ((patterns == _FULL) & takeable).sum(1)
    n_gap = (np.isin(patterns, _GAP_PATTERNS) & takeable).sum(1)
    if cfg.count_features:
        top_blocks = _POPCOUNT[top_pat]
        under = patterns[idx, np.maximum(top - 1, 0)]
        under_kind = np.where(top_full | (top < 1), 3,
                              np.where(under == _FULL, 0, np.where(np.isin(under, _GAP_PATTERNS), 1, 2)))
        counts = np.zeros((b, count_width(h)), dtype=np.float32)
        counts[idx, n_full] = 1
        counts[idx, h + 1 + n_gap] = 1
        counts[idx, 2 * (h + 1) + top_blocks - 1] = 1
        counts[idx, 2 * (h + 1) + 3 + under_kind] = 1
    else:
        counts = np.zeros((b, 0), dtype=np.float32)

    parity = (np.arange(h) % 2)[None, :]
    row_code = (patterns.astype(np.int64) * 4 + takeable.astype(np.int64) * 2 + parity).astype(np.int64)
    if not cfg.dir:
        row_code = row_code - parity
    mask = levels_mask_to_flat(takeable[:, :, None] & bits.astype(bool))
    return Encoded(board, heu, counts, row_code, np.ascontiguousarray(mask),
                   n_full.astype(np.int64), n_gap.astype(np.int64))


# --- network -------------------------------------------------------------------------

class VersusQNet(nn.Module):
    """CNN + heuristic (+ count) features -> global embedding -> shared per-level head."""

    def __init__(self, cfg: VersusNetConfig):
        super().__init__()
        self.cfg = cfg
        h, c, hid = cfg.h_max, cfg.conv_channels, cfg.hidden
        in_ch = 1 + (1 if cfg.dir else 0) + 1
        # Kernel (2, 3) across two levels and all three slots, width padded (seed 6.3.1).
        self.conv = nn.Sequential(nn.Conv2d(in_ch, c, kernel_size=(2, 3), padding=(0, 1)), nn.ReLU())
        self.conv_fc = nn.Sequential(nn.Linear(c * (h - 1) * 3, hid), nn.ReLU())
        self.heu_fc = nn.Sequential(nn.Linear(2, 16), nn.ReLU())
        n_counts = count_width(h) if cfg.count_features else 0
        self.trunk = nn.Sequential(nn.Linear(hid + 16 + n_counts, hid), nn.ReLU(),
                                   nn.Linear(hid, hid), nn.ReLU())
        r = cfg.row_hidden
        # Only takeable rows can be moved from, so the head runs for takeable row codes
        # only (pattern x direction = 16 codes, x 3 slots); other rows are always masked.
        codes = np.array([c for c in range(32) if c >> 1 & 1])
        self.register_buffer("code_slot", torch.from_numpy(codes), persistent=False)
        self.row_embed = nn.Embedding(len(codes) * 3, r)     # (takeable row code, slot)
        self.row_from_global = nn.Linear(hid, r)
        if cfg.move_features:
            self.full_after = nn.Embedding(h + 2, r)
            self.gap_after = nn.Embedding(h + 2, r)
            if cfg.mod3_features:
                self.mod3_after = nn.Embedding(9, r)   # (full mod 3, gap mod 3)
            d_full, d_gap, _ = removal_table()
            pat = codes // 4
            self.register_buffer("d_full", torch.from_numpy(d_full[pat]).reshape(1, -1), persistent=False)
            self.register_buffer("d_gap", torch.from_numpy(d_gap[pat]).reshape(1, -1), persistent=False)
        # row code -> index among the takeable codes (non-takeable codes -> a padding row)
        lookup = np.full(32, len(codes), np.int64)
        lookup[codes] = np.arange(len(codes))
        self.register_buffer("code_index", torch.from_numpy(lookup), persistent=False)
        self.n_codes = len(codes)
        self.hidden2 = nn.Linear(r, r)
        self.out = nn.Linear(r, 1)

    def forward(self, board: torch.Tensor, heu: torch.Tensor, counts: torch.Tensor,
                row_code: torch.Tensor, n_full: torch.Tensor | None = None,
                n_gap: torch.Tensor | None = None) -> torch.Tensor:
        """Q-values ``(B, 3H)`` in the seed's flat action order (unmasked; rows that are not
        takeable read 0)."""
        b = board.shape[0]
        h = self.cfg.h_max
        x = self.conv(board).reshape(b, -1)
        parts = [self.conv_fc(x), self.heu_fc(heu)]
        if self.cfg.count_features:
            parts.append(counts)
        g = self.trunk(torch.cat(parts, dim=1))
        # Every (row code, slot) pair gets the same head output within a position, so the
        # head runs once per pair (48) rather than once per action (3H); rows look it up.
        pre = self.row_from_global(g)[:, None, :] + self.row_embed.weight[None]        # (B, 48, r)
        if self.cfg.move_features:
            f_after = (n_full[:, None] + self.d_full).clamp(0, h + 1)
            g_after = (n_gap[:, None] + self.d_gap).clamp(0, h + 1)
            pre = pre + self.full_after(f_after) + self.gap_after(g_after)
            if self.cfg.mod3_features:
                pre = pre + self.mod3_after((f_after % 3) * 3 + g_after % 3)
        q_pairs = self.out(torch.relu(self.hidden2(torch.relu(pre)))).reshape(b, self.n_codes, 3)
        q_pairs = torch.cat([q_pairs, q_pairs.new_zeros(b, 1, 3)], dim=1)             # padding row
        idx = self.code_index[row_code]                                                # (B, H)
        q_levels = q_pairs.gather(1, idx[:, :, None].expand(-1, -1, 3))                # (B, H, 3)
        return q_levels.flip(1).reshape(b, -1)

    def q_encoded(self, enc: Encoded) -> torch.Tensor:
        return self(**enc.to_torch())


def masked(q: torch.Tensor, mask: torch.Tensor | np.ndarray) -> torch.Tensor:
    """``q`` with illegal actions replaced by :data:`MASK_VALUE` (finite, so an empty mask is safe)."""
    m = torch.as_tensor(mask, dtype=torch.bool)
    return torch.where(m, q, torch.full_like(q, MASK_VALUE))
