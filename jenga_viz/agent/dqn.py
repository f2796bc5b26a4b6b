"""Deep Q-learning for Jenga: the seed's Appendix II, plus what the seed lacked.

Read top to bottom: the configuration (:class:`DQNConfig`, one docstring per field), the
environments the trainer plays (:class:`RulesVecEnv` on the batched rules engine,
:class:`PhysicsVecEnv` on pybullet), the replay buffer and n-step accumulator, the TD
target (:func:`td_targets`, masks included), and the loop (:class:`Trainer`).

The seed's framework: a random-collection phase until ``learning_starts``, then
epsilon-greedy; transitions go to a replay buffer of fixed capacity that evicts the
oldest; mini-batches are sampled from it; a target network ``Q*`` is copied from the
online network every ``target_update`` updates; RMSprop at 1e-4; the section 5.3 reward
(:func:`jenga_viz.tower.reward`). Invalid actions are masked both when choosing an action
and in the target's max over next actions, with a large negative *finite* value so that an
all-false mask (a terminal position) gives no NaN. Added, each switchable and recorded in
the checkpoint: Double DQN, a dueling head, n-step returns, Huber loss.
"""

from __future__ import annotations

import csv
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from jenga_viz.agent.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from jenga_viz.agent.network import NetConfig, QNetwork, encode_patterns
from jenga_viz.batched import BatchedTowers
from jenga_viz.tower import PATTERN_CENTRE_ONLY, PATTERN_SIDES_ONLY, Tower, h_max_for, reward_config

__all__ = ["DQNConfig", "PRESETS", "RulesVecEnv", "PhysicsVecEnv", "ReplayBuffer", "NStepAccumulator",
           "Trainer", "td_targets", "masked_max", "masked_argmax", "greedy_actions", "play_greedy", "NEG"]

#: The value masked-out actions get: large and negative but finite (an all-false mask stays NaN-free).
NEG = -1.0e9


@dataclass
class DQNConfig:
    """Everything a training run needs; the defaults are the seed's choices where it made one."""

    #: Starting height of the towers trained on.
    levels: int = 5
    #: Rules stability model (``zwick``, the solver's, or ``com``, the seed's local simulation).
    stability: str = "zwick"
    #: Environment: ``rules`` (the batched rules engine) or ``pybullet`` (slow; for fine-tuning).
    physics: str = "rules"
    #: Directional channel (seed section 5.2).
    dir: bool = True
    #: Heuristic features (seed section 5.2).
    heu: bool = True
    #: Double DQN: the online net picks the next action, the target net values it.
    double: bool = False
    #: Dueling head.
    dueling: bool = False
    #: Per-level advantage head shared across levels, added to the fully connected head.
    local_head: bool = False
    #: Steps per return (1 = the seed's one-step target).
    n_step: int = 1
    #: Huber loss instead of the seed's squared error.
    huber: bool = False
    #: Discount.
    gamma: float = 0.99
    #: ``rmsprop`` (the seed's) or ``adam``.
    optimizer: str = "rmsprop"
    #: Learning rate (the seed's: 1e-4).
    lr: float = 1e-4
    #: Gradient norm clip (0 = none).
    grad_clip: float = 10.0
    #: Mini-batch size.
    batch_size: int = 64
    #: Replay capacity (oldest transitions are evicted).
    buffer_size: int = 50_000
    #: Towers played at once.
    num_envs: int = 16
    #: Environment steps (single-tower moves) of random collection before learning starts.
    learning_starts: int = 1_000
    #: Gradient updates per batched environment step.
    updates_per_step: int = 1
    #: Copy the online net to the target net every this many updates (the seed's Q* period).
    target_update: int = 500
    #: Epsilon at the start of learning, at the end of the decay, and the decay length in env steps.
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 20_000
    #: The section 5.3 reward preset (``local``: -10 / +10, ``ros``: -50 / +100).
    reward_preset: str = "local"
    #: Rewards are multiplied by this before learning (keeps Q-values small; 1 = the seed's).
    reward_scale: float = 1.0
    #: Total environment steps (single-tower moves) to train for.
    total_steps: int = 100_000
    #: Greedy validation (and a checkpoint) every this many environment steps.
    eval_every: int = 5_000
    #: Also stop after this many games (0: no limit).
    total_episodes: int = 0
    #: Validate every this many games instead of every ``eval_every`` steps (0: by steps).
    eval_every_episodes: int = 0
    #: Stop as soon as a greedy validation game reaches the solver's optimum ...
    stop_at_optimum: bool = False
    #: ... but not before this many gradient updates (an untrained network can play a
    #: perfect game by luck: that is not a learnt agent).
    min_updates: int = 1_000
    #: Random seed.
    seed: int = 0
    #: Checkpoint path (None: no checkpoints).
    out: str | None = None
    #: Metrics CSV path (None: none).
    metrics: str | None = None
    #: torch threads for this run (the machine is shared).
    threads: int = 1
    #: Raise this thread's niceness by this much while training (0: leave it).
    nice: int = 0
    #: Layer widths; 0 = scale with the height (NetConfig.for_levels).
    channels: int = 0
    hidden: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """``ValueError`` naming the first bad field."""
        if isinstance(self.levels, bool) or not isinstance(self.levels, int) or not 2 <= self.levels <= 30:
            raise ValueError(f"levels must be a whole number from 2 to 30, got {self.levels!r}")
        if self.physics not in ("rules", "pybullet"):
            raise ValueError(f"physics must be 'rules' or 'pybullet', got {self.physics!r}")
        if self.optimizer not in ("rmsprop", "adam"):
            raise ValueError(f"optimizer must be 'rmsprop' or 'adam', got {self.optimizer!r}")
        reward_config(self.reward_preset)
        for name in ("n_step", "batch_size", "buffer_size", "num_envs", "updates_per_step", "target_update",
                     "total_steps", "eval_every", "threads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a whole number >= 1, got {v!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {self.gamma}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0.0 <= self.eps_end <= self.eps_start <= 1.0:
            raise ValueError("epsilon must satisfy 0 <= eps_end <= eps_start <= 1")
        if self.total_episodes < 0 or self.eval_every_episodes < 0:
            raise ValueError("total_episodes and eval_every_episodes must be >= 0")
        if self.learning_starts < 0 or self.eps_decay_steps < 1:
            raise ValueError("learning_starts must be >= 0 and eps_decay_steps >= 1")

    def net_config(self) -> NetConfig:
        cfg = NetConfig.for_levels(self.levels, dir=self.dir, heu=self.heu, dueling=self.dueling,
                                   local_head=self.local_head)
        if self.channels or self.hidden:
            cfg = replace(cfg, channels=self.channels or cfg.channels, hidden=self.hidden or cfg.hidden)
        return cfg

    def options(self) -> dict[str, Any]:
        """The algorithm switches and hyper-parameters recorded in a checkpoint."""
        skip = {"out", "metrics", "threads", "nice", "levels", "dir", "heu", "seed", "total_steps",
                "stop_at_optimum", "physics", "total_episodes", "eval_every_episodes", "min_updates"}
        d = {k: v for k, v in asdict(self).items() if k not in skip}
        d["physics"] = self.physics
        d["seed"] = self.seed
        return d

    def epsilon(self, step: int) -> float:
        """The exploration rate at environment step ``step`` (1 during random collection)."""
        if step < self.learning_starts:
            return 1.0
        frac = min(1.0, (step - self.learning_starts) / self.eps_decay_steps)
        return self.eps_start + frac * (self.eps_end - self.eps_start)


#: Named configurations. ``seed``: the paper's algorithm as written. ``tuned``: the shipped agents'.
PRESETS: dict[str, dict[str, Any]] = {
    "seed": dict(double=False, dueling=False, n_step=1, huber=False, optimizer="rmsprop", lr=1e-4,
                 gamma=0.99, reward_scale=1.0),
    "tuned": dict(double=True, dueling=True, local_head=True, n_step=3, huber=True, optimizer="adam", lr=1e-3,
                  gamma=0.8, reward_scale=0.02, batch_size=128, num_envs=32, learning_starts=2_000,
                  eps_start=0.5, eps_end=0.02, eps_decay_steps=20_000, target_update=250,
                  eval_every=2_000),
}


def make_config(preset: str = "tuned", **overrides: Any) -> DQNConfig:
    """A :class:`DQNConfig` from a preset plus overrides (``None`` overrides are ignored)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
    known = {f.name for f in fields(DQNConfig)}
    kw = dict(PRESETS[preset])
    for k, v in overrides.items():
        if k not in known:
            raise ValueError(f"unknown training option {k!r}")
        if v is not None:
            kw[k] = v
    return DQNConfig(**kw)


# --- environments ---------------------------------------------------------------------

def seed_rewards(patterns: np.ndarray, moves: np.ndarray, fell: np.ndarray, goal: np.ndarray,
                 preset: str = "local") -> np.ndarray:
    """The section 5.3 reward, vectorised: equal to :func:`jenga_viz.tower.reward` per tower."""
    cfg = reward_config(preset)
    centre = (patterns == PATTERN_CENTRE_ONLY).sum(axis=1)
    sides = (patterns == PATTERN_SIDES_ONLY).sum(axis=1)
    r = moves + cfg.pattern_weight * (centre - sides)
    return np.where(fell, cfg.fell, np.where(goal, cfg.goal, r)).astype(np.float32)


@dataclass
class EnvStep:
    """One batched step: next positions *before* any reset (for the buffer), rewards, dones."""

    next_patterns: np.ndarray
    next_masks: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    #: (moves, return, collapsed) of each game that ended this step.
    finished: list[tuple[int, float, bool]] = field(default_factory=list)


class RulesVecEnv:
    """``n`` towers on :class:`BatchedTowers`; a game ends when the tower falls or no safe move is left."""

    def __init__(self, n: int, levels: int, stability: str = "zwick", reward_preset: str = "local",
                 seed: int = 0) -> None:
        self.towers = BatchedTowers(n, levels, stability)
        self.n, self.h_max = n, self.towers.h_max
        self.preset = reward_preset
        self.rng = np.random.default_rng(seed)
        self.returns = np.zeros(n, dtype=np.float64)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        return self.towers.patterns.copy(), self.towers.action_masks()

    def random_actions(self) -> np.ndarray:
        return self.towers.sample_actions(self.rng)

    def step(self, actions: np.ndarray) -> EnvStep:
        res = self.towers.step(np.asarray(actions, dtype=np.int64))
        if res.illegal.any():  # the agent masks; reaching this is a bug, not a lesson
            raise RuntimeError(f"illegal action chosen for towers {np.flatnonzero(res.illegal)[:5]}")
        pats = self.towers.patterns.copy()
        masks = self.towers.action_masks()
        r = seed_rewards(pats, self.towers.moves, res.collapsed, res.goal, self.preset)
        done = res.collapsed | res.goal
        self.returns += r
        # "moves" reported = moves the tower survived (a toppling move does not count).
        finished = [(int(self.towers.moves[i] - res.collapsed[i]), float(self.returns[i]), bool(res.collapsed[i]))
                    for i in np.flatnonzero(done)]
        if done.any():
            self.towers.reset(done)
            self.returns[done] = 0.0
        return EnvStep(pats, masks, r, done, finished)


class PhysicsVecEnv:
    """``n`` pybullet towers (slow: for fine-tuning and evaluation). The rules decide what is legal,
    pybullet whether the tower stood; the game also ends when the rules see no safe move."""

    def __init__(self, n: int, levels: int, stability: str = "zwick", reward_preset: str = "local",
                 seed: int = 0) -> None:
        from jenga_viz.physics import PhysicsTower  # lazy: pybullet only when asked for

        self._cls = PhysicsTower
        self.n, self.levels, self.stability = n, levels, stability
        self.h_max = h_max_for(levels)
        self.preset = reward_preset
        self.rng = np.random.default_rng(seed)
        self._seed = seed
        self.games = 0
        self.towers = [self._fresh() for _ in range(n)]
        self.moves = np.zeros(n, dtype=np.int64)
        self.returns = np.zeros(n, dtype=np.float64)

    def _fresh(self):
        self.games += 1
        return self._cls.from_tower(Tower.initial(self.levels, self.stability), seed=self._seed * 100_003 + self.games)

    def _rules(self) -> list[Tower]:
        return [t.tower for t in self.towers]

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        rules = self._rules()
        pats = np.zeros((self.n, self.h_max), dtype=np.uint8)
        for i, t in enumerate(rules):
            pats[i, : t.height] = t.levels[: self.h_max]
        return pats, np.stack([t.action_mask(self.h_max) for t in rules])

    def random_actions(self) -> np.ndarray:
        out = np.full(self.n, -1, dtype=np.int64)
        for i, t in enumerate(self._rules()):
            legal = np.flatnonzero(t.action_mask(self.h_max))
            if legal.size:
                out[i] = self.rng.choice(legal)
        return out

    def step(self, actions: np.ndarray) -> EnvStep:
        from jenga_viz.tower import move_from_action, reward

        rewards = np.zeros(self.n, dtype=np.float32)
        done = np.zeros(self.n, dtype=bool)
        for i, a in enumerate(actions):
            ex = self.towers[i].extract(move_from_action(int(a), self.h_max))
            self.moves[i] += 1
            after = self.towers[i].tower
            goal = not ex.collapsed and not after.has_safe_move()
            rewards[i] = reward(after, int(self.moves[i]), goal, self.preset)
            done[i] = ex.collapsed or goal
        pats, masks = self.observe()
        self.returns += rewards
        finished = []
        for i in np.flatnonzero(done):
            fell = bool(self.towers[i].tower.collapsed)
            finished.append((int(self.moves[i]) - fell, float(self.returns[i]), fell))
            self.towers[i].close()
            self.towers[i] = self._fresh()
            self.moves[i] = 0
            self.returns[i] = 0.0
        return EnvStep(pats, masks, rewards, done, finished)

    def close(self) -> None:
        for t in self.towers:
            t.close()


# --- replay ---------------------------------------------------------------------------

class ReplayBuffer:
    """Fixed-capacity circular buffer of n-step transitions; the oldest are evicted first."""

    def __init__(self, capacity: int, h_max: int, seed: int = 0) -> None:
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.obs = np.zeros((capacity, h_max), dtype=np.uint8)
        self.next_obs = np.zeros((capacity, h_max), dtype=np.uint8)
        self.next_mask = np.zeros((capacity, 3 * h_max), dtype=bool)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.discounts = np.zeros(capacity, dtype=np.float32)
        self.dones = np.zeros(capacity, dtype=np.float32)
        self.rng = np.random.default_rng(seed)

    def add(self, obs, actions, rewards, next_obs, next_mask, dones, discounts) -> None:
        k = len(actions)
        idx = (self.pos + np.arange(k)) % self.capacity
        self.obs[idx], self.actions[idx], self.rewards[idx] = obs, actions, rewards
        self.next_obs[idx], self.next_mask[idx] = next_obs, next_mask
        self.dones[idx], self.discounts[idx] = dones, discounts
        self.pos = (self.pos + k) % self.capacity
        self.size = min(self.capacity, self.size + k)

    def sample(self, batch: int) -> dict[str, np.ndarray]:
        idx = self.rng.integers(0, self.size, size=batch)
        return {"obs": self.obs[idx], "actions": self.actions[idx], "rewards": self.rewards[idx],
                "next_obs": self.next_obs[idx], "next_mask": self.next_mask[idx],
                "dones": self.dones[idx], "discounts": self.discounts[idx]}


class NStepAccumulator:
    """Turns per-tower one-step transitions into n-step ones, ``R = sum_i gamma^i r_i``.

    A transition leaves once ``n`` steps are known (bootstrapping from the position ``n``
    steps on with discount ``gamma^n``) or when its game ends (no bootstrap).
    """

    def __init__(self, n_envs: int, n: int, gamma: float, h_max: int) -> None:
        self.n, self.gamma = n, gamma
        self.obs = np.zeros((n_envs, n, h_max), dtype=np.uint8)
        self.act = np.zeros((n_envs, n), dtype=np.int64)
        self.rew = np.zeros((n_envs, n), dtype=np.float64)
        self.count = np.zeros(n_envs, dtype=np.int64)
        self.pows = gamma ** np.arange(n + 1)

    def push(self, obs, actions, rewards, next_obs, next_mask, dones) -> tuple[np.ndarray, ...] | None:
        """Record one step of every tower; returns the finished transitions (or None)."""
        e = np.arange(len(actions))
        c = self.count
        self.obs[e, c], self.act[e, c], self.rew[e, c] = obs, actions, rewards
        c += 1
        out: list[tuple[np.ndarray, ...]] = []
        ready = ~dones.astype(bool) & (c == self.n)
        if ready.any():
            i = np.flatnonzero(ready)
            ret = (self.rew[i] * self.pows[: self.n]).sum(axis=1)
            out.append((self.obs[i, 0], self.act[i, 0], ret, next_obs[i], next_mask[i],
                        np.zeros(i.size), np.full(i.size, self.pows[self.n])))
            self.obs[i, :-1], self.act[i, :-1], self.rew[i, :-1] = self.obs[i, 1:], self.act[i, 1:], self.rew[i, 1:]
            c[i] -= 1
        ended = np.flatnonzero(dones)
        for j in range(self.n):
            i = ended[c[ended] > j]
            if i.size == 0:
                break
            k = c[i] - j  # rewards from j to the end
            w = np.where(np.arange(self.n)[None, :] < k[:, None], self.pows[np.arange(self.n)], 0.0)
            rews = np.zeros((i.size, self.n))
            for m in range(self.n):  # shift rewards j.. to the front
                if j + m < self.n:
                    rews[:, m] = self.rew[i, j + m]
            ret = (rews * w).sum(axis=1)
            out.append((self.obs[i, j], self.act[i, j], ret, next_obs[i], next_mask[i],
                        np.ones(i.size), np.zeros(i.size)))
        c[ended] = 0
        if not out:
            return None
        return tuple(np.concatenate([o[f] for o in out]) for f in range(7))


# --- the TD target ----------------------------------------------------------------------

def masked_max(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Max over legal actions per row; 0 for a row with no legal action (never NaN or -inf)."""
    vals = q.masked_fill(~mask, NEG).max(dim=1).values
    return torch.where(mask.any(dim=1), vals, torch.zeros_like(vals))


def masked_argmax(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Argmax over legal actions per row (row with no legal action: 0, to be ignored)."""
    return q.masked_fill(~mask, NEG).argmax(dim=1)


def td_targets(rewards: torch.Tensor, dones: torch.Tensor, discounts: torch.Tensor, next_mask: torch.Tensor,
               next_q_target: torch.Tensor, next_q_online: torch.Tensor | None = None) -> torch.Tensor:
    """``y = r + (1 - done) * discount * max_{a' legal} Q*(s', a')``.

    With ``next_q_online`` (Double DQN) the online net picks ``a'`` and the target net values
    it. Terminal rows (``done = 1``) and rows whose next position has no legal move get
    ``y = r``.
    """
    if next_q_online is None:
        v = masked_max(next_q_target, next_mask)
    else:
        a = masked_argmax(next_q_online, next_mask)
        v = next_q_target.gather(1, a[:, None]).squeeze(1)
        v = torch.where(next_mask.any(dim=1), v, torch.zeros_like(v))
    return rewards + (1.0 - dones) * discounts * v


@torch.no_grad()
def greedy_actions(net: QNetwork, patterns: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """The legal action with the highest Q-value for each position (``-1`` where nothing is legal)."""
    q = net.q_patterns(patterns)
    m = torch.from_numpy(np.asarray(masks, dtype=bool))
    a = masked_argmax(q, m).numpy()
    return np.where(m.any(dim=1).numpy(), a, -1)


@torch.no_grad()
def play_greedy(net: QNetwork, levels: int, stability: str = "zwick", reward_preset: str = "local") -> dict[str, Any]:
    """One greedy game on the rules engine from a fresh tower: moves (that left it standing), return, collapsed."""
    towers = BatchedTowers(1, levels, stability, h_max=net.cfg.h_max)
    total = 0.0
    while True:
        a = greedy_actions(net, towers.patterns, towers.action_masks())
        if a[0] < 0:
            return {"moves": int(towers.moves[0]), "return": total, "collapsed": bool(towers.collapsed[0])}
        res = towers.step(a)
        total += float(seed_rewards(towers.patterns, towers.moves, res.collapsed, res.goal, reward_preset)[0])
        if res.collapsed[0] or res.goal[0]:
            fell = bool(res.collapsed[0])
            return {"moves": int(towers.moves[0]) - fell, "return": total, "collapsed": fell}


# --- the loop ---------------------------------------------------------------------------

class MetricsLog:
    """Long-format CSV (``step,episode,wall_s,name,value``) with cleanrl-style names; TensorBoard too when installed.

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
                    self._w.writerow(["step", "episode", "wall_s", "name", "value"])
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

    def log(self, step: int, episode: int, name: str, value: float) -> None:
        if self._f is not None:
            try:
                self._w.writerow([step, episode, f"{time.perf_counter() - self.start:.3f}", name, f"{value:.6g}"])
            except OSError as exc:
                self._drop(exc)
        if self._tb is not None:
            self._tb.add_scalar(name, value, step)

    def close(self) -> None:
        if self._f is not None:
            try:
                self._f.close()
            except OSError as exc:
                self._drop(exc)
        if self._tb is not None:
            self._tb.close()


def _set_nice(n: int) -> None:
    if n > 0 and hasattr(os, "setpriority"):
        try:  # Linux: a thread id names just this thread
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + n)
        except OSError:
            pass


class Trainer:
    """A DQN training run; usable from a background thread.

    ``Trainer(config).run(stop_event, on_checkpoint=callable(path, metadata))`` trains until
    ``total_steps`` environment steps, the stop event, or (with ``stop_at_optimum``) a
    greedy validation game at the solver's optimum. Every ``eval_every`` steps it plays a
    greedy validation game and writes a checkpoint to ``config.out`` atomically.
    """

    def __init__(self, config: DQNConfig, resume: str | os.PathLike | None = None,
                 progress: bool = False) -> None:
        config.validate()
        self.cfg = config
        self.progress = progress
        self.step = 0
        self.episode = 0
        self.updates = 0
        self.best_score: int | None = None
        self.last_validation: dict[str, Any] | None = None
        self.history: list[dict[str, Any]] = []
        torch.manual_seed(config.seed)
        self.net = QNetwork(config.net_config())
        if resume is not None:
            self._resume(resume)
        self.target = QNetwork(self.net.cfg)
        self.target.load_state_dict(self.net.state_dict())
        self.target.eval()
        params = self.net.parameters()
        if config.optimizer == "adam":
            self.opt = torch.optim.Adam(params, lr=config.lr)
        else:
            self.opt = torch.optim.RMSprop(params, lr=config.lr)
        from jenga_viz.solver import max_moves

        self.optimum = max_moves(Tower.initial(config.levels, config.stability)) if config.stability == "zwick" else None

    def _resume(self, path: str | os.PathLike) -> None:
        net, meta = load_checkpoint(path, levels=self.cfg.levels)
        if net.cfg != self.net.cfg:
            raise CheckpointError(f"checkpoint {path} has another architecture ({meta['network']}) than this run "
                                  f"({self.net.cfg.to_json()}): use the same --dir/--heu/--preset, or drop --resume")
        mine, theirs = self.cfg.options(), meta.get("options") or {}
        differ = [k for k in ("double", "n_step", "huber", "gamma", "reward_preset", "reward_scale", "stability")
                  if k in theirs and theirs[k] != mine[k]]
        if differ:
            raise CheckpointError(f"checkpoint {path} was trained with other options ({', '.join(differ)}): "
                                  "resume with the same preset and options")
        self.net.load_state_dict(net.state_dict())
        self.step = int(meta["step"] or 0)
        self.episode = int(meta["episode"] or 0)
        self.updates = int(meta.get("updates") or 0)
        self.best_score = meta.get("validation_score")

    # -- pieces ---------------------------------------------------------------------
    def metadata(self) -> dict[str, Any]:
        v = self.last_validation or {}
        return {"levels": self.cfg.levels, "options": self.cfg.options(), "step": self.step,
                "episode": self.episode, "updates": self.updates, "epsilon": self.cfg.epsilon(self.step),
                "validation_score": v.get("moves"), "validation_return": v.get("return"),
                "optimum": self.optimum, "stability": self.cfg.stability, "trained_on": self.cfg.physics,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}

    def update(self, batch: dict[str, np.ndarray]) -> tuple[float, float]:
        cfg = self.cfg
        n = len(batch["actions"])
        boards, heu = encode_patterns(np.concatenate([batch["obs"], batch["next_obs"]]), self.net.cfg)
        q_all = self.net(boards, heu)
        q = q_all[:n].gather(1, torch.from_numpy(batch["actions"])[:, None]).squeeze(1)
        with torch.no_grad():
            next_q_target = self.target(boards[n:], heu[n:] if heu is not None else None)
            y = td_targets(torch.from_numpy(batch["rewards"]), torch.from_numpy(batch["dones"]),
                           torch.from_numpy(batch["discounts"]), torch.from_numpy(batch["next_mask"]),
                           next_q_target, q_all[n:].detach() if cfg.double else None)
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
        self.net.eval()
        result = play_greedy(self.net, self.cfg.levels, self.cfg.stability, self.cfg.reward_preset)
        self.net.train()
        self.last_validation = result
        return result

    # -- the loop -------------------------------------------------------------------
    def run(self, stop_event: threading.Event | None = None,
            on_checkpoint: Callable[[Path, dict[str, Any]], None] | None = None,
            on_warning: Callable[[str], None] | None = None) -> dict[str, Any]:
        """Train; returns a summary (steps, episodes, last validation, best score, wall seconds, warnings).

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
        rng = np.random.default_rng(cfg.seed + 1)
        env_cls = RulesVecEnv if cfg.physics == "rules" else PhysicsVecEnv
        env = env_cls(cfg.num_envs, cfg.levels, cfg.stability, cfg.reward_preset, seed=cfg.seed)
        buf = ReplayBuffer(cfg.buffer_size, env.h_max, seed=cfg.seed + 2)
        acc = NStepAccumulator(cfg.num_envs, cfg.n_step, cfg.gamma, env.h_max)
        log = MetricsLog(cfg.metrics, append=self.step > 0, warn=warn)
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.total_steps, initial=min(self.step, cfg.total_steps), unit="step",
                       dynamic_ncols=True, desc=f"train {cfg.levels} levels")
        start = time.perf_counter()
        next_eval = (self.step // cfg.eval_every + 1) * cfg.eval_every
        by_games = cfg.eval_every_episodes > 0
        next_eval_games = (self.episode // max(cfg.eval_every_episodes, 1) + 1) * cfg.eval_every_episodes
        min_fill = max(cfg.batch_size, min(cfg.learning_starts, cfg.buffer_size // 2))
        reached = False
        loss = qmean = float("nan")
        self.net.train()
        try:
            while (self.step < cfg.total_steps and not stop_event.is_set()
                   and not (cfg.total_episodes and self.episode >= cfg.total_episodes)):
                obs, masks = env.observe()
                eps = cfg.epsilon(self.step)
                actions = env.random_actions()
                if eps < 1.0:
                    greedy = greedy_actions(self.net, obs, masks)
                    use = rng.random(cfg.num_envs) >= eps
                    actions = np.where(use, greedy, actions)
                res = env.step(actions)
                out = acc.push(obs, actions, res.rewards * cfg.reward_scale, res.next_patterns, res.next_masks,
                               res.dones)
                if out is not None:
                    buf.add(*out[:5], out[5], out[6])
                self.step += cfg.num_envs
                for moves, ret, collapsed in res.finished:
                    self.episode += 1
                    log.log(self.step, self.episode, "charts/episodic_return", ret)
                    log.log(self.step, self.episode, "charts/episodic_length", moves)
                if self.step >= cfg.learning_starts and buf.size >= min_fill:
                    for _ in range(cfg.updates_per_step):
                        loss, qmean = self.update(buf.sample(cfg.batch_size))
                    if self.updates % 100 == 0:
                        log.log(self.step, self.episode, "losses/td_loss", loss)
                        log.log(self.step, self.episode, "losses/q_values", qmean)
                        log.log(self.step, self.episode, "charts/epsilon", eps)
                        log.log(self.step, self.episode, "charts/SPS", self.step / max(time.perf_counter() - start, 1e-9))
                if bar is not None:
                    bar.update(min(cfg.num_envs, cfg.total_steps - bar.n))
                out_of_games = bool(cfg.total_episodes) and self.episode >= cfg.total_episodes
                due = self.episode >= next_eval_games if by_games else self.step >= next_eval
                if due or out_of_games or self.step >= cfg.total_steps or stop_event.is_set():
                    while next_eval <= self.step:
                        next_eval += cfg.eval_every
                    while by_games and next_eval_games <= self.episode:
                        next_eval_games += cfg.eval_every_episodes
                    v = self.validate()
                    self.history.append({"step": self.step, "episode": self.episode, **v})
                    log.log(self.step, self.episode, "eval/greedy_moves", v["moves"])
                    log.log(self.step, self.episode, "eval/greedy_return", v["return"])
                    if bar is not None:
                        bar.set_postfix(greedy=f"{v['moves']}/{self.optimum}", eps=f"{eps:.2f}",
                                        loss=f"{loss:.3g}", refresh=False)
                    if self.best_score is None or v["moves"] >= self.best_score:
                        self.best_score = v["moves"]
                    if cfg.out:
                        try:
                            path = save_checkpoint(cfg.out, self.net, self.metadata())
                        except OSError as exc:
                            warn(f"checkpoint {cfg.out} could not be written ({exc.strerror or exc}); "
                                 f"the previous one is intact and training goes on")
                        else:
                            if on_checkpoint is not None:
                                on_checkpoint(path, self.metadata())
                    if (cfg.stop_at_optimum and self.optimum is not None and v["moves"] >= self.optimum
                            and self.updates >= cfg.min_updates):
                        reached = True
                        break
        finally:
            if bar is not None:
                bar.close()
            log.close()
            if isinstance(env, PhysicsVecEnv):
                env.close()
            torch.set_num_threads(old_threads)
        return {"steps": self.step, "episodes": self.episode, "updates": self.updates,
                "validation": self.last_validation, "best_score": self.best_score, "optimum": self.optimum,
                "reached_optimum": reached, "wall_s": time.perf_counter() - start, "warnings": warnings}
