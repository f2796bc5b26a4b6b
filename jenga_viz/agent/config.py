"""How a training run is configured: :class:`TrainConfig` (one docstring per field), the modes'
defaults, the named presets, and :func:`make_config`.

Every count is in environment moves (``total_steps``, ``learning_starts``, ``eps_decay_steps``,
``eval_every``, ``snapshot_every``), in both modes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from jenga_viz.agent.network import NetConfig
from jenga_viz.agent.validate import VALIDATION_SEEDS
from jenga_viz.tower import STABILITY_MODELS, h_max_for, reward_config

__all__ = ["TrainConfig", "MODES", "MODE_DEFAULTS", "PRESETS", "DEFAULT_PRESET", "SHARED_SOLO", "make_config",
           "VERSUS_MIN_LEVELS"]

MODES: tuple[str, ...] = ("solo", "versus")
#: The lowest starting height versus training draws games from (when ``--levels`` is above it).
VERSUS_MIN_LEVELS = 6


@dataclass
class TrainConfig:
    """Everything a training run needs; the defaults are the seed's choices where it made one."""

    #: ``solo`` (the seed's game) or ``versus`` (two players, self-play).
    mode: str = "solo"
    #: Starting height (solo); versus: the tallest, games start at ``min_levels..levels``.
    levels: int = 5
    #: Versus: the lowest starting height games are drawn from.
    min_levels: int = VERSUS_MIN_LEVELS
    #: Rules stability model (``zwick``, the solver's, or ``com``, the seed's local simulation).
    stability: str = "zwick"
    #: Environment: ``rules`` (the batched rules engine) or ``pybullet`` (slow; for fine-tuning).
    physics: str = "rules"
    #: pybullet: worker processes stepping the towers (0: in this process; the learner stays here).
    workers: int = 0
    #: pybullet: run the workers as Ray actors on this cluster (``local``: a Ray started here; None: processes).
    ray: str | None = None
    #: pybullet: how blocks come out (``teleport``, ``push``, ``tap``, ``feel``; the validation games
    #: play the same way) and whether pushes are careful (they stop when the tower answers: no move
    #: is made, the reward is 0, and the block is not offered again until another comes out).
    extract: str = "teleport"
    careful: bool = False
    #: pybullet (solo): physics seeds of the validation games (see ``validate.VALIDATION_SEEDS``).
    val_seeds: tuple[int, ...] = VALIDATION_SEEDS
    #: Directional channel (seed section 5.2).
    dir: bool = True
    #: Heuristic features (seed section 5.2).
    heu: bool = True
    #: Network head: ``fc`` (the seed's) or ``shared`` (one head for every level; versus).
    head: str = "fc"
    #: fc head: dueling (value + advantage).
    dueling: bool = False
    #: fc head: a per-level advantage head shared across levels, added to the FC one.
    local_head: bool = False
    #: Input channel of takeable levels, count features, and (shared head) move / mod-3 features.
    takeable: bool = False
    counts: bool = False
    move_features: bool = False
    mod3_features: bool = False
    #: Layer widths; 0 = the mode's (solo: scaled with the height, NetConfig.for_levels).
    channels: int = 0
    hidden: int = 0
    #: Fully connected layers after the concatenation; 0 = the mode's.
    joint_layers: int = 0
    #: Double DQN: the online net picks the next action, the target net values it.
    double: bool = False
    #: Moves per backup (1 = the seed's one-step target).
    n_step: int = 1
    #: Cut backups at moves that were not the current network's greedy choice (Watkins).
    nstep_cut: bool = False
    #: Huber loss instead of the seed's squared error.
    huber: bool = False
    #: Discount per move (per ply in versus).
    gamma: float = 0.99
    #: ``rmsprop`` (the seed's) or ``adam``.
    optimizer: str = "rmsprop"
    #: Learning rate (the seed's: 1e-4).
    lr: float = 1e-4
    #: Gradient norm clip (0 = none).
    grad_clip: float = 10.0
    #: Mini-batch size.
    batch_size: int = 64
    #: Replay capacity in transitions (the oldest are evicted).
    buffer_size: int = 50_000
    #: Games played at once (one move each per batched step).
    num_envs: int = 16
    #: Environment moves of random play before learning starts.
    learning_starts: int = 1_000
    #: Gradient updates per batched step.
    updates_per_step: int = 1
    #: Copy the online net to the target net every this many updates (the seed's Q* period).
    target_update: int = 500
    #: Epsilon at the start of learning, at the end of the decay, and the decay length in moves.
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 20_000
    #: Solo: the section 5.3 reward preset (``local``: -10 / +10, ``ros``: -50 / +100).
    reward_preset: str = "local"
    #: Rewards are multiplied by this before learning (keeps Q-values small; 1 = the seed's).
    reward_scale: float = 1.0
    #: Clip TD targets to ``[-target_clip, target_clip]`` (0: no clip; versus: 1, the outcome's range).
    target_clip: float = 0.0
    #: Total environment moves to train for.
    total_steps: int = 100_000
    #: Validation (and a checkpoint) every this many moves.
    eval_every: int = 5_000
    #: Also stop after this many games (0: no limit).
    total_episodes: int = 0
    #: Validate every this many games instead of every ``eval_every`` moves (0: by moves).
    eval_every_episodes: int = 0
    #: Stop as soon as a validation reaches the best score there is (solo: the solver's optimum) ...
    stop_at_optimum: bool = False
    #: ... but not before this many gradient updates (an untrained network can play a
    #: perfect game by luck: that is not a learnt agent).
    min_updates: int = 1_000
    #: Versus: the learner's opponent is itself with this probability, the random player
    #: with ``p_random``, else a past snapshot.
    p_self: float = 0.5
    p_random: float = 0.2
    #: Share of games that start from a random reachable position (exploring starts; solo: the
    #: positions ``eval --start random`` measures, see ``jenga_viz.positions``).
    p_random_start: float = 0.0
    #: Learn from every sampled transition or its mirror image (slot 0 <-> slot 2 below the top,
    #: an exact symmetry of the rules), drawn per sample: twice the experience for free.
    mirror: bool = False
    #: Versus: moves between snapshots added to the opponent pool, and how many are kept.
    snapshot_every: int = 64_000
    pool_size: int = 6
    #: Versus: how often a snapshot opponent plays a random move instead of its greedy one.
    snapshot_explore: float = 0.05
    #: Versus: winning positions per height in the validation set.
    val_per_height: int = 30
    #: Solo: validation also plays this many fixed random reachable positions (rules engine,
    #: against the solver); checkpoints are ranked by the fresh tower's score, then by the share
    #: of them played to the optimum (0: the fresh tower only).
    val_positions: int = 0
    #: Solo with ``val_positions``: the share of them a validation must play to the optimum to
    #: count as reaching it (``stop_at_optimum``, ``bench train``).
    val_bar: float = 1.0
    #: Random seed.
    seed: int = 0
    #: Checkpoint path (None: no checkpoints).
    out: str | None = None
    #: Metrics CSV path (None: none).
    metrics: str | None = None
    #: TensorBoard log folder for the same scalars (None: none; needs the ``tensorboard`` extra).
    tensorboard: str | None = None
    #: torch threads for this run (the machine is shared); restored afterwards.
    threads: int = 1
    #: Raise this thread's niceness by this much while training (0: leave it).
    nice: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """``ValueError`` naming the first bad field."""
        if self.mode not in MODES:
            raise ValueError(f"mode must be 'solo' or 'versus', got {self.mode!r}")
        hi = 30 if self.mode == "solo" else 18
        if isinstance(self.levels, bool) or not isinstance(self.levels, int) or not 2 <= self.levels <= hi:
            raise ValueError(f"levels must be a whole number from 2 to {hi} in {self.mode} mode, got {self.levels!r}")
        if self.physics not in ("rules", "pybullet"):
            raise ValueError(f"physics must be 'rules' or 'pybullet', got {self.physics!r}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or not 0 <= self.workers <= 256:
            raise ValueError(f"workers must be a whole number from 0 to 256, got {self.workers!r}")
        if self.physics != "pybullet" and (self.workers or self.ray):
            raise ValueError("workers and ray step pybullet towers: they need physics='pybullet'")
        from jenga_viz.physics_preview import check_extract_mode

        check_extract_mode(self.extract, self.careful)
        if self.physics != "pybullet" and self.extract != "teleport":
            raise ValueError(f"extract {self.extract!r} moves blocks in the physics: it needs physics='pybullet'")
        if not self.val_seeds or not all(isinstance(v, int) and not isinstance(v, bool) for v in self.val_seeds):
            raise ValueError(f"val_seeds must be one or more whole numbers, got {self.val_seeds!r}")
        self.val_seeds = tuple(self.val_seeds)
        if self.stability not in STABILITY_MODELS:
            raise ValueError(f"unknown stability model {self.stability!r}")
        if self.optimizer not in ("rmsprop", "adam"):
            raise ValueError(f"optimizer must be 'rmsprop' or 'adam', got {self.optimizer!r}")
        reward_config(self.reward_preset)
        for name in ("n_step", "batch_size", "buffer_size", "num_envs", "updates_per_step", "target_update",
                     "total_steps", "eval_every", "threads", "snapshot_every", "pool_size", "val_per_height",
                     "min_levels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a whole number >= 1, got {v!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {self.gamma}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0.0 <= self.eps_end <= self.eps_start <= 1.0:
            raise ValueError(f"epsilon must satisfy 0 <= eps_end <= eps_start <= 1, got eps_start {self.eps_start} "
                             f"and eps_end {self.eps_end}")
        if self.total_episodes < 0 or self.eval_every_episodes < 0:
            raise ValueError("total_episodes and eval_every_episodes must be >= 0")
        if self.learning_starts < 0 or self.eps_decay_steps < 1:
            raise ValueError("learning_starts must be >= 0 and eps_decay_steps >= 1")
        if not (0 <= self.p_self and 0 <= self.p_random and self.p_self + self.p_random <= 1):
            raise ValueError("p_self + p_random must lie in [0, 1] (the rest are past snapshots)")
        if isinstance(self.val_positions, bool) or not isinstance(self.val_positions, int) or self.val_positions < 0:
            raise ValueError(f"val_positions must be a whole number >= 0, got {self.val_positions!r}")
        if not 0.0 <= self.val_bar <= 1.0:
            raise ValueError(f"val_bar must lie in [0, 1], got {self.val_bar}")
        if not 0.0 <= self.p_random_start <= 1.0:
            raise ValueError(f"p_random_start must lie in [0, 1], got {self.p_random_start}")
        self.net_config()  # the network switches must make a network

    @property
    def heights(self) -> list[int]:
        """The starting heights games are drawn from."""
        if self.mode == "solo":
            return [self.levels]
        return list(range(min(self.min_levels, self.levels), self.levels + 1))

    @property
    def h_max(self) -> int:
        return h_max_for(self.levels)

    def net_config(self) -> NetConfig:
        if self.mode == "solo":
            base = NetConfig.for_levels(self.levels, dir=self.dir, heu=self.heu, dueling=self.dueling,
                                        local_head=self.local_head)
        else:
            base = NetConfig.for_versus(self.levels, dir=self.dir, heu=self.heu)
        kw = base.to_json()
        if self.mode == "versus" or self.head == "shared":
            kw.update(head=self.head, dueling=self.dueling, local_head=self.local_head, takeable=self.takeable,
                      counts=self.counts, move_features=self.move_features, mod3_features=self.mod3_features)
        for name in ("channels", "hidden", "joint_layers"):
            if getattr(self, name):
                kw[name] = getattr(self, name)
        try:
            return NetConfig(**kw)
        except ValueError as exc:
            raise ValueError(f"the network options do not make a network: {exc}") from None

    def options(self) -> dict[str, Any]:
        """The algorithm switches and hyper-parameters recorded in a checkpoint."""
        skip = {"out", "metrics", "tensorboard", "threads", "nice", "workers", "ray", "total_steps", "stop_at_optimum", "total_episodes",
                "eval_every_episodes", "min_updates"}
        return {k: v for k, v in asdict(self).items() if k not in skip}

    def epsilon(self, step: int) -> float:
        """The exploration rate at environment move ``step`` (1 during random collection)."""
        if step < self.learning_starts:
            return 1.0
        frac = min(1.0, (step - self.learning_starts) / self.eps_decay_steps)
        return self.eps_start + frac * (self.eps_end - self.eps_start)


#: What a mode is before any preset: the game, its opponents and its network.
MODE_DEFAULTS: dict[str, dict[str, Any]] = {
    "solo": {},
    "versus": dict(head="shared", takeable=True, counts=True, move_features=True, mod3_features=True,
                   nstep_cut=True, target_clip=1.0, num_envs=64, buffer_size=200_000, p_random_start=0.5),
}
#: The solo network of the ``tuned`` and ``physics`` presets: the seed's trunk (board, *Dir*, *Heu*)
#: plus the takeable channel and the count features, and one head shared by every level. Each
#: move teaches every level at once, which is what lets it learn from a few thousand moves.
SHARED_SOLO = dict(head="shared", dueling=False, local_head=False, takeable=True, counts=True, channels=4,
                   hidden=96, joint_layers=2)
#: Named learning algorithms, per mode. ``seed``: the paper's algorithm as written. ``tuned``: the
#: shipped rules agents' (solo: ``checkpoints/dqn-levels-NN``; versus: ``checkpoints/versus``), half
#: their games from random reachable positions and validated on random positions too.
#: ``physics``: the shipped pybullet agents', ``tuned`` for a budget of thousands of moves: four
#: towers in two banks, learning after 500 moves, exploration decaying over 4,000, mirror images,
#: and a learning rate of 1e-4 (at 3e-4 the greedy game fell back while exploration was high).
#: ``fc``: the first shipped agents' (the seed's fully connected head with a dueling and a
#: per-level head, fresh towers only), kept for the studies that used it.
#: A validation at the optimum counts after 100 updates in ``tuned`` and ``physics`` (1,000
#: elsewhere): besides the fresh tower they must play all 200 random positions to the optimum,
#: which no untrained network does (measured: 0-16 %), so one lucky game cannot pass.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "seed": {
        "solo": dict(double=False, dueling=False, n_step=1, huber=False, optimizer="rmsprop", lr=1e-4,
                     gamma=0.99, reward_scale=1.0),
        "versus": dict(double=False, n_step=1, huber=False, optimizer="rmsprop", lr=1e-4, gamma=0.99),
    },
    "tuned": {
        "solo": dict(**SHARED_SOLO, double=True, n_step=3, huber=True, optimizer="adam", lr=3e-4,
                     gamma=0.8, reward_scale=0.02, batch_size=128, num_envs=32, learning_starts=2_000,
                     eps_start=0.5, eps_end=0.02, eps_decay_steps=20_000, target_update=250, eval_every=2_000,
                     p_random_start=0.5, val_positions=200, min_updates=100),
        "versus": dict(double=True, n_step=128, huber=True, optimizer="adam", lr=1e-3, gamma=0.99,
                       batch_size=256, learning_starts=12_800, eps_start=1.0, eps_end=0.05,
                       eps_decay_steps=83_200, target_update=100, eval_every=32_000, total_steps=896_000),
    },
    "fc": {
        "solo": dict(double=True, dueling=True, local_head=True, n_step=3, huber=True, optimizer="adam", lr=1e-3,
                     gamma=0.8, reward_scale=0.02, batch_size=128, num_envs=32, learning_starts=2_000,
                     eps_start=0.5, eps_end=0.02, eps_decay_steps=20_000, target_update=250, eval_every=2_000),
    },
}
PRESETS["physics"] = {"solo": dict(PRESETS["tuned"]["solo"], num_envs=4, learning_starts=500, lr=1e-4,
                                   eps_decay_steps=4_000, eval_every=500, mirror=True, total_steps=10_000)}
#: The preset each world trains with unless told otherwise.
DEFAULT_PRESET = {"rules": "tuned", "pybullet": "physics"}


def make_config(preset: str = "tuned", mode: str = "solo", **overrides: Any) -> TrainConfig:
    """A :class:`TrainConfig` from a mode, a preset and overrides (``None`` overrides are ignored)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}: choose one of {', '.join(MODES)}")
    if mode not in PRESETS[preset]:
        raise ValueError(f"the {preset} preset is for {', '.join(PRESETS[preset])} play, not {mode}: choose one of "
                         f"{', '.join(p for p in PRESETS if mode in PRESETS[p])}")
    known = {f.name for f in fields(TrainConfig)}
    kw: dict[str, Any] = {"mode": mode, **MODE_DEFAULTS[mode], **PRESETS[preset][mode]}
    for k, v in overrides.items():
        if k not in known:
            raise ValueError(f"unknown training option {k!r}")
        if v is not None:
            kw[k] = v
    return TrainConfig(**kw)
