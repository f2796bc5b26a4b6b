"""The one Q-network, for solo and versus play (the seed's sections 5.2 and 6.3.1, plus).

Position (:mod:`jenga_viz.agent.encoding`) -> one Q-value per flat action
``(H_max - 1 - level) * 3 + slot``. The trunk is the seed's: the ``H_max x 3`` board (with
the *Dir* channel, optionally a *takeable* channel) through ``(2, 3)`` convolutions with
the width padded by one on each side, flattened into a fully connected embedding; the
*Heu* features through a layer of their own (and optionally the *count* features, as
they are) concatenated with it; then ``joint_layers`` fully connected layers. Heads:

* ``head="fc"`` (the seed's): a fully connected layer to the ``3 * H_max`` Q-values, with
  options ``dueling`` (``V(s) + A(s, a) - mean A``) and ``local_head`` (a per-level
  advantage from a second ``(2, 3)`` convolution, shared by every level, added to the
  fully connected one; with ``zero_init_fc_head`` the FC advantages start at zero so a
  rarely trained action falls back on what the shared head learnt);
* ``head="shared"``: one head for every (level, slot): ``out(relu(W2 relu(A g + E[code, s]
  + M_full[n_full'] + M_gap[n_gap'] (+ M_mod3[...]))))`` with ``g`` the joint embedding,
  ``code`` the level's row code and ``n_full'``/``n_gap'`` the counts of takeable full and
  side-gap levels the removal leaves (``move_features``; modulo 3 too with
  ``mod3_features``: the game is nim-like and its verdicts repeat with period 3). The same
  weights serve every level, which lets one model play many heights on a padded board.

The layer widths grow with the height (:meth:`NetConfig.for_levels`) for solo play;
:meth:`NetConfig.for_versus` is the versus model's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
from torch import nn

from jenga_viz.agent.encoding import TAKEABLE_CODES, Encoded, count_width, encode, removal_table
from jenga_viz.tower import h_max_for

__all__ = ["NetConfig", "QNetwork", "RowConv2d", "HEADS"]

HEADS: tuple[str, ...] = ("fc", "shared")


@dataclass(frozen=True)
class NetConfig:
    """Architecture of a :class:`QNetwork`; stored in every checkpoint's metadata."""

    #: The tallest starting height the network plays (its board has ``h_max`` rows).
    levels: int
    #: Board rows: ``3 * levels - 2`` (the seed's H_max).
    h_max: int
    #: Directional input channel (seed section 5.2).
    dir: bool = True
    #: Heuristic features (seed section 5.2) through their own layer.
    heu: bool = True
    #: An input channel marking the levels a block may be taken from.
    takeable: bool = False
    #: One-hot counts of takeable full / side-gap levels and the top's state, as inputs.
    counts: bool = False
    #: ``fc`` (one output per flat action) or ``shared`` (one head for every level).
    head: str = "fc"
    #: fc head: value + advantage instead of a plain linear head.
    dueling: bool = True
    #: Convolution channels.
    channels: int = 16
    #: Width of the fully connected layers.
    hidden: int = 128
    #: Width of the heuristic features' own layer.
    heu_hidden: int = 16
    #: Number of (2, 3) convolution layers.
    conv_layers: int = 1
    #: Fully connected layers after the concatenation.
    joint_layers: int = 1
    #: fc head: add a per-level advantage term shared by all levels (a convolutional head).
    local_head: bool = False
    #: fc head with ``local_head``: start the fully connected advantage layer at zero.
    zero_init_fc_head: bool = False
    #: shared head: width of its hidden layers.
    row_hidden: int = 32
    #: shared head: the counts each removal leaves as inputs.
    move_features: bool = False
    #: shared head: those counts modulo 3 as well (needs ``move_features``).
    mod3_features: bool = False

    def __post_init__(self) -> None:
        for name in ("levels", "h_max", "channels", "hidden", "heu_hidden", "conv_layers", "joint_layers",
                     "row_hidden"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"network {name} must be a whole number >= 1, got {v!r}")
        if self.h_max < h_max_for(self.levels):
            raise ValueError(f"a board of {self.h_max} rows is too small for {self.levels} levels")
        if self.head not in HEADS:
            raise ValueError(f"network head must be one of {', '.join(HEADS)}, got {self.head!r}")
        if not 1 <= self.conv_layers < self.h_max:
            raise ValueError(f"conv_layers must lie in 1..{self.h_max - 1}, got {self.conv_layers}")
        if self.mod3_features and not self.move_features:
            raise ValueError("mod3_features needs move_features")
        if self.head == "shared" and (self.dueling or self.local_head):
            raise ValueError("dueling and local_head belong to the fc head")

    @classmethod
    def for_levels(cls, levels: int, *, dir: bool = True, heu: bool = True, dueling: bool = True,
                   local_head: bool = False) -> "NetConfig":
        """Solo play: the seed's "scale the model complexity with the height"."""
        if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2:
            raise ValueError(f"levels must be a whole number >= 2, got {levels!r}")
        return cls(levels=levels, h_max=h_max_for(levels), dir=dir, heu=heu, dueling=dueling,
                   channels=min(24, 8 + levels // 2), hidden=64 + 4 * levels, local_head=local_head,
                   zero_init_fc_head=local_head)

    @classmethod
    def for_versus(cls, levels: int = 18, *, dir: bool = True, heu: bool = True) -> "NetConfig":
        """Versus play: one model for every starting height up to ``levels``, on a padded board."""
        if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2:
            raise ValueError(f"levels must be a whole number >= 2, got {levels!r}")
        return cls(levels=levels, h_max=h_max_for(levels), dir=dir, heu=heu, takeable=True, counts=True,
                   head="shared", dueling=False, channels=4, hidden=96, joint_layers=2, row_hidden=32,
                   move_features=True, mod3_features=True)

    @classmethod
    def from_json(cls, data: object) -> "NetConfig":
        """The inverse of :meth:`to_json`; ``ValueError`` for unknown or bad fields."""
        if not isinstance(data, dict):
            raise ValueError("network metadata is not a JSON object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown network options {unknown}")
        try:
            return cls(**data)
        except TypeError as exc:
            raise ValueError(str(exc)) from None

    def to_json(self) -> dict:
        return asdict(self)

    @property
    def n_actions(self) -> int:
        return 3 * self.h_max

    @property
    def needs_masks(self) -> bool:
        """Whether encoding a position needs the rules' legal-move masks."""
        return self.takeable or self.counts or self.head == "shared"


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


class SharedLevelHead(nn.Module):
    """One head for every (level, slot): see the module docstring (``head="shared"``).

    Every (takeable row code, slot) pair gets the same output within a position, so the
    head runs once per pair (48) rather than once per action (``3 * H_max``), and the
    levels look their values up. Rows that are not takeable read 0 (they are always masked).
    """

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        r, h = cfg.row_hidden, cfg.h_max
        codes = TAKEABLE_CODES
        self.n_codes = len(codes)
        self.row_embed = nn.Embedding(self.n_codes * 3, r)     # (takeable row code, slot)
        self.row_from_global = nn.Linear(cfg.hidden, r)
        if cfg.move_features:
            self.full_after = nn.Embedding(h + 2, r)
            self.gap_after = nn.Embedding(h + 2, r)
            if cfg.mod3_features:
                self.mod3_after = nn.Embedding(9, r)             # (full mod 3, gap mod 3)
            d_full, d_gap, _ = removal_table()
            pat = codes // 4
            self.register_buffer("d_full", torch.from_numpy(d_full[pat]).reshape(1, -1), persistent=False)
            self.register_buffer("d_gap", torch.from_numpy(d_gap[pat]).reshape(1, -1), persistent=False)
        lookup = np.full(32, self.n_codes, np.int64)             # other codes -> a padding row of zeros
        lookup[codes] = np.arange(self.n_codes)
        self.register_buffer("code_index", torch.from_numpy(lookup), persistent=False)
        self.hidden2 = nn.Linear(r, r)
        self.out = nn.Linear(r, 1)

    def forward(self, g: torch.Tensor, enc: Encoded) -> torch.Tensor:
        b, h = g.shape[0], self.cfg.h_max
        pre = self.row_from_global(g)[:, None, :] + self.row_embed.weight[None]          # (B, 48, r)
        if self.cfg.move_features:
            assert enc.n_full is not None and enc.n_gap is not None
            f_after = (enc.n_full[:, None] + self.d_full).clamp(0, h + 1)
            g_after = (enc.n_gap[:, None] + self.d_gap).clamp(0, h + 1)
            pre = pre + self.full_after(f_after) + self.gap_after(g_after)
            if self.cfg.mod3_features:
                pre = pre + self.mod3_after((f_after % 3) * 3 + g_after % 3)
        q_pairs = self.out(torch.relu(self.hidden2(torch.relu(pre)))).reshape(b, self.n_codes, 3)
        q_pairs = torch.cat([q_pairs, q_pairs.new_zeros(b, 1, 3)], dim=1)
        assert enc.row_code is not None
        idx = self.code_index[enc.row_code]                                                # (B, H)
        q_levels = q_pairs.gather(1, idx[:, :, None].expand(-1, -1, 3))                    # (B, H, 3)
        return q_levels.flip(1).reshape(b, 3 * h)


class QNetwork(nn.Module):
    """Board (+ Dir, + takeable) -> CNN embedding; (+ Heu -> own layer, + counts); joint FC; a head."""

    def __init__(self, cfg: NetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        in_ch = 1 + int(cfg.dir) + int(cfg.takeable)
        layers: list[nn.Module] = []
        ch = in_ch
        for _ in range(cfg.conv_layers):
            # Kernel (2, 3): two neighbouring levels x all three slots; width padded by 1.
            layers += [RowConv2d(ch, c), nn.ReLU()]
            ch = c
        self.conv = nn.Sequential(*layers, nn.Flatten())
        self.embed = nn.Sequential(nn.Linear(c * (cfg.h_max - cfg.conv_layers) * 3, cfg.hidden), nn.ReLU())
        joint_in = cfg.hidden
        if cfg.heu:
            self.heu_fc = nn.Sequential(nn.Linear(2, cfg.heu_hidden), nn.ReLU())
            joint_in += cfg.heu_hidden
        if cfg.counts:
            joint_in += count_width(cfg.h_max)
        joint: list[nn.Module] = []
        for _ in range(cfg.joint_layers):
            joint += [nn.Linear(joint_in, cfg.hidden), nn.ReLU()]
            joint_in = cfg.hidden
        self.joint = nn.Sequential(*joint)
        if cfg.head == "shared":
            self.level_head = SharedLevelHead(cfg)
            return
        self.advantage = nn.Linear(cfg.hidden, cfg.n_actions)
        if cfg.zero_init_fc_head:
            nn.init.zeros_(self.advantage.weight)
            nn.init.zeros_(self.advantage.bias)
        if cfg.local_head:
            # Row i sees level i and the one above it (a zero row is padded on top).
            self.local_conv = RowConv2d(in_ch, c)
            self.local_fc = nn.Sequential(nn.Linear(3 * c, 32), nn.ReLU(), nn.Linear(32, 3))
        if cfg.dueling:
            self.value = nn.Linear(cfg.hidden, 1)

    def forward(self, enc: Encoded) -> torch.Tensor:
        """Encoded positions -> ``(N, 3 * H_max)`` Q-values (unmasked)."""
        cfg = self.cfg
        boards = enc.board
        n, ch, h, w = boards.shape
        rows = boards.permute(0, 2, 3, 1).reshape(n, h, w * ch)
        parts = [self.embed(self.conv(rows))]
        if cfg.heu:
            if enc.heu is None:
                raise ValueError("this network uses heuristic features: encode them")
            parts.append(self.heu_fc(enc.heu))
        if cfg.counts:
            if enc.counts is None:
                raise ValueError("this network uses count features: encode them")
            parts.append(enc.counts)
        x = self.joint(torch.cat(parts, dim=1) if len(parts) > 1 else parts[0])
        if cfg.head == "shared":
            return self.level_head(x, enc)
        adv = self.advantage(x)
        if cfg.local_head:
            padded = torch.cat([rows.new_zeros(n, 1, w * ch), rows], dim=1)
            adv = adv + self.local_fc(torch.relu(self.local_conv(padded))).reshape(n, 3 * h)
        if not cfg.dueling:
            return adv
        return self.value(x) + adv - adv.mean(dim=1, keepdim=True)

    def q_patterns(self, patterns: np.ndarray, masks: np.ndarray | None = None) -> torch.Tensor:
        """Q-values for ``(n, h_max)`` patterns (no masking); ``masks`` where the encoding needs them."""
        return self(encode(patterns, self.cfg, masks))
