"""Deep Q-learning for Jenga, solo or versus: the seed's Appendix II, plus what the seed lacked.

Read top to bottom: the configuration (:class:`TrainConfig`, one docstring per field; the
presets), the metrics log (CleanRL's names), and the loop (:class:`Trainer`). The pieces
are their own modules: the network (:mod:`~jenga_viz.agent.network`), the TD target
(:mod:`~jenga_viz.agent.targets`), n-step backups and replay
(:mod:`~jenga_viz.agent.replay`), the games and seats (:mod:`~jenga_viz.agent.play`), the
validation score (:mod:`~jenga_viz.agent.validate`) and checkpoints
(:mod:`~jenga_viz.agent.checkpoint`).

The seed's framework: random moves until ``learning_starts``, then epsilon-greedy;
transitions go to a replay buffer of fixed capacity that evicts the oldest; mini-batches
are sampled from it; a target network is copied from the online one every
``target_update`` updates; invalid actions are masked with a large negative finite value.

The two modes are one loop with other parameters, not two copies:

* ``mode="solo"``: the seed's game (build the tallest tower); the reward is the seed's
  (section 5.3); a backup's factor is ``+gamma`` per move; validation is one greedy game.
* ``mode="versus"``: the two-player game (who topples, or is left with only toppling
  moves, loses), by self-play; the reward is the outcome from the mover's view, every
  position is valued for the player to move, so a backup's factor is ``-gamma`` per ply
  (negamax); the learner's opponent is drawn per game from itself, the random player and
  past snapshots; backups are cut at moves that were not the current network's greedy
  choice; validation is the value kept on winning positions (scored by the solver).

Every count is in environment moves (``total_steps``, ``learning_starts``,
``eps_decay_steps``, ``eval_every``, ``snapshot_every``), in both modes.
"""

from __future__ import annotations

import csv
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from jenga_viz.agent.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from jenga_viz.agent.encoding import encode
from jenga_viz.agent.network import NetConfig, QNetwork
from jenga_viz.agent.play import Games, PhysicsGames, RulesGames, Seats, banks_of
from jenga_viz.agent.replay import NStepBackups, ReplayBuffer
from jenga_viz.agent.targets import td_targets
from jenga_viz.agent.validate import VALIDATION_SEEDS, GreedyGame, PhysicsGreedyGames, Validator, ValueKept
from jenga_viz.tower import STABILITY_MODELS, h_max_for, reward_config

__all__ = ["TrainConfig", "MODES", "PRESETS", "make_config", "MetricsLog", "Trainer", "VERSUS_MIN_LEVELS"]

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
    #: positions ``eval --start random`` measures, see ``agent.positions``).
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
        skip = {"out", "metrics", "threads", "nice", "workers", "ray", "total_steps", "stop_at_optimum", "total_episodes",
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
#: Named learning algorithms, per mode. ``seed``: the paper's algorithm as written.
#: ``tuned``: the shipped agents' (solo: ``checkpoints/dqn-levels-NN``; versus: ``checkpoints/versus``).
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "seed": {
        "solo": dict(double=False, dueling=False, n_step=1, huber=False, optimizer="rmsprop", lr=1e-4,
                     gamma=0.99, reward_scale=1.0),
        "versus": dict(double=False, n_step=1, huber=False, optimizer="rmsprop", lr=1e-4, gamma=0.99),
    },
    "tuned": {
        "solo": dict(double=True, dueling=True, local_head=True, n_step=3, huber=True, optimizer="adam", lr=1e-3,
                     gamma=0.8, reward_scale=0.02, batch_size=128, num_envs=32, learning_starts=2_000,
                     eps_start=0.5, eps_end=0.02, eps_decay_steps=20_000, target_update=250, eval_every=2_000),
        "versus": dict(double=True, n_step=128, huber=True, optimizer="adam", lr=1e-3, gamma=0.99,
                       batch_size=256, learning_starts=12_800, eps_start=1.0, eps_end=0.05,
                       eps_decay_steps=83_200, target_update=100, eval_every=32_000, total_steps=896_000),
    },
}


def make_config(preset: str = "tuned", mode: str = "solo", **overrides: Any) -> TrainConfig:
    """A :class:`TrainConfig` from a mode, a preset and overrides (``None`` overrides are ignored)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}: choose one of {', '.join(MODES)}")
    known = {f.name for f in fields(TrainConfig)}
    kw: dict[str, Any] = {"mode": mode, **MODE_DEFAULTS[mode], **PRESETS[preset][mode]}
    for k, v in overrides.items():
        if k not in known:
            raise ValueError(f"unknown training option {k!r}")
        if v is not None:
            kw[k] = v
    return TrainConfig(**kw)


# --- metrics ------------------------------------------------------------------------------

class MetricsLog:
    """Long-format CSV (``step,games,wall_s,name,value``) with CleanRL's names; TensorBoard too when installed.

    Names: ``charts/episodic_return``, ``charts/episodic_length``, ``charts/epsilon``,
    ``charts/SPS``, ``losses/td_loss``, ``losses/q_values``, the validator's ``eval/...``
    and, in versus play, ``charts/win_rate_vs_random`` and ``charts/win_rate_vs_pool``.
    A metrics file that cannot be opened or written (read-only folder, full disk) is
    reported once through ``warn`` and dropped: losing metrics never stops training.
    """

    def __init__(self, path: str | None, append: bool, warn: Callable[[str], None] = lambda _msg: None) -> None:
        self._f = None
        self._tb = None
        self._warn = warn
        self._path = path
        self.start = time.perf_counter()
        if path:
            try:
                Path(path).parent.mkdir(parents=True, exist_ok=True)
                new = not (append and Path(path).exists())
                self._f = open(path, "a" if not new else "w", newline="")
                self._w = csv.writer(self._f)
                if new:
                    self._w.writerow(["step", "games", "wall_s", "name", "value"])
            except OSError as exc:
                self._drop(exc)
                return
            try:  # optional
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(Path(path).with_suffix("")) + "_tb")
            except Exception:
                self._tb = None

    def _drop(self, exc: OSError) -> None:
        self._warn(f"metrics file {self._path} cannot be written ({exc.strerror or exc}); training goes on without it")
        if self._f is not None:
            try:
                self._f.close()
            except OSError:
                pass
        self._f = None

    def log(self, step: int, games: int, name: str, value: float) -> None:
        if self._f is not None:
            try:
                self._w.writerow([step, games, f"{time.perf_counter() - self.start:.3f}", name, f"{value:.6g}"])
            except OSError as exc:
                self._drop(exc)
        if self._tb is not None:
            self._tb.add_scalar(name, value, step)

    def _file_op(self, op: Callable[[Any], None]) -> None:
        """``op(file)``, dropping the file (with one warning) if the write fails."""
        if self._f is not None:
            try:
                op(self._f)
            except OSError as exc:
                self._drop(exc)

    def flush(self) -> None:
        self._file_op(lambda f: f.flush())

    def close(self) -> None:
        self._file_op(lambda f: f.close())
        self._f = None
        if self._tb is not None:
            self._tb.close()


def _set_nice(n: int) -> None:
    if n > 0 and hasattr(os, "setpriority"):
        try:  # Linux: a thread id names just this thread
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + n)
        except OSError:
            pass


def make_games(cfg: TrainConfig) -> Games:
    """The games ``cfg`` trains on: the batched rules engine, or pybullet towers (in ``cfg.workers``
    worker processes, or Ray actors with ``cfg.ray``)."""
    kw = dict(game=cfg.mode, reward_preset=cfg.reward_preset, p_random_start=cfg.p_random_start, seed=cfg.seed)
    if cfg.physics == "rules":
        return RulesGames(cfg.num_envs, cfg.heights, cfg.h_max, cfg.stability, **kw)
    workers = cfg.workers or (1 if cfg.ray else 0)
    return PhysicsGames(cfg.num_envs, cfg.heights, cfg.h_max, cfg.stability, **kw, workers=workers,
                        backend="ray" if cfg.ray else "process", ray_address=cfg.ray)


def make_validator(cfg: TrainConfig) -> Validator:
    """How ``cfg``'s network is scored: greedy games in the world it trains on (solo: the rules
    engine, or pybullet towers with fixed seeds), or the value kept (versus, by the solver)."""
    if cfg.mode == "solo":
        if cfg.physics == "pybullet":
            return PhysicsGreedyGames(cfg.levels, cfg.val_seeds, cfg.stability, cfg.reward_preset, cfg.val_positions)
        return GreedyGame(cfg.levels, cfg.stability, cfg.reward_preset, cfg.val_positions)
    return ValueKept(cfg.heights, cfg.val_per_height)


def best_path(out: str | os.PathLike) -> Path:
    """Where a pybullet run keeps its best-validated checkpoint beside ``out`` (the latest)."""
    out = Path(out)
    return out.with_name(f"{out.stem}-best{out.suffix}")


#: Options a resumed run must share with its checkpoint (they change what the values mean).
_RESUME_SAME = ("mode", "double", "n_step", "nstep_cut", "huber", "gamma", "reward_preset", "reward_scale",
                "stability", "target_clip")


@dataclass
class _InFlight:
    """A bank's step that is playing: what the trainer chose, to pair with what comes back."""

    ticket: Any
    obs: np.ndarray
    masks: np.ndarray
    actions: np.ndarray
    on_policy: np.ndarray
    learner_moved: np.ndarray
    eps: float
    count: int  #: moves in it (fewer than the bank's towers only at the end of a run)


def _rank(v: dict[str, Any]) -> tuple[float, float]:
    """How validations are ordered: the score, then the share of random positions played to the optimum."""
    return float(v["score"]), float(v.get("random_optimal_share", 0.0))


class Trainer:
    """A DQN training run, solo or versus; usable from a background thread.

    ``Trainer(config).run(stop_event, on_checkpoint=callable(path, metadata))`` trains until
    ``total_steps`` moves, the stop event, or (with ``stop_at_optimum``) a validation at
    the best score there is. Every ``eval_every`` moves it validates and writes a
    checkpoint to ``config.out`` atomically. ``resume``: continue from a checkpoint (its
    network, target network and optimizer state when it has them, its step, game and
    update counts, so the epsilon schedule, a function of the step, carries on; the
    replay buffer and the opponent pool restart, the pool from the resumed network).
    ``init``: start from a checkpoint's weights only, all counts at zero. ``games`` and
    ``validator`` replace what the config would build (the rules engine or pybullet; the
    mode's validation).
    """

    def __init__(self, config: TrainConfig, resume: str | os.PathLike | None = None, progress: bool = False,
                 init: str | os.PathLike | None = None, games: Games | None = None,
                 validator: Validator | None = None) -> None:
        config.validate()
        if resume is not None and init is not None:
            raise ValueError("resume and init both name a starting point: give one")
        self.cfg = config
        self.progress = progress
        self.step = 0
        self.games_played = 0
        self.updates = 0
        self.best_score: float | None = None
        self.best_rank: tuple[float, float] | None = None  #: the best validation's :func:`_rank`
        self.last_validation: dict[str, Any] | None = None
        self.history: list[dict[str, Any]] = []
        self._games = games
        torch.manual_seed(config.seed)
        self.net = QNetwork(config.net_config())
        self.target = QNetwork(self.net.cfg)
        params = list(self.net.parameters())
        # fused (Adam) / foreach (RMSprop): the same update rule in fewer, larger CPU kernels.
        self.opt: torch.optim.Optimizer = (torch.optim.Adam(params, lr=config.lr, fused=True)
                                           if config.optimizer == "adam"
                                           else torch.optim.RMSprop(params, lr=config.lr, foreach=True))
        start = resume if resume is not None else init
        restored_target = False
        if start is not None:
            restored_target = self._restore(start, counts=resume is not None)
        if not restored_target:
            self.target.load_state_dict(self.net.state_dict())
        self.target.eval()
        self.validator = validator or make_validator(config)
        self.optimum = self.validator.optimum

    def _restore(self, path: str | os.PathLike, counts: bool) -> bool:
        """Load ``path`` into this run; returns whether it held a target network."""
        ck = read_checkpoint(path, kind=self.cfg.mode)
        if ck.net.cfg != self.net.cfg:
            theirs, ours = ck.metadata["network"], self.net.cfg.to_json()
            flag = "--resume" if counts else "--init"
            if self.cfg.mode == "solo" and theirs.get("levels") != ours.get("levels"):
                raise CheckpointError(f"checkpoint {path} was trained for {theirs.get('levels')} levels, not "
                                      f"{ours.get('levels')}: pass --levels {theirs.get('levels')}, or drop {flag}")
            differ = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
            raise CheckpointError(f"checkpoint {path} has another architecture than this run (differs in "
                                  f"{', '.join(f'{k}: {theirs.get(k)} vs {ours.get(k)}' for k in differ)}): use the "
                                  f"same --dir/--heu/--preset, or drop {flag}")
        self.net.load_state_dict(ck.net.state_dict())
        if not counts:
            return False
        mine, theirs = self.cfg.options(), ck.metadata.get("options") or {}
        differ = [k for k in _RESUME_SAME if k in theirs and theirs[k] != mine[k]]
        if differ:
            raise CheckpointError(f"checkpoint {path} was trained with other options ({', '.join(differ)}): "
                                  "resume with the same preset and options")
        self.step = int(ck.metadata.get("step") or 0)
        self.games_played = int(ck.metadata.get("games") or 0)
        self.updates = int(ck.metadata.get("updates") or 0)
        self.best_score = ck.metadata.get("validation_score")
        if self.best_score is not None:
            self.best_rank = _rank({"score": self.best_score, **(ck.metadata.get("validation_details") or {})})
        if ck.optimizer is not None and ck.optimizer.get("class") == type(self.opt).__name__:
            try:
                state = {"state": ck.optimizer["state"], "param_groups": ck.optimizer["param_groups"]}
                self.opt.load_state_dict(state)
                for group in self.opt.param_groups:  # the run's learning rate, not the checkpoint's
                    group["lr"] = self.cfg.lr
            except (ValueError, KeyError, TypeError, RuntimeError) as exc:
                raise CheckpointError(f"checkpoint {path} has an optimizer state that does not fit ({exc})") from None
        if ck.target is not None:
            self.target.load_state_dict(ck.target)
            return True
        return False

    # -- pieces ---------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        """What a checkpoint of this run records beside the weights."""
        v = self.last_validation or {}
        return {"heights": self.cfg.heights, "options": self.cfg.options(), "step": self.step,
                "games": self.games_played, "updates": self.updates, "epsilon": self.cfg.epsilon(self.step),
                "validation_score": v.get("score"), "validation": self.validator.description,
                "validation_details": {k: val for k, val in v.items() if k != "score" and isinstance(val, (int, float))},
                "optimum": self.optimum, "stability": self.cfg.stability, "trained_on": self.cfg.physics,
                "validated_on": getattr(self.validator, "world", "rules"),
                **({"validation_seeds": list(self.validator.seeds)}  # type: ignore[attr-defined]
                   if getattr(self.validator, "world", "rules") == "pybullet" else {})}

    def save(self, path: str | os.PathLike | None = None) -> Path:
        """Write the checkpoint (weights, target network, optimizer state, metadata) to ``path`` (``config.out``)."""
        assert self.cfg.out is not None
        return save_checkpoint(path or self.cfg.out, self.net, self.metadata(), kind=self.cfg.mode, target=self.target,
                               optimizer=self.opt)

    def update(self, batch: dict[str, np.ndarray | None]) -> tuple[float, float]:
        """One gradient step on a sampled mini-batch; returns (loss, mean Q of the actions taken)."""
        cfg, ncfg = self.cfg, self.net.cfg
        obs, nxt = batch["obs"], batch["next_obs"]
        n = len(batch["actions"])
        masks = np.concatenate([batch["obs_mask"], batch["next_mask"]]) if ncfg.needs_masks else None
        enc = encode(np.concatenate([obs, nxt]), ncfg, masks)
        # Gradients flow through the positions moved from only: the next positions' values
        # (the target network's, and the online network's choice for Double DQN) are constants.
        q = self.net(enc.take(slice(None, n))).gather(1, torch.from_numpy(batch["actions"])[:, None]).squeeze(1)
        with torch.no_grad():
            nxt_enc = enc.take(slice(n, None))
            next_q_target = self.target(nxt_enc)
            y = td_targets(torch.from_numpy(batch["returns"]), torch.from_numpy(batch["factors"]),
                           torch.from_numpy(batch["next_mask"]), next_q_target,
                           self.net(nxt_enc) if cfg.double else None, cfg.target_clip or None)
        loss = F.smooth_l1_loss(q, y) if cfg.huber else 0.5 * F.mse_loss(q, y)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), cfg.grad_clip)
        self.opt.step()
        self.updates += 1
        if self.updates % cfg.target_update == 0:
            self.target.load_state_dict(self.net.state_dict())
        return float(loss.detach()), float(q.detach().mean())

    def validate(self) -> dict[str, Any]:
        result = self.validator.validate(self.net)
        self.last_validation = result
        return result

    # -- the loop -------------------------------------------------------------------
    def run(self, stop_event: threading.Event | None = None,
            on_checkpoint: Callable[[Path, dict[str, Any]], None] | None = None,
            on_warning: Callable[[str], None] | None = None) -> dict[str, Any]:
        """Train; returns a summary (steps, games, updates, last validation, best score, wall seconds, warnings).

        A checkpoint or metrics write that fails (full disk, read-only folder) is a warning
        (``on_warning``, else stderr): the previous checkpoint stays intact and training goes on.
        """
        cfg = self.cfg
        warnings: list[str] = []
        bar = None

        def warn(message: str) -> None:
            if message in warnings:
                return  # once is enough: a full disk stays full
            warnings.append(message)
            if on_warning is not None:
                on_warning(message)
            elif bar is not None:
                bar.write(f"warning: {message}", file=sys.stderr)
            else:
                print(f"warning: {message}", file=sys.stderr, flush=True)

        stop_event = stop_event or threading.Event()
        old_threads = torch.get_num_threads()
        torch.set_num_threads(cfg.threads)
        _set_nice(cfg.nice)
        rng = np.random.default_rng(cfg.seed + 1 + 7919 * self.step)
        games = self._games or make_games(cfg)
        # The towers are played in banks (pybullet: two, one step in flight while the learner
        # learns from the other; the rules engine: one, all games in every step). Each bank has
        # its own seats and n-step backups, in the bank's own indices.
        banks = banks_of(games)
        seats_of = [Seats(bank.n, cfg.mode == "versus", rng, cfg.p_self, cfg.p_random, cfg.pool_size,
                          cfg.snapshot_explore) for bank in banks]
        for seats in seats_of:
            seats.snapshot(self.net)
        buf = ReplayBuffer(cfg.buffer_size, games.h_max, seed=cfg.seed + 2, obs_masks=self.net.cfg.needs_masks)
        backups_of = [NStepBackups(bank.n, cfg.n_step, cfg.gamma, games.h_max,
                                   sign=-1.0 if cfg.mode == "versus" else 1.0) for bank in banks]
        log = MetricsLog(cfg.metrics, append=self.step > 0, warn=warn)
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.total_steps, initial=min(self.step, cfg.total_steps), unit="move",
                       dynamic_ncols=True, desc=f"train {cfg.mode} {cfg.levels} levels")
        start = time.perf_counter()
        start_step = self.step
        next_eval = (self.step // cfg.eval_every + 1) * cfg.eval_every
        next_snapshot = (self.step // cfg.snapshot_every + 1) * cfg.snapshot_every
        by_games = cfg.eval_every_episodes > 0
        next_eval_games = (self.games_played // max(cfg.eval_every_episodes, 1) + 1) * cfg.eval_every_episodes
        min_fill = max(cfg.batch_size, min(cfg.learning_starts, cfg.buffer_size // 2))
        reached = False
        losses: list[float] = []
        qs: list[float] = []
        loss = float("nan")
        owed = 0.0  # gradient updates due: updates_per_step per num_envs moves, shared by the banks
        in_flight: list[_InFlight | None] = [None] * len(banks)
        self.net.train()
        try:
            b = 0
            while True:
                bank, seats, fl = banks[b], seats_of[b], in_flight[b]
                if fl is not None:  # this bank's last step: into the buffer, then learn
                    in_flight[b] = None
                    res = bank.collect(fl.ticket)
                    if fl.count == bank.n:
                        out = backups_of[b].push(fl.obs, fl.masks, fl.actions, res.rewards * cfg.reward_scale,
                                                 res.next_patterns, res.next_masks, res.dones,
                                                 fl.on_policy if cfg.nstep_cut else None)
                        if out is not None:
                            buf.add(out)
                    self.step += fl.count
                    seats.record(res.finished, res.rewards, fl.learner_moved)
                    for i, moves, ret, _collapsed in res.finished:
                        self.games_played += 1
                        log.log(self.step, self.games_played, "charts/episodic_return", ret)
                        log.log(self.step, self.games_played, "charts/episodic_length", moves)
                    if res.finished:
                        seats.new_games(np.array([f[0] for f in res.finished]))
                    if self.step >= cfg.learning_starts and buf.size >= min_fill:
                        owed += cfg.updates_per_step / len(banks)
                        due = int(owed)
                        owed -= due
                        for _ in range(due):
                            loss, qmean = self.update(buf.sample(cfg.batch_size, cfg.mirror))
                            losses.append(loss)
                            qs.append(qmean)
                        if due and self.updates % 100 < due:
                            log.log(self.step, self.games_played, "losses/td_loss", float(np.mean(losses)))
                            log.log(self.step, self.games_played, "losses/q_values", float(np.mean(qs)))
                            log.log(self.step, self.games_played, "charts/epsilon", fl.eps)
                            log.log(self.step, self.games_played, "charts/SPS",
                                    (self.step - start_step) / max(time.perf_counter() - start, 1e-9))
                            losses.clear()
                            qs.clear()
                    if self.step >= next_snapshot:
                        next_snapshot += cfg.snapshot_every
                        for each in seats_of:
                            each.snapshot(self.net)
                    if bar is not None:
                        bar.update(min(fl.count, cfg.total_steps - bar.n))
                    out_of_games = bool(cfg.total_episodes) and self.games_played >= cfg.total_episodes
                    due_eval = self.games_played >= next_eval_games if by_games else self.step >= next_eval
                    if due_eval or out_of_games or self.step >= cfg.total_steps or stop_event.is_set():
                        while next_eval <= self.step:
                            next_eval += cfg.eval_every
                        while by_games and next_eval_games <= self.games_played:
                            next_eval_games += cfg.eval_every_episodes
                        reached = self._validate_and_save(log, bar, fl.eps, loss, seats_of[0], on_checkpoint, warn)
                        # Stopping: the other bank's step in flight is dropped, not validated again.
                        if reached or out_of_games or stop_event.is_set():
                            break
                left = cfg.total_steps - self.step - sum(f.count for f in in_flight if f is not None)
                if (left > 0 and not stop_event.is_set()
                        and not (cfg.total_episodes and self.games_played >= cfg.total_episodes)):
                    obs, masks = bank.observe()
                    eps = cfg.epsilon(self.step)
                    learner_moved = seats.learner_moves(bank.moves)
                    actions, on_policy = seats.act(self.net, obs, masks, bank.random_actions(), bank.moves, eps)
                    # The last moves of the run: only as many games move as moves are left.
                    count = min(bank.n, left)
                    ticket = bank.submit(actions, None if count == bank.n else np.arange(bank.n) < count)
                    in_flight[b] = _InFlight(ticket, obs, masks, actions, on_policy, learner_moved, eps, count)
                elif all(f is None for f in in_flight):
                    break
                b = (b + 1) % len(banks)
        finally:
            if bar is not None:
                bar.close()
            log.close()
            games.close()
            torch.set_num_threads(old_threads)
        return {"mode": cfg.mode, "steps": self.step, "games": self.games_played, "updates": self.updates,
                "validation": self.last_validation, "best_score": self.best_score, "optimum": self.optimum,
                "reached_optimum": reached, "wall_s": time.perf_counter() - start, "warnings": warnings,
                "validated_on": getattr(self.validator, "world", "rules"),
                **({"best_checkpoint": str(best_path(cfg.out))} if cfg.out and cfg.physics == "pybullet" else {})}

    def _validate_and_save(self, log: MetricsLog, bar: Any, eps: float, loss: float, seats: Seats,
                           on_checkpoint: Callable[[Path, dict[str, Any]], None] | None,
                           warn: Callable[[str], None]) -> bool:
        """Validate, log, checkpoint; returns whether the run may stop at the optimum."""
        cfg = self.cfg
        v = self.validate()
        self.history.append({"step": self.step, "games": self.games_played, **v})
        for name, value in v.items():
            if name.startswith("eval/"):
                log.log(self.step, self.games_played, name, float(value))
        if cfg.mode == "versus":
            log.log(self.step, self.games_played, "charts/win_rate_vs_random", seats.win_rate(Seats.RANDOM))
            log.log(self.step, self.games_played, "charts/win_rate_vs_pool", seats.win_rate(2))
        log.flush()
        score = v["score"]
        if bar is not None:
            shown = f"{score}/{self.optimum}" if cfg.mode == "solo" else f"{score:.3f}"
            bar.set_postfix(score=shown, eps=f"{eps:.2f}", loss=f"{loss:.3g}", refresh=False)
        rank = _rank(v)
        better = self.best_rank is None or rank >= self.best_rank
        if better:
            self.best_score, self.best_rank = score, rank
        if cfg.out:
            try:
                path = self.save()
                if better and cfg.physics == "pybullet":  # keep the best by the pybullet score
                    self.save(best_path(cfg.out))
            except OSError as exc:
                warn(f"checkpoint {cfg.out} could not be written ({exc.strerror or exc}); "
                     f"the previous one is intact and training goes on")
            else:
                if on_checkpoint is not None:
                    on_checkpoint(path, self.metadata())
        return cfg.stop_at_optimum and self.at_optimum(v) and self.updates >= cfg.min_updates

    def at_optimum(self, v: dict[str, Any]) -> bool:
        """Whether validation ``v`` is at the best score there is (solo with ``val_positions``:
        and played at least ``val_bar`` of the random positions to the optimum)."""
        if self.optimum is None or v["score"] < self.optimum:
            return False
        return v.get("random_optimal_share", 1.0) >= self.cfg.val_bar
