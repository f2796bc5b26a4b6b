"""The seed's Q-network (sections 5.2 and 6.3.1) and the encodings it reads.

Input: the ``H_max x 3`` occupancy board (row ``i`` is level ``H_max - 1 - i``), plus
optionally

* *Dir* -- a second input channel whose rows alternate 1/0 with the level direction
  (:func:`jenga_viz.tower.direction_channel`), and
* *Heu* -- two heuristic features, the number of ``[0,1,0]`` levels and the number of
  ``[1,0,1]`` levels weighted by their height, passed through a fully connected layer of
  their own and concatenated with the convolutional embedding.

The convolutions use kernel ``(2, 3)`` with the width padded by one on each side, so a
filter sees two neighbouring levels and all three blocks of each without losing the edge
slots. A fully connected head maps the joint embedding to one Q-value per flat action
(``3 * H_max``). An optional dueling head splits it into a state value and advantages.
The layer widths grow with the tower height (:meth:`NetConfig.for_levels`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from jenga_viz.tower import PATTERN_CENTRE_ONLY, PATTERN_SIDES_ONLY, direction_channel, h_max_for

__all__ = ["NetConfig", "QNetwork", "RowConv2d", "heuristic_features", "encode_patterns", "patterns_to_boards"]

#: Pattern -> its three slots as 0/1 (one board row).
_SLOT_BITS = np.array([[p >> s & 1 for s in range(3)] for p in range(8)], dtype=np.float32)


@dataclass(frozen=True)
class NetConfig:
    """Architecture of a :class:`QNetwork`; stored in every checkpoint."""

    #: Starting height the network plays (its board has ``h_max`` rows).
    levels: int
    #: Board rows: ``3 * levels - 2`` (the seed's H_max).
    h_max: int
    #: Directional channel on/off.
    dir: bool = True
    #: Heuristic features on/off.
    heu: bool = True
    #: Dueling head (value + advantage) instead of a plain linear head.
    dueling: bool = True
    #: Convolution channels.
    channels: int = 16
    #: Width of the fully connected layers.
    hidden: int = 128
    #: Width of the heuristic features' own layer.
    heu_hidden: int = 16
    #: Number of (2, 3) convolution layers.
    conv_layers: int = 1
    #: Add a per-level advantage term shared by all levels (a convolutional head) to the
    #: fully connected one: what is learnt about one level's pattern carries to every level.
    local_head: bool = False
    #: Start the fully connected advantage layer at zero (with ``local_head``): an action's
    #: own weights only move when that action is trained, so a rarely tried action falls
    #: back on what the shared per-level head learnt instead of on random weights.
    zero_init_fc_head: bool = False

    @classmethod
    def for_levels(cls, levels: int, *, dir: bool = True, heu: bool = True, dueling: bool = True,
                   local_head: bool = False) -> "NetConfig":
        """The seed's "scale the model complexity with the height": wider layers for taller towers."""
        if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2:
            raise ValueError(f"levels must be a whole number >= 2, got {levels!r}")
        return cls(levels=levels, h_max=h_max_for(levels), dir=dir, heu=heu, dueling=dueling,
                   channels=min(24, 8 + levels // 2), hidden=64 + 4 * levels, local_head=local_head,
                   zero_init_fc_head=local_head)

    def to_json(self) -> dict:
        return asdict(self)

    @property
    def n_actions(self) -> int:
        return 3 * self.h_max


def patterns_to_boards(patterns: np.ndarray) -> np.ndarray:
    """``(n, h_max)`` level patterns (bottom first) -> ``(n, h_max, 3)`` float32 boards, row 0 the highest level."""
    return _SLOT_BITS.take(np.ascontiguousarray(patterns[:, ::-1]), axis=0)


def heuristic_features(patterns: np.ndarray) -> np.ndarray:
    """The seed's heuristic features, ``(n, 2)`` float32, both scaled by ``1 / h_max``.

    0: number of levels matching ``[0,1,0]``; 1: sum over ``[1,0,1]`` levels of their
    height ``level + 1`` (divided by ``h_max`` once more, so it stays below ``h_max/2``).
    """
    h = patterns.shape[1]
    centre = (patterns == PATTERN_CENTRE_ONLY).sum(axis=1)
    heights = np.arange(1, h + 1, dtype=np.float32)
    sides = ((patterns == PATTERN_SIDES_ONLY) * heights).sum(axis=1) / h
    return np.stack([centre / h, sides / h], axis=1).astype(np.float32)


def encode_patterns(patterns: np.ndarray, cfg: NetConfig) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Network inputs for ``(n, h_max)`` patterns: ``(n, C, h_max, 3)`` board (+ Dir) and the ``(n, 2)`` features."""
    pats = np.asarray(patterns, dtype=np.uint8)
    if pats.ndim != 2 or pats.shape[1] != cfg.h_max:
        raise ValueError(f"patterns must have shape (n, {cfg.h_max}), got {pats.shape}")
    boards = torch.from_numpy(patterns_to_boards(pats)).unsqueeze(1)
    if cfg.dir:
        d = torch.from_numpy(direction_channel(cfg.h_max).astype(np.float32))
        boards = torch.cat([boards, d.expand(boards.shape[0], 1, cfg.h_max, 3)], dim=1)
    heu = torch.from_numpy(heuristic_features(pats)) if cfg.heu else None
    return boards, heu


class RowConv2d(nn.Module):
    """A ``Conv2d`` with kernel ``(2, 3)``, stride 1 and the width padded by 1 on each side.

    Same weights (``weight`` of shape ``(out, in, 2, 3)``, ``bias``) and the same result as
    ``nn.Conv2d(in, out, (2, 3), padding=(0, 1))``, computed as one matrix product over
    pairs of neighbouring rows: on this tiny width, PyTorch's CPU convolution is ~30x
    slower than the equivalent banded matmul. Works on row-major activations
    ``(N, H, 3 * in)`` (index ``w * in + c``) and returns ``(N, H - 1, 3 * out)``.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        ref = nn.Conv2d(in_channels, out_channels, kernel_size=(2, 3), padding=(0, 1))
        self.weight = nn.Parameter(ref.weight.detach().clone())
        self.bias = nn.Parameter(ref.bias.detach().clone())
        self.in_channels, self.out_channels = in_channels, out_channels
        # shift[w_in, w_out, k] = 1 where input column w_in meets kernel column k at output w_out.
        shift = torch.zeros(3, 3, 3)
        for wi in range(3):
            for wo in range(3):
                k = wi - wo + 1
                if 0 <= k <= 2:
                    shift[wi, wo, k] = 1.0
        self.register_buffer("shift", shift, persistent=False)

    def banded_weight(self) -> torch.Tensor:
        """``(2 * 3 * in, 3 * out)`` matrix: rows (dh, w_in, c_in), columns (w_out, c_out)."""
        big = torch.einsum("iok,abdk->diboa", self.shift, self.weight)
        return big.reshape(2 * 3 * self.in_channels, 3 * self.out_channels)

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        pairs = torch.cat([rows[:, :-1], rows[:, 1:]], dim=2)
        return pairs @ self.banded_weight() + self.bias.repeat(3)


class QNetwork(nn.Module):
    """Board (+ Dir channel) -> CNN embedding; (+ Heu -> own FC layer); concat -> FC -> ``3 * H_max`` Q-values."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        if not 1 <= cfg.conv_layers < cfg.h_max:
            raise ValueError(f"conv_layers must lie in 1..{cfg.h_max - 1}, got {cfg.conv_layers}")
        self.cfg = cfg
        c = cfg.channels
        layers: list[nn.Module] = []
        in_ch = 2 if cfg.dir else 1
        for _ in range(cfg.conv_layers):
            # Kernel (2, 3): two neighbouring levels x all three slots; width padded by 1.
            layers += [RowConv2d(in_ch, c), nn.ReLU()]
            in_ch = c
        self.conv = nn.Sequential(*layers, nn.Flatten())
        conv_out = c * (cfg.h_max - cfg.conv_layers) * 3
        self.embed = nn.Sequential(nn.Linear(conv_out, cfg.hidden), nn.ReLU())
        joint = cfg.hidden
        if cfg.heu:
            self.heu_fc = nn.Sequential(nn.Linear(2, cfg.heu_hidden), nn.ReLU())
            joint += cfg.heu_hidden
        self.joint = nn.Sequential(nn.Linear(joint, cfg.hidden), nn.ReLU())
        self.advantage = nn.Linear(cfg.hidden, cfg.n_actions)
        if cfg.zero_init_fc_head:
            nn.init.zeros_(self.advantage.weight)
            nn.init.zeros_(self.advantage.bias)
        if cfg.local_head:
            # Row i sees level i and the one above it (a zero row is padded on top).
            self.local_conv = RowConv2d(2 if cfg.dir else 1, c)
            self.local_fc = nn.Sequential(nn.Linear(3 * c, 32), nn.ReLU(), nn.Linear(32, 3))
        if cfg.dueling:
            self.value = nn.Linear(cfg.hidden, 1)

    def forward(self, boards: torch.Tensor, heu: torch.Tensor | None = None) -> torch.Tensor:
        """``boards`` ``(N, C, H_max, 3)`` (C = 2 with Dir), ``heu`` ``(N, 2)`` -> ``(N, 3 * H_max)`` Q-values."""
        n, ch, h, w = boards.shape
        rows = boards.permute(0, 2, 3, 1).reshape(n, h, w * ch)
        x = self.embed(self.conv(rows))
        local = None
        if self.cfg.local_head:
            padded = torch.cat([rows.new_zeros(n, 1, w * ch), rows], dim=1)
            local = self.local_fc(torch.relu(self.local_conv(padded))).reshape(n, 3 * h)
        if self.cfg.heu:
            if heu is None:
                raise ValueError("this network uses heuristic features: pass them")
            x = torch.cat([x, self.heu_fc(heu)], dim=1)
        x = self.joint(x)
        adv = self.advantage(x)
        if local is not None:
            adv = adv + local
        if not self.cfg.dueling:
            return adv
        return self.value(x) + adv - adv.mean(dim=1, keepdim=True)

    def q_patterns(self, patterns: np.ndarray) -> torch.Tensor:
        """Q-values for ``(n, h_max)`` patterns (no masking)."""
        boards, heu = encode_patterns(patterns, self.cfg)
        return self(boards, heu)
