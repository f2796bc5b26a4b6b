"""The versus agent: a self-play Deep Q-Network for two-player Jenga, measured against the solver.

The game (zwick rules, from :class:`~jenga_viz.tower.Tower`): two players alternate;
whoever topples the tower loses, and so does a player left with only toppling moves.

Learning (:func:`train_versus`)
-------------------------------
One Q-network (:mod:`jenga_viz.agent.versus_net`) over a board padded to 52 rows plays
every starting height from 6 to 18. Q-values are always from the view of the player
to move, so the one-step target is zero-sum (:func:`versus_targets`):

* the move toppled the tower: ``-1`` (the mover lost);
* the tower stands and the opponent has no safe move: ``+1`` (the opponent lost);
* otherwise: ``-gamma * max_a' Q_target(s', a')`` over the opponent's legal moves ``a'``
  (the value of the next position is minus the opponent's best; ``gamma = 0.99`` per ply
  so a lost position is played out rather than thrown), with illegal actions masked by
  a large negative finite value; Double DQN picks ``a'`` with the online net.

Backups are multi-step (:func:`episode_backups`): once a game ends, each move's target
follows the chain of replies while they were the current network's greedy choice (a
sample of that max, sign flipping each ply) and bootstraps at the first reply that was
not (exploration, the random player, a past snapshot). Half the games start from a
position reached by random safe moves (exploring starts).

Games are played on :class:`~jenga_viz.batched.BatchedTowers`. In each game one seat is
the learner (epsilon-greedy on the current network); the other seat is, drawn per game,
the learner itself, the random player, or a frozen past snapshot of the network, so it
does not overfit to its own play. Every move of both seats goes into the replay buffer
(Q-learning is off-policy). The solver is used only to *measure* (the periodic
validation score and :func:`evaluate_versus`), never as a training label.

Measuring (:func:`evaluate_versus`, :func:`value_kept_on_random_positions`)
--------------------------------------------------------------------------
``value_kept_rate``: over every position the agent faced while winning by the solver's
verdict, the share of its moves that kept the position winning (the move is among
:func:`jenga_viz.solver.analyse`'s ``winning_moves``).
"""

from __future__ import annotations

import csv
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from jenga_viz.agent.versus_checkpoint import (
    VersusCheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from jenga_viz.agent.versus_net import (
    MASK_VALUE,
    VersusNetConfig,
    VersusQNet,
    encode,
    masked,
    towers_to_arrays,
)
from jenga_viz.tower import Move, Tower, move_from_action

__all__ = [
    "VersusAgent",
    "VersusCheckpointError",
    "VersusTrainConfig",
    "DEFAULT_LEVELS",
    "OPPONENTS",
    "default_versus_checkpoint",
    "evaluate_versus",
    "train_versus",
    "value_kept_on_random_positions",
    "versus_targets",
    "episode_backups",
]

#: Starting heights the shipped model covers.
DEFAULT_LEVELS: tuple[int, ...] = tuple(range(6, 19))
#: Opponents :func:`evaluate_versus` knows.
OPPONENTS: tuple[str, ...] = ("random", "random_safe", "solver", "dqn")
#: Starts :func:`evaluate_versus` knows.
STARTS: tuple[str, ...] = ("initial", "random", "winning")

_REPO = Path(__file__).resolve().parents[2]


def default_versus_checkpoint(levels: int | None = None) -> Path:
    """The shipped versus checkpoint (one model for every height 6..18)."""
    if levels is not None:
        _check_levels([levels])
    return _REPO / "checkpoints" / "versus.safetensors"


def _check_levels(levels: Iterable[int]) -> list[int]:
    out = []
    for n in levels:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise ValueError(f"levels must be whole numbers, got {n!r}")
        if not 2 <= int(n) <= 18:
            raise ValueError(f"levels {n} is outside what the versus model covers: choose 2 to 18 "
                             f"(trained on 6 to 18)")
        out.append(int(n))
    if not out:
        raise ValueError("give at least one height (levels)")
    return out


# --- the learning rule -----------------------------------------------------------------

def versus_targets(rewards: torch.Tensor, dones: torch.Tensor, next_q_target: torch.Tensor,
                   next_mask: torch.Tensor, next_q_online: torch.Tensor | None = None,
                   signs: torch.Tensor | None = None, gamma: float = 1.0) -> torch.Tensor:
    """Zero-sum targets from the mover's view.

    One step (``signs`` None): ``rewards`` is ``-1`` where the move toppled, ``+1`` where
    the opponent is left with no safe move, ``0`` otherwise; ``dones``: the game ended.
    For positions that go on, the target is ``-Q_target(s', a*)`` with ``a*`` the
    opponent's best legal move (picked by ``next_q_online`` when given: Double DQN),
    illegal moves masked by a large negative finite value, so a terminal row with an
    all-false mask stays finite.

    Multi-step (:func:`episode_backups`): ``rewards`` is the signed outcome of a chain of
    greedy replies and ``signs`` the factor on the bootstrap position's best value from the
    mover's view (``-gamma`` when it is the opponent's move next, ``+gamma**2`` two plies on).
    ``gamma`` (one-step only) discounts the opponent's value: with ``gamma < 1`` a win
    sooner beats a win later, and a loss later beats a loss now.
    """
    chooser = next_q_target if next_q_online is None else next_q_online
    best = masked(chooser, next_mask).argmax(dim=1, keepdim=True)
    boot_value = next_q_target.gather(1, best).squeeze(1)
    boot_value = torch.where(next_mask.any(dim=1), boot_value, torch.zeros_like(boot_value))
    cont = (~dones.bool()).float()
    sign = torch.full_like(rewards, -gamma) if signs is None else signs
    return (rewards + cont * sign * boot_value).clamp(-1.0, 1.0)


def episode_backups(rewards: Sequence[float], dones: Sequence[bool], greedy: Sequence[bool],
                    n_step: int, gamma: float = 1.0) -> list[tuple[float, float, int]]:
    """Multi-step zero-sum backups for one finished game (Watkins-style cut at non-greedy replies).

    Move ``j`` was played from position ``j``; ``rewards[j]``/``dones[j]`` as in
    :func:`versus_targets`; ``greedy[j]`` says move ``j`` was the current network's greedy
    choice. For each move returns ``(c, sign, k)``: the target is ``c`` plus ``sign`` times
    the best Q-value of position ``k`` (``sign`` 0: no bootstrap, the game ended). A chain
    follows the reply while it was greedy -- then ``-(value of the reply)`` is a sample of
    ``-max Q`` -- for at most ``n_step`` plies; a non-greedy reply (exploration, the random
    player, a past snapshot) cuts it, bootstrapping at the position that reply was made in.
    ``n_step=1`` is the one-step target. Each ply back multiplies by ``-gamma``.
    """
    n = len(rewards)
    out: list[tuple[float, float, int]] = [(0.0, 0.0, 0)] * n
    length = [0] * n
    for j in range(n - 1, -1, -1):
        if dones[j]:
            out[j], length[j] = (float(rewards[j]), 0.0, j), 1
        elif j + 1 < n and greedy[j + 1] and length[j + 1] < n_step:
            c, sign, k = out[j + 1]
            out[j], length[j] = (-gamma * c, -gamma * sign, k), length[j + 1] + 1
        else:
            out[j], length[j] = (0.0, -gamma, j + 1), 1
    return out


# --- the agent for apps and evaluation -----------------------------------------------

class VersusAgent:
    """A trained versus network: position -> Q-values from the mover's view, greedy move."""

    def __init__(self, net: VersusQNet, metadata: dict | None = None):
        self.net = net.eval()
        self.cfg = net.cfg
        self.metadata: dict = dict(metadata or {})

    @classmethod
    def load(cls, path: str | os.PathLike | None = None) -> "VersusAgent":
        """Load a versus checkpoint (the shipped one when ``path`` is None)."""
        path = default_versus_checkpoint() if path is None else Path(path)
        tensors, meta = load_checkpoint(path)
        try:
            cfg = VersusNetConfig.from_json(meta["network"])
        except (KeyError, TypeError, ValueError) as exc:
            raise VersusCheckpointError(f"checkpoint {path} has unusable network metadata ({exc})") from None
        net = VersusQNet(cfg)
        weights = {k[len("net."):]: v for k, v in tensors.items() if k.startswith("net.")}
        try:
            net.load_state_dict(weights, strict=True)
        except RuntimeError as exc:
            first = str(exc).splitlines()[0]
            raise VersusCheckpointError(f"checkpoint {path} does not fit the versus network ({first})") from None
        return cls(net, meta)

    def _fits(self, tower: Tower) -> None:
        if not isinstance(tower, Tower):
            raise ValueError(f"the versus agent takes a Tower, got {type(tower).__name__}")
        need = max(tower.height, tower.block_count - 2)
        if need > self.cfg.h_max:
            raise ValueError(f"a tower of {tower.block_count} blocks may grow past the agent's "
                             f"{self.cfg.h_max}-row board: the versus agent plays at most 18 starting levels")

    @torch.no_grad()
    def q_batch(self, towers: Sequence[Tower]) -> tuple[np.ndarray, np.ndarray]:
        """``(q (n, 3H), legal mask (n, 3H))`` for many towers, flat actions on the padded board."""
        for t in towers:
            self._fits(t)
        patterns, heights = towers_to_arrays(towers, self.cfg.h_max)
        enc = encode(patterns, heights, self.cfg)
        q = self.net.q_encoded(enc).numpy()
        return q, enc.mask

    def q_values(self, tower: Tower) -> dict[Move, float]:
        """Q-value of every legal move of ``tower`` (mover's view: +1 win, -1 loss)."""
        if tower.collapsed:
            return {}
        q, mask = self.q_batch([tower])
        h = self.cfg.h_max
        return {move_from_action(int(a), h): float(q[0, a]) for a in np.flatnonzero(mask[0])}

    def best_moves(self, towers: Sequence[Tower]) -> list[Move | None]:
        """The greedy move of each tower (None where it has no legal move)."""
        if not towers:
            return []
        q, mask = self.q_batch(towers)
        q = np.where(mask, q, MASK_VALUE)
        best = q.argmax(axis=1)
        h = self.cfg.h_max
        return [move_from_action(int(a), h) if mask[i].any() else None for i, a in enumerate(best)]

    def best_move(self, tower: Tower) -> Move:
        """The greedy legal move; ``ValueError`` if the tower has none."""
        if tower.collapsed or not tower.legal_moves():
            raise ValueError(f"no legal move in {tower}: the game is over")
        move = self.best_moves([tower])[0]
        assert move is not None
        return move


# --- training -----------------------------------------------------------------------------

@dataclass
class VersusTrainConfig:
    """Self-play DQN options (all stored in the checkpoint)."""

    #: Starting heights games are drawn from (uniformly).
    levels: tuple[int, ...] = DEFAULT_LEVELS
    #: Training steps: one step plays one move in every parallel game and, after
    #: ``start_learning``, makes one gradient update.
    steps: int = 20000
    seed: int = 0
    #: Parallel games.
    n_envs: int = 64
    batch_size: int = 256
    buffer_size: int = 200_000
    #: Steps of pure random play before learning starts.
    start_learning: int = 200
    lr: float = 1e-3
    #: Steps between copies of the online network into the target network.
    target_update: int = 100
    double: bool = True
    #: Longest chain of greedy replies a backup follows before bootstrapping
    #: (:func:`episode_backups`); 1 is the plain one-step target.
    n_step: int = 128
    #: Discount per ply: below 1, a quicker win and a slower loss score better, so in a
    #: lost position the agent keeps the game going (the random player may still err).
    gamma: float = 0.99
    #: Epsilon decays linearly from ``eps_start`` to ``eps_end`` over ``eps_decay_steps``
    #: steps (absolute, so a resumed run with more ``steps`` keeps the same schedule).
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_decay_steps: int = 1500
    #: Opponent seat, drawn per game: the learner itself, the random player, a past snapshot.
    p_self: float = 0.5
    p_random: float = 0.2
    #: Share of games that start after a random number of random safe moves (exploring starts).
    p_random_start: float = 0.5
    #: Steps between snapshots added to the opponent pool, and how many are kept.
    snapshot_every: int = 1000
    pool_size: int = 6
    #: Steps between validation, metrics rows and checkpoints.
    eval_every: int = 500
    checkpoint_every: int = 1000
    #: Winning positions per height in the validation set (scored by the solver, never trained on).
    val_per_height: int = 30
    net: VersusNetConfig = field(default_factory=VersusNetConfig)

    def validate(self) -> None:
        _check_levels(self.levels)
        for name in ("steps", "n_envs", "batch_size", "buffer_size", "target_update", "snapshot_every", "eps_decay_steps", "n_step",
                     "pool_size", "eval_every", "checkpoint_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a whole number >= 1, got {v!r}")
        if not 0 <= self.p_self + self.p_random <= 1:
            raise ValueError("p_self + p_random must lie in [0, 1] (the rest are past snapshots)")
        if max(self.levels) * 3 - 2 > self.net.h_max:
            raise ValueError(f"{max(self.levels)} levels need a board of {3 * max(self.levels) - 2} rows, "
                             f"the network has {self.net.h_max}")

    def to_json(self) -> dict:
        d = asdict(self)
        d["levels"] = list(self.levels)
        d["net"] = self.net.to_json()
        return d


class _Replay:
    """Ring buffer of backed-up transitions, positions as level patterns (encoded when sampled).

    Each entry: position ``s``, action ``a``, and the target's parts ``c``, ``sign`` and
    bootstrap position ``b`` (see :func:`episode_backups`).
    """

    def __init__(self, capacity: int, h: int):
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.s = np.zeros((capacity, h), np.uint8)
        self.sh = np.zeros(capacity, np.int64)
        self.a = np.zeros(capacity, np.int64)
        self.c = np.zeros(capacity, np.float32)
        self.sign = np.zeros(capacity, np.float32)
        self.b = np.zeros((capacity, h), np.uint8)
        self.bh = np.zeros(capacity, np.int64)

    def add(self, s, sh, a, c, sign, b, bh) -> None:
        n = len(a)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.s[idx], self.sh[idx], self.a[idx], self.c[idx] = s, sh, a, c
        self.sign[idx], self.b[idx], self.bh[idx] = sign, b, bh
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, rng: np.random.Generator, n: int):
        i = rng.integers(0, self.size, n)
        return self.s[i], self.sh[i], self.a[i], self.c[i], self.sign[i], self.b[i], self.bh[i]


def _random_legal(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    keys = np.where(mask, rng.random(mask.shape), -1.0)
    return keys.argmax(axis=1)


def _state_tensors(net: VersusQNet) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Adam state as flat tensors plus the JSON part."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"opt.{pid}.{k}"] = torch.as_tensor(v).clone().reshape(-1) if torch.as_tensor(v).dim() == 0 \
                else v.clone()
    return tensors, {"param_groups": sd["param_groups"]}


def _restore_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], info: dict) -> None:
    state: dict = {}
    for name, v in tensors.items():
        if not name.startswith("opt."):
            continue
        _, pid, key = name.split(".", 2)
        state.setdefault(int(pid), {})[key] = v.reshape(()) if key == "step" else v
    opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})


def _validation_set(levels: Sequence[int], per_height: int, seed: int,
                    safe_only: bool = False) -> tuple[list[Tower], list[set[Move]]]:
    """Winning positions from random games at every height, with their winning moves (solver)."""
    from jenga_viz import solver

    rng = np.random.default_rng(seed)
    towers, winning = [], []
    for n in levels:
        got = 0
        for tower in _random_game_positions(n, rng, max(4 * per_height, 40), safe_only):
            a = solver.analyse(tower)
            if a.mover_wins:
                towers.append(tower)
                winning.append(set(a.winning_moves))
                got += 1
                if got >= per_height:
                    break
    return towers, winning


def _random_game_positions(levels: int, rng: np.random.Generator, count: int,
                           safe_only: bool = False) -> list[Tower]:
    """Positions (standing, a safe move left) met in games of uniformly random legal moves
    (``safe_only``: random safe moves, so games run to the end and late positions are met too)."""
    out: list[Tower] = []
    while len(out) < count:
        t = Tower.initial(levels)
        game: list[Tower] = []
        while not t.collapsed and t.has_safe_move():
            game.append(t)
            moves = t.safe_moves() if safe_only else t.legal_moves()
            t = t.play(moves[rng.integers(len(moves))])
        # Spread over the game rather than only its early plies.
        take = rng.permutation(len(game))[: max(1, len(game) // 4)]
        out.extend(game[i] for i in sorted(take))
    return out[:count]


def _value_kept(agent: VersusAgent, towers: list[Tower], winning: list[set[Move]]) -> float:
    if not towers:
        return float("nan")
    moves = agent.best_moves(towers)
    return float(np.mean([m in w for m, w in zip(moves, winning)]))


def train_versus(levels: Iterable[int] = DEFAULT_LEVELS, steps: int = 20000, seed: int = 0,
                 out: str | os.PathLike = "runs/versus/versus.safetensors", resume: bool = False,
                 config: VersusTrainConfig | None = None, progress: bool = True,
                 stop: Callable[[], bool] | None = None,
                 on_checkpoint: Callable[[Path, dict], None] | None = None) -> dict:
    """Train the versus Q-network by self-play; returns the final checkpoint's metadata.

    ``out`` is the checkpoint path (written atomically every ``checkpoint_every`` steps
    and at the end); metrics go to ``<out without suffix>.csv``. With ``resume`` the
    network, target network, optimizer, step count (so the epsilon schedule) and game
    counter continue from ``out``; the replay buffer and opponent pool start afresh
    (the pool from the resumed network). ``stop()`` returning True ends training after
    the current step, with a checkpoint.
    """
    torch.set_num_threads(1)  # the machine is shared: one core for training
    cfg = replace(config or VersusTrainConfig(), levels=tuple(_check_levels(levels)), steps=steps, seed=seed)
    cfg.validate()
    out = Path(out)
    metrics_path = out.with_suffix(".csv")
    h = cfg.net.h_max

    net = VersusQNet(cfg.net)
    target = VersusQNet(cfg.net)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    start_step, games_done = 0, 0
    if resume:
        tensors, meta = load_checkpoint(out)
        if meta.get("network") != cfg.net.to_json():
            raise ValueError(f"cannot resume {out}: it was trained with network {meta.get('network')}, "
                             f"this run asks for {cfg.net.to_json()}")
        net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
        tgt = {k[7:]: v for k, v in tensors.items() if k.startswith("target.")}
        target.load_state_dict(tgt if tgt else net.state_dict())
        if "optimizer" in meta:
            _restore_optimizer(opt, tensors, meta["optimizer"])
        start_step, games_done = int(meta["step"]), int(meta.get("games", 0))
        if start_step >= cfg.steps:
            return meta
    else:
        target.load_state_dict(net.state_dict())
    torch.manual_seed(cfg.seed + start_step)
    rng = np.random.default_rng(cfg.seed + 7919 * start_step)

    from jenga_viz.batched import BatchedTowers

    levels_arr = np.array(cfg.levels)
    envs = BatchedTowers(cfg.n_envs, max(cfg.levels), "zwick", h_max=h)
    learner_seat = np.zeros(cfg.n_envs, np.int64)
    opp_kind = np.zeros(cfg.n_envs, np.int64)   # 0 self, 1 random, 2.. snapshot index + 2
    pool: list[VersusQNet] = []

    def new_game(i: int) -> None:
        tower = Tower.initial(int(rng.choice(levels_arr)))
        if rng.random() < cfg.p_random_start:
            # Exploring starts: begin after random safe moves, so positions late in the
            # game (where values are first learned) are met often at every height.
            for _ in range(int(rng.integers(0, 4 * tower.height + 1))):
                safe = tower.safe_moves()
                nxt = tower.play(safe[rng.integers(len(safe))]) if safe else tower
                if not nxt.has_safe_move():
                    break
                tower = nxt
        envs.set_tower(i, tower)
        learner_seat[i] = rng.integers(2)
        u = rng.random()
        if u < cfg.p_self or not pool and u >= cfg.p_self + cfg.p_random:
            opp_kind[i] = 0
        elif u < cfg.p_self + cfg.p_random:
            opp_kind[i] = 1
        else:
            opp_kind[i] = 2 + rng.integers(len(pool))

    def snapshot() -> None:
        snap = VersusQNet(cfg.net)
        snap.load_state_dict(net.state_dict())
        snap.eval()
        pool.append(snap)
        if len(pool) > cfg.pool_size:
            pool.pop(0)
            opp_kind[opp_kind >= 2] = np.maximum(opp_kind[opp_kind >= 2] - 1, 2)

    snapshot()
    for i in range(cfg.n_envs):
        new_game(i)
    replay = _Replay(cfg.buffer_size, h)
    episodes: list[list[tuple]] = [[] for _ in range(cfg.n_envs)]
    val_towers, val_winning = _validation_set(cfg.levels, cfg.val_per_height, seed=12345)
    val_agent = VersusAgent(net)

    write_header = not (resume and metrics_path.exists())
    metrics_path.parent.mkdir(parents=True, exist_ok=True)
    mfile = open(metrics_path, "a" if not write_header else "w", newline="")
    fields = ["step", "games", "epsilon", "td_loss", "q_mean", "learner_win_rate_vs_random",
              "learner_win_rate_vs_pool", "validation_value_kept", "wall_seconds"]
    writer = csv.DictWriter(mfile, fieldnames=fields)
    if write_header:
        writer.writeheader()

    losses: list[float] = []
    qs: list[float] = []
    results = {1: [], 2: []}   # opponent kind (random / pool) -> learner won?
    last_val = float("nan")
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=cfg.steps, initial=start_step, desc="versus self-play", unit="step",
                   dynamic_ncols=True)

    def epsilon(step: int) -> float:
        frac = min(1.0, step / cfg.eps_decay_steps)
        return cfg.eps_start + frac * (cfg.eps_end - cfg.eps_start)

    def write_checkpoint(step: int) -> dict:
        tensors = {f"net.{k}": v for k, v in net.state_dict().items()}
        tensors.update({f"target.{k}": v for k, v in target.state_dict().items()})
        opt_t, opt_info = _optimizer_tensors(opt)
        tensors.update(opt_t)
        meta = {
            "mode": "versus", "levels": list(cfg.levels), "network": cfg.net.to_json(),
            "encodings": {"dir": cfg.net.dir, "heu": cfg.net.heu, "count_features": cfg.net.count_features},
            "options": cfg.to_json(), "optimizer": opt_info, "step": step, "games": games_done,
            "episode": games_done, "validation_score": last_val,
            "validation": f"value_kept_rate on {cfg.val_per_height} winning positions per height "
                          f"from random games (solver verdicts)",
        }
        save_checkpoint(out, tensors, meta)
        if on_checkpoint is not None:
            on_checkpoint(out, meta)
        return meta

    step = start_step
    meta: dict = {}
    try:
        while step < cfg.steps:
            eps = epsilon(step) if step >= cfg.start_learning else 1.0
            s = envs.patterns.copy()
            sh = envs.heights.copy()
            enc = encode(s, sh, cfg.net)
            mask = enc.mask
            mover_is_learner = (envs.moves % 2) == learner_seat
            with torch.no_grad():
                q = masked(net.q_encoded(enc), mask).numpy()
            actions = q.argmax(axis=1)
            # Past-snapshot seats: their greedy moves (5% random so games vary).
            for k in np.unique(opp_kind[~mover_is_learner]):
                if k >= 2:
                    sel = np.flatnonzero(~mover_is_learner & (opp_kind == k))
                    sub = encode(s[sel], sh[sel], cfg.net)
                    with torch.no_grad():
                        qk = masked(pool[int(k) - 2].q_encoded(sub), sub.mask).numpy()
                    actions[sel] = qk.argmax(axis=1)
            explore = rng.random(cfg.n_envs) < eps
            explore |= ~mover_is_learner & (opp_kind == 1)                    # random player
            explore |= ~mover_is_learner & (opp_kind >= 2) & (rng.random(cfg.n_envs) < 0.05)
            rand = _random_legal(mask, rng)
            actions = np.where(explore, rand, actions)
            # Greedy for the current network: what a multi-step backup may follow.
            greedy = ~explore & (mover_is_learner | (opp_kind == 0))
            res = envs.step(actions.astype(np.int64))
            r = np.where(res.collapsed, -1.0, np.where(res.goal, 1.0, 0.0)).astype(np.float32)
            d = res.collapsed | res.goal
            for i in range(cfg.n_envs):
                episodes[i].append((s[i], sh[i], int(actions[i]), float(r[i]), bool(d[i]), bool(greedy[i])))
            for i in np.flatnonzero(d):
                won = (r[i] > 0) == bool(mover_is_learner[i])
                if opp_kind[i] >= 1:
                    results[1 if opp_kind[i] == 1 else 2].append(won)
                games_done += 1
                ep = episodes[i]
                final = envs.patterns[i].copy(), int(envs.heights[i])
                backups = episode_backups([e[3] for e in ep], [e[4] for e in ep], [e[5] for e in ep], cfg.n_step,
                                          cfg.gamma)
                boot = [(ep[k][0], ep[k][1]) if k < len(ep) else final for _, _, k in backups]
                replay.add(np.stack([e[0] for e in ep]), np.array([e[1] for e in ep]),
                           np.array([e[2] for e in ep]), np.array([b[0] for b in backups], np.float32),
                           np.array([b[1] for b in backups], np.float32), np.stack([b[0] for b in boot]),
                           np.array([b[1] for b in boot]))
                episodes[i] = []
                new_game(int(i))

            if step >= cfg.start_learning and replay.size >= cfg.batch_size:
                bs, bsh, ba, bc, bsign, bs2, bs2h = replay.sample(rng, cfg.batch_size)
                e1 = encode(bs, bsh, cfg.net)
                e2 = encode(bs2, bs2h, cfg.net)
                bd = bsign == 0
                q_all = net.q_encoded(e1)
                q_sa = q_all.gather(1, torch.from_numpy(ba)[:, None]).squeeze(1)
                with torch.no_grad():
                    nq_t = target.q_encoded(e2)
                    nq_o = net.q_encoded(e2) if cfg.double else None
                    y = versus_targets(torch.from_numpy(bc), torch.from_numpy(bd), nq_t,
                                       torch.from_numpy(e2.mask), nq_o, torch.from_numpy(bsign))
                loss = F.smooth_l1_loss(q_sa, y)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
                opt.step()
                losses.append(float(loss.detach()))
                qs.append(float(q_sa.detach().mean()))
            step += 1
            if step % cfg.target_update == 0:
                target.load_state_dict(net.state_dict())
            if step % cfg.snapshot_every == 0:
                snapshot()
            if step % cfg.eval_every == 0 or step == cfg.steps:
                net.eval()
                last_val = _value_kept(val_agent, val_towers, val_winning)
                net.train()
                row = {
                    "step": step, "games": games_done, "epsilon": round(eps, 4),
                    "td_loss": float(np.mean(losses)) if losses else float("nan"),
                    "q_mean": float(np.mean(qs)) if qs else float("nan"),
                    "learner_win_rate_vs_random": float(np.mean(results[1][-500:])) if results[1] else float("nan"),
                    "learner_win_rate_vs_pool": float(np.mean(results[2][-500:])) if results[2] else float("nan"),
                    "validation_value_kept": last_val,
                    "wall_seconds": round(time.perf_counter() - t0, 1),
                }
                writer.writerow(row)
                mfile.flush()
                losses.clear()
                qs.clear()
                if bar is not None:
                    bar.set_postfix(kept=f"{last_val:.3f}", vs_rand=f"{row['learner_win_rate_vs_random']:.2f}",
                                    loss=f"{row['td_loss']:.4f}")
            if step % cfg.checkpoint_every == 0:
                meta = write_checkpoint(step)
            if bar is not None:
                bar.update(1)
            if stop is not None and stop():
                break
    finally:
        if bar is not None:
            bar.close()
        mfile.close()
    meta = write_checkpoint(step)
    return meta


# --- evaluation ------------------------------------------------------------------------------

def _start_position(levels: int, start: str, rng: np.random.Generator) -> Tower:
    """A starting tower: fresh, or after a random number of uniformly random safe moves."""
    from jenga_viz import solver

    if start == "initial":
        return Tower.initial(levels)
    while True:
        t = Tower.initial(levels)
        for _ in range(int(rng.integers(0, 2 * levels + 1))):
            safe = t.safe_moves()
            if not safe:
                break
            t = t.play(safe[rng.integers(len(safe))])
        if not t.has_safe_move():
            continue
        if start == "winning" and not solver.mover_wins(t):
            continue
        return t


def _opponent_moves(opponent: str, towers: list[Tower], rng: np.random.Generator,
                    opp_agent: VersusAgent | None) -> list[Move]:
    from jenga_viz import solver

    if opponent == "random":
        out = []
        for t in towers:
            legal = t.legal_moves()
            out.append(legal[rng.integers(len(legal))])
        return out
    if opponent == "random_safe":
        out = []
        for t in towers:
            pick = t.safe_moves() or t.legal_moves()
            out.append(pick[rng.integers(len(pick))])
        return out
    if opponent == "solver":
        out = []
        for t in towers:
            a = solver.analyse(t)
            # Perfect play: a winning move when there is one, else keep the game as long as possible.
            pick = a.winning_moves or a.longest_moves or a.safe_moves or t.legal_moves()
            out.append(pick[rng.integers(len(pick))])
        return out
    assert opp_agent is not None
    return [m for m in opp_agent.best_moves(towers)]  # type: ignore[misc]


def evaluate_versus(levels: int | Iterable[int], opponent: str = "random", games: int = 100,
                    checkpoint: str | os.PathLike | None = None, seed: int = 0, start: str | None = None,
                    opponent_checkpoint: str | os.PathLike | None = None,
                    agent: VersusAgent | None = None, positions: Sequence[Tower] | None = None) -> dict:
    """Play the versus agent (greedy) against ``opponent`` and count.

    ``levels``: one starting height or several (games cycle through them).
    ``opponent``: ``"random"`` (uniform over legal moves), ``"random_safe"`` (uniform over
    safe moves), ``"solver"`` (perfect play) or ``"dqn"`` (the agent itself, or
    ``opponent_checkpoint``). ``start``: ``"initial"`` (a fresh tower; the agent moves
    first in every other game), ``"random"`` (after up to ``2 * levels`` random safe moves;
    alternating first player) or ``"winning"`` (like random, but only positions the solver
    calls winning for the player to move, and the agent moves first); by default
    ``"winning"`` against the solver, ``"random"`` against dqn, ``"initial"`` otherwise.
    ``positions``: explicit starting towers instead (cycled over ``games``; the agent
    moves first); ``levels`` is then only checked.

    Returns ``{"games", "wins", "losses", "first_player_games", "value_kept_rate", ...}``
    where ``value_kept_rate`` is, over every position the agent faced while winning by the
    solver's verdict, the share of its moves that kept it winning (``value_positions``
    counts those positions; the rate is ``None`` when there were none).
    """
    from jenga_viz import solver

    heights = [levels] if isinstance(levels, (int, np.integer)) else list(levels)
    heights = _check_levels(heights)
    if opponent not in OPPONENTS:
        raise ValueError(f"unknown opponent {opponent!r}: choose one of {', '.join(OPPONENTS)}")
    if isinstance(games, bool) or not isinstance(games, int) or games < 1:
        raise ValueError(f"games must be a whole number >= 1, got {games!r}")
    start = start or {"solver": "winning", "dqn": "random"}.get(opponent, "initial")
    if start not in STARTS:
        raise ValueError(f"unknown start {start!r}: choose one of {', '.join(STARTS)}")
    torch.set_num_threads(1)
    if agent is None:
        agent = VersusAgent.load(checkpoint)
    opp_agent = None
    if opponent == "dqn":
        opp_agent = agent if opponent_checkpoint is None else VersusAgent.load(opponent_checkpoint)
    rng = np.random.default_rng(seed)

    if positions is not None:
        positions = list(positions)
        if not positions or any(not isinstance(t, Tower) or t.collapsed or not t.has_safe_move()
                                for t in positions):
            raise ValueError("positions must be standing Towers with a safe move left")
        towers = [positions[g % len(positions)] for g in range(games)]
        agent_first = [True] * games
        heights = sorted({t.initial_levels for t in positions})
        start = "given"
    else:
        towers = [_start_position(heights[g % len(heights)], start, rng) for g in range(games)]
        agent_first = [start == "winning" or g % 2 == 0 for g in range(games)]
    start_levels = [t.initial_levels if positions is not None else heights[g % len(heights)]
                    for g, t in enumerate(towers)]
    agent_to_move = list(agent_first)
    winner_is_agent: list[bool | None] = [None] * games
    kept = faced = 0
    per_height: dict[int, dict[str, int]] = {}
    live = list(range(games))
    while live:
        mine = [g for g in live if agent_to_move[g]]
        theirs = [g for g in live if not agent_to_move[g]]
        moves: dict[int, Move] = {}
        if mine:
            for g, m in zip(mine, agent.best_moves([towers[g] for g in mine])):
                moves[g] = m  # type: ignore[assignment]
                a = solver.analyse(towers[g])
                if a.mover_wins:
                    faced += 1
                    kept += m in a.winning_moves
        if theirs:
            for g, m in zip(theirs, _opponent_moves(opponent, [towers[g] for g in theirs], rng, opp_agent)):
                moves[g] = m
        still = []
        for g in live:
            t = towers[g].play(moves[g])
            mover_agent = agent_to_move[g]
            if t.collapsed:
                winner_is_agent[g] = not mover_agent
            elif not t.has_safe_move():
                winner_is_agent[g] = mover_agent
            else:
                towers[g] = t
                agent_to_move[g] = not mover_agent
                still.append(g)
                continue
            towers[g] = t
        live = still
    for g in range(games):
        n = start_levels[g]
        ph = per_height.setdefault(n, {"games": 0, "wins": 0})
        ph["games"] += 1
        ph["wins"] += bool(winner_is_agent[g])
    wins = sum(bool(w) for w in winner_is_agent)
    return {
        "games": games,
        "wins": wins,
        "losses": games - wins,
        "first_player_games": sum(agent_first),
        "value_kept_rate": (kept / faced) if faced else None,
        "value_positions": faced,
        "levels": heights,
        "opponent": opponent,
        "start": start,
        "per_height": {str(k): v for k, v in sorted(per_height.items())},
    }


def value_kept_on_random_positions(levels: int | Iterable[int] = DEFAULT_LEVELS, positions: int = 200,
                                   checkpoint: str | os.PathLike | None = None, seed: int = 0,
                                   agent: VersusAgent | None = None, safe_only: bool = False) -> dict:
    """Over positions met in games of uniformly random legal moves, at each height: among those
    the solver calls winning for the mover, the share where the agent's move keeps it winning.
    ``safe_only``: games of random *safe* moves instead, which run to the end (late positions).

    Returns ``{"value_kept_rate", "positions", "per_height": {n: {"positions", "kept", "rate"}}}``.
    """
    heights = [levels] if isinstance(levels, (int, np.integer)) else list(levels)
    heights = _check_levels(heights)
    torch.set_num_threads(1)
    if agent is None:
        agent = VersusAgent.load(checkpoint)
    per: dict[str, dict] = {}
    total_kept = total = 0
    for n in heights:
        towers, winning = _validation_set([n], positions, seed=seed + n, safe_only=safe_only)
        moves = agent.best_moves(towers)
        k = sum(m in w for m, w in zip(moves, winning))
        per[str(n)] = {"positions": len(towers), "kept": k, "rate": k / len(towers) if towers else None}
        total_kept += k
        total += len(towers)
    return {"value_kept_rate": total_kept / total if total else None, "positions": total, "per_height": per}
