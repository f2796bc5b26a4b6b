"""The games a trainer plays: many at once, their rewards, and who sits in each seat.

* :class:`RulesGames` -- ``n`` games on :class:`~jenga_viz.batched.BatchedTowers` (the
  rules, vectorised and proved equal to :class:`~jenga_viz.tower.Tower`);
  :class:`PhysicsGames` -- ``n`` pybullet towers (the rules decide what is legal, pybullet
  whether the tower stood). Both present :class:`Games`: ``observe``, ``random_actions``,
  ``step`` and ``moves``, so the trainer does not care which it plays.
* Rewards: solo play scores each move by the seed's reward (section 5.3,
  :func:`seed_rewards`, equal to :func:`jenga_viz.tower.reward`); the two-player game by
  its outcome from the mover's view (:func:`versus_rewards`: -1 for toppling the tower,
  +1 for leaving the opponent only toppling moves, 0 otherwise -- the vectorised
  :func:`jenga_viz.tower.versus_outcome`).
* :class:`Seats` -- who chooses each move. Solo: the learner, epsilon-greedy. Versus: the
  learner holds one seat (drawn per game); the other is, drawn per game, the learner
  itself, the random player, or one of the last few frozen snapshots of the network
  (the opponent pool), so the learner does not overfit to its own play.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np
import torch

from jenga_viz.agent.encoding import encode
from jenga_viz.positions import RandomStart, random_start
from jenga_viz.rollouts import TowerState
from jenga_viz.agent.targets import greedy_actions
from jenga_viz.batched import BatchedTowers
from jenga_viz.tower import PATTERN_CENTRE_ONLY, PATTERN_SIDES_ONLY, VERSUS_LOSS, VERSUS_ONGOING, VERSUS_WIN, Tower, reward_config

__all__ = ["GAMES", "EnvStep", "Games", "RulesGames", "PhysicsGames", "Seats", "seed_rewards", "versus_rewards",
           "q_values"]

#: What a game is scored by: the seed's solo reward, or the two-player outcome.
GAMES: tuple[str, ...] = ("solo", "versus")


def seed_rewards(patterns: np.ndarray, moves: np.ndarray, fell: np.ndarray, goal: np.ndarray,
                 preset: str = "local") -> np.ndarray:
    """The section 5.3 reward, vectorised: equal to :func:`jenga_viz.tower.reward` per tower."""
    cfg = reward_config(preset)
    centre = (patterns == PATTERN_CENTRE_ONLY).sum(axis=1)
    sides = (patterns == PATTERN_SIDES_ONLY).sum(axis=1)
    r = moves + cfg.pattern_weight * (centre - sides)
    return np.where(fell, cfg.fell, np.where(goal, cfg.goal, r)).astype(np.float32)


def versus_rewards(fell: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The two-player outcome from the mover's view: -1 toppled, +1 the opponent has no safe move, else 0."""
    return np.where(fell, VERSUS_LOSS, np.where(goal, VERSUS_WIN, VERSUS_ONGOING)).astype(np.float32)


@torch.no_grad()
def q_values(net: torch.nn.Module, patterns: np.ndarray, masks: np.ndarray) -> torch.Tensor:
    """A network's Q-values for positions given as patterns and the rules' masks."""
    cfg = net.cfg  # type: ignore[attr-defined]
    return net(encode(patterns, cfg, masks if cfg.needs_masks else None))


@dataclass
class EnvStep:
    """One batched step: next positions *before* any reset (for the buffer), rewards, dones."""

    next_patterns: np.ndarray
    next_masks: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    #: (moves the tower stood, return, collapsed) of each game that ended this step, with its index.
    finished: list[tuple[int, int, float, bool]] = field(default_factory=list)


class Games(Protocol):
    """What a trainer plays: ``n`` games of boards with ``h_max`` rows."""

    n: int
    h_max: int

    @property
    def moves(self) -> np.ndarray: ...
    def observe(self) -> tuple[np.ndarray, np.ndarray]: ...
    def random_actions(self) -> np.ndarray: ...
    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> EnvStep:
        """Play one move in every game (``active``: only in those games)."""
    def close(self) -> None: ...


class RulesGames:
    """``n`` games on :class:`BatchedTowers`; a game ends when the tower falls or no safe move is left.

    A new game starts from a fresh tower of a height drawn uniformly from ``levels`` or,
    with probability ``p_random_start`` (exploring starts), from a random reachable position
    (:func:`~jenga_viz.positions.random_start`: random safe moves from the fresh tower),
    so positions off the fresh tower's line and late in the game are met at every height.
    """

    def __init__(self, n: int, levels: Sequence[int], h_max: int, stability: str = "zwick", game: str = "solo",
                 reward_preset: str = "local", p_random_start: float = 0.0, seed: int = 0) -> None:
        if game not in GAMES:
            raise ValueError(f"game must be one of {', '.join(GAMES)}, got {game!r}")
        self.levels = [int(v) for v in levels]
        self.towers = BatchedTowers(n, max(self.levels), stability, h_max=h_max)
        self.n, self.h_max, self.game = n, self.towers.h_max, game
        self.stability = stability
        self.preset = reward_preset
        self.p_random_start = p_random_start
        self.rng = np.random.default_rng(seed)
        self.returns = np.zeros(n, dtype=np.float64)
        # One height and no exploring starts: BatchedTowers.reset is the whole story (fast).
        self._plain = len(set(self.levels)) == 1 and p_random_start == 0
        #: Where each game's current game started (and the moves that led there), when not plain.
        self.starts: list[RandomStart | None] = [None] * n
        if not self._plain:
            for i in range(n):
                self._new_game(i)

    @property
    def moves(self) -> np.ndarray:
        return self.towers.moves

    def _new_game(self, i: int) -> None:
        rng = self.rng
        levels = int(rng.choice(self.levels))
        if rng.random() < self.p_random_start:
            # Solo: the positions eval --start random measures (1 .. 6n-12 moves), with the moves
            # that led there counted by the reward; versus: 0 .. 4n random safe moves.
            prefix = None if self.game == "solo" else int(rng.integers(0, 4 * levels + 1))
            start = random_start(levels, rng, prefix, self.stability)
        else:
            start = RandomStart(Tower.initial(levels, self.stability), ())
        self.starts[i] = start
        self.towers.set_tower(i, start.tower, start.prefix if self.game == "solo" else 0)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        return self.towers.patterns.copy(), self.towers.action_masks()

    def random_actions(self) -> np.ndarray:
        return self.towers.sample_actions(self.rng)

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> EnvStep:
        res = self.towers.step(np.asarray(actions, dtype=np.int64), active)
        if res.illegal.any():  # the agent masks; reaching this is a bug, not a lesson
            raise RuntimeError(f"illegal action chosen for towers {np.flatnonzero(res.illegal)[:5]}")
        pats = self.towers.patterns.copy()
        masks = self.towers.action_masks()
        if self.game == "solo":
            r = seed_rewards(pats, self.towers.moves, res.collapsed, res.goal, self.preset)
        else:
            r = versus_rewards(res.collapsed, res.goal)
        done = res.collapsed | res.goal
        self.returns += r
        # "moves" reported = moves the tower survived (a toppling move does not count).
        finished = [(int(i), int(self.towers.moves[i] - res.collapsed[i]), float(self.returns[i]),
                     bool(res.collapsed[i])) for i in np.flatnonzero(done)]
        if done.any():
            if self._plain:
                self.towers.reset(done)
            else:
                for i in np.flatnonzero(done):
                    self._new_game(int(i))
            self.returns[done] = 0.0
        return EnvStep(pats, masks, r, done, finished)

    def close(self) -> None:
        pass


class PhysicsGames:
    """``n`` pybullet towers. The rules decide what is legal, pybullet whether the tower stood;
    the game also ends when the rules see no safe move.

    The towers live in :class:`~jenga_viz.rollouts.TowerShard` s: in this process
    (``workers=0``), in ``workers`` worker processes (``backend="process"``) or as Ray
    actors (``backend="ray"``, ``ray_address``); the learner stays here. Each tower's
    randomness is its own (:func:`~jenga_viz.rollouts.tower_seed`), so the same ``seed``
    gives the same games wherever they run; the random moves are drawn here.

    ``banks``: how many :class:`Bank` s the trainer plays in turn, one step in flight while it
    learns from another (default: 2 for solo games of at least 4 towers, else 1; the same
    for any number of workers, so the games do not depend on it).
    """

    def __init__(self, n: int, levels: Sequence[int], h_max: int, stability: str = "zwick", game: str = "solo",
                 reward_preset: str = "local", p_random_start: float = 0.0, seed: int = 0, workers: int = 0,
                 backend: str = "process", ray_address: str | None = None, banks: int | None = None,
                 extract: str = "teleport", careful: bool = False) -> None:
        from jenga_viz.rollouts import ShardPool

        if game not in GAMES:
            raise ValueError(f"game must be one of {', '.join(GAMES)}, got {game!r}")
        self.n, self.levels, self.stability, self.game = n, [int(v) for v in levels], stability, game
        self.h_max = h_max
        if banks is None:
            banks = 2 if game == "solo" and n >= 4 else 1
        if isinstance(banks, bool) or not isinstance(banks, int) or not 1 <= banks <= n:
            raise ValueError(f"banks must be a whole number from 1 to the number of towers ({n}), got {banks!r}")
        self.banks = banks
        self.rng = np.random.default_rng(seed)
        self.pool = ShardPool(n, self.levels, h_max, stability, game, reward_preset, seed,
                              workers=max(1, workers), backend=backend if workers else "local",
                              ray_address=ray_address, p_random_start=p_random_start, extract=extract,
                              careful=careful)

    @property
    def moves(self) -> np.ndarray:
        return np.array([st.moves for st in self.pool.states], dtype=np.int64)

    @property
    def games(self) -> int:
        """Games started so far (every tower's current one included)."""
        return sum(st.game for st in self.pool.states)

    def _arrays(self, states: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
        """Patterns and legal moves (less the careful pushes that stopped there) of each tower's state."""
        pats = np.zeros((self.n, self.h_max), dtype=np.uint8)
        masks = np.zeros((self.n, 3 * self.h_max), dtype=bool)
        for i, st in enumerate(states):
            pats[i, : st.tower.height] = st.tower.levels[: self.h_max]
            masks[i] = st.action_mask(self.h_max)
        return pats, masks

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        return self._arrays(self.pool.states)

    def random_actions(self, rows: np.ndarray | None = None) -> np.ndarray:
        """A uniformly random legal action per tower (-1 where none), or per tower of ``rows``."""
        picked = range(self.n) if rows is None else [int(i) for i in rows]
        out = np.full(len(picked), -1, dtype=np.int64)
        for i, k in enumerate(picked):
            st = self.pool.states[k]
            legal = np.flatnonzero(st.action_mask(self.h_max))
            if legal.size:
                out[i] = self.rng.choice(legal)
        return out

    def submit(self, actions: np.ndarray, active: np.ndarray | None = None) -> int:
        """Start a move in every (``active``) tower without waiting; :meth:`collect` takes the ticket."""
        return self.pool.submit(actions, active)

    def collect(self, ticket: int) -> EnvStep:
        """The :class:`EnvStep` of step ``ticket`` (steps are collected in submission order)."""
        rewards = np.zeros(self.n, dtype=np.float32)
        done = np.zeros(self.n, dtype=bool)
        finished = []
        final: dict[int, Any] = {}
        for ids, res in self.pool.collect(ticket):
            rewards[ids] = res.rewards
            done[ids] = res.dones
            for i, moves, ret, fell, tower in res.ended:
                finished.append((i, moves, ret, fell))
                final[i] = TowerState(tower, 0)
        # The positions the moves led to, before any finished game was reset (for the buffer).
        pats, masks = self._arrays([final.get(i, st) for i, st in enumerate(self.pool.states)])
        finished.sort()
        return EnvStep(pats, masks, rewards, done, finished)

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> EnvStep:
        return self.collect(self.submit(actions, active))

    def close(self) -> None:
        self.pool.close()


class Bank:
    """Some of a :class:`Games`' towers (``rows``), stepped together, with indices of their own (0..n-1).

    The trainer plays each bank in turn and keeps one bank's step in flight while it learns
    from another's (:attr:`PhysicsGames.banks`): the workers always have a step queued, so
    neither a slow move in one worker nor the learner leaves the other idle. A bank of
    every row steps the games directly (the rules engine, or one bank), exactly as before.
    """

    def __init__(self, games: Games, rows: np.ndarray) -> None:
        self.games, self.rows = games, np.asarray(rows, dtype=np.int64)
        self.n = len(self.rows)
        self.whole = self.n == games.n and bool((self.rows == np.arange(games.n)).all())

    @property
    def moves(self) -> np.ndarray:
        return self.games.moves if self.whole else self.games.moves[self.rows]

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        obs, masks = self.games.observe()
        return (obs, masks) if self.whole else (obs[self.rows], masks[self.rows])

    def random_actions(self) -> np.ndarray:
        if self.whole:
            return self.games.random_actions()
        return self.games.random_actions(self.rows)  # type: ignore[call-arg]

    def submit(self, actions: np.ndarray, active: np.ndarray | None = None) -> Any:
        """Start this bank's step (the whole games' step, waited for, when the bank is every row)."""
        if self.whole:
            return self.games.step(actions, active)
        full = np.zeros(self.games.n, dtype=np.int64)
        on = np.zeros(self.games.n, dtype=bool)
        full[self.rows] = actions
        on[self.rows] = True if active is None else active
        return self.games.submit(full, on)  # type: ignore[attr-defined]

    def collect(self, ticket: Any) -> EnvStep:
        """The :class:`EnvStep` of this bank's step ``ticket``, in the bank's own indices."""
        if self.whole:
            return ticket
        res = self.games.collect(ticket)  # type: ignore[attr-defined]
        local = {int(i): k for k, i in enumerate(self.rows)}
        return EnvStep(res.next_patterns[self.rows], res.next_masks[self.rows], res.rewards[self.rows],
                       res.dones[self.rows], [(local[i], *rest) for i, *rest in res.finished if i in local])


def banks_of(games: Games) -> list[Bank]:
    """``games.banks`` interleaved banks (tower ``i`` in bank ``i % banks``, so each bank spans every
    worker), or one bank of every tower."""
    count = int(getattr(games, "banks", 1))
    return [Bank(games, np.arange(b, games.n, count)) for b in range(count)]


class Seats:
    """Who chooses the move in each of ``n`` games, and with which network.

    Solo (``two_player=False``): the learner, always. Versus: ``learner_seat[i]`` (0 or 1:
    whether the learner moves on even or odd moves of game ``i``) and ``opponent[i]``:
    :data:`SELF` (the learner's own network), :data:`RANDOM` (uniform legal moves) or
    ``2 + k`` (snapshot ``k`` of the pool, greedy, exploring ``snapshot_explore`` of its moves).
    """

    SELF, RANDOM = 0, 1

    def __init__(self, n: int, two_player: bool, rng: np.random.Generator, p_self: float = 0.5,
                 p_random: float = 0.2, pool_size: int = 6, snapshot_explore: float = 0.05) -> None:
        self.n, self.two_player, self.rng = n, two_player, rng
        self.p_self, self.p_random, self.pool_size = p_self, p_random, pool_size
        self.snapshot_explore = snapshot_explore
        self.learner_seat = np.zeros(n, np.int64)
        self.opponent = np.zeros(n, np.int64)
        self.pool: list[torch.nn.Module] = []
        #: Per opponent kind (RANDOM, or 2 for the pool): 1/0 for the learner's recent wins.
        self.results: dict[int, list[int]] = {self.RANDOM: [], 2: []}
        if two_player:
            self.new_games(np.arange(n))

    def snapshot(self, net: torch.nn.Module) -> None:
        """Freeze a copy of ``net`` into the opponent pool (the oldest leaves when it is full)."""
        if not self.two_player:
            return
        snap = copy.deepcopy(net).eval()
        self.pool.append(snap)
        if len(self.pool) > self.pool_size:
            self.pool.pop(0)
            older = self.opponent >= 2
            self.opponent[older] = np.maximum(self.opponent[older] - 1, 2)

    def new_games(self, games: np.ndarray) -> None:
        """Draw the seats of the games that just (re)started."""
        if not self.two_player:
            return
        for i in np.asarray(games, dtype=np.int64):
            self.learner_seat[i] = self.rng.integers(2)
            u = self.rng.random()
            if u < self.p_self or (not self.pool and u >= self.p_self + self.p_random):
                self.opponent[i] = self.SELF
            elif u < self.p_self + self.p_random:
                self.opponent[i] = self.RANDOM
            else:
                self.opponent[i] = 2 + self.rng.integers(len(self.pool))

    def learner_moves(self, moves: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: the learner makes the next move of each game (``moves`` made so far)."""
        if not self.two_player:
            return np.ones(self.n, dtype=bool)
        return (np.asarray(moves) % 2) == self.learner_seat

    def act(self, net: torch.nn.Module, obs: np.ndarray, masks: np.ndarray, random_actions: np.ndarray,
            moves: np.ndarray, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
        """The moves of every game and whether each was the current network's greedy choice.

        With probability ``epsilon`` a seat of the learner's network plays ``random_actions``;
        the random player always does; a snapshot seat plays its own greedy move, or a
        random one ``snapshot_explore`` of the time. Returns ``(actions, greedy)``.
        """
        if epsilon >= 1.0:
            return random_actions, np.zeros(self.n, dtype=bool)
        greedy = greedy_actions(q_values(net, obs, masks), masks)
        explore = self.rng.random(self.n) < epsilon
        actions = greedy
        if self.two_player:
            learner = self.learner_moves(moves)
            theirs = ~learner
            for k in np.unique(self.opponent[theirs]):
                if k >= 2:
                    sel = np.flatnonzero(theirs & (self.opponent == k))
                    snap = self.pool[int(k) - 2]
                    actions[sel] = greedy_actions(q_values(snap, obs[sel], masks[sel]), masks[sel])
            explore |= theirs & (self.opponent == self.RANDOM)
            explore |= theirs & (self.opponent >= 2) & (self.rng.random(self.n) < self.snapshot_explore)
            on_policy = ~explore & (learner | (self.opponent == self.SELF))
        else:
            on_policy = ~explore
        return np.where(explore, random_actions, actions), on_policy

    def record(self, finished: list[tuple[int, int, float, bool]], rewards: np.ndarray,
               learner_moved: np.ndarray) -> None:
        """Note who won each game that ended (versus: per opponent kind, the last 500)."""
        if not self.two_player:
            return
        for i, *_ in finished:
            won = (rewards[i] > 0) == bool(learner_moved[i])
            kind = int(self.opponent[i])
            if kind >= self.RANDOM:
                results = self.results[self.RANDOM if kind == self.RANDOM else 2]
                results.append(int(won))
                del results[:-500]

    def win_rate(self, kind: int) -> float:
        """The learner's recent win rate against the random player (``RANDOM``) or the pool (``2``)."""
        r = self.results[kind]
        return float(np.mean(r)) if r else float("nan")
