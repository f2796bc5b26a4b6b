"""Pybullet towers stepped in worker processes (or Ray actors) for the trainer.

A :class:`TowerShard` owns some of the trainer's towers (their global indices ``ids``)
and plays one move in each when asked. Where it lives is the only thing that changes:

* ``"local"``: in the caller's process (the page's trainer child, tests);
* ``"process"``: one :class:`~concurrent.futures.ProcessPoolExecutor` with one worker per
  shard (the ``fork`` start method, as ``physics_preview``; the worker keeps its shard
  between calls, so a tower never leaves the process that simulates it);
* ``"ray"``: one Ray actor per shard (``pip install -e ".[cluster]"``), for users who
  outgrow one machine.

Every tower's randomness is its own: the physics seed and the height of its ``g``-th game
come from ``(seed, tower index, g)`` alone, so the same seeds give the same transitions
whatever the number of shards and wherever they run (tests compare process pool and Ray).

A worker that dies is replaced: the caller keeps each tower's rules position, so the new
worker rebuilds its towers at those positions (same physics seed) and the move that was
in flight is played again. This module never imports torch: a worker is numpy, the rules
and pybullet.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import socket
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from jenga_viz.positions import random_start
from jenga_viz.tower import Tower, move_from_action, reward, solo_outcome, versus_outcome

__all__ = ["TowerShard", "TowerState", "ShardStep", "ShardPool", "BACKENDS", "MAX_WORKERS", "check_workers",
           "check_ray_address", "tower_seed", "play_move", "die_with_parent", "FAILURES"]

log = logging.getLogger(__name__)

BACKENDS = ("local", "process", "ray")
#: More workers than this is a typo, not a machine.
MAX_WORKERS = 256
#: How often one step may lose its worker before the run gives up.
RESTARTS_PER_STEP = 3
#: Workers restarted because one died (tests and logs).
FAILURES = {"workers_restarted": 0}
#: Training towers' physics seeds lie at and above this (validation and evaluation seeds below it).
TRAIN_SEED_BASE = 1_000_000


def check_workers(workers: object) -> int:
    """``workers`` as a whole number of worker processes, 1..MAX_WORKERS; ``ValueError`` otherwise."""
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or not 1 <= int(workers) <= MAX_WORKERS:
        raise ValueError(f"--workers must be a whole number from 1 to {MAX_WORKERS} (one per core is "
                         f"{os.cpu_count() or 1}), got {workers!r}")
    return int(workers)


def check_ray_address(address: str, timeout: float = 3.0) -> None:
    """``ValueError`` when ``address`` (``host:port`` or ``ray://host:port``) does not answer.

    ``local`` (a Ray instance started here) and ``auto`` (the one this machine runs) are
    left to Ray itself. Checked by a plain TCP connect, so a wrong address fails in seconds,
    not after Ray's minute of retries.
    """
    if address in ("local", "auto"):
        return
    text = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"--ray {address!r} is not an address: give HOST:PORT (e.g. 10.0.0.5:6379), "
                         f"ray://HOST:PORT, or local")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ValueError(f"--ray {address}: no Ray cluster answers there ({exc.strerror or exc}); "
                         f"start one with `ray start --head`, or pass --ray local") from None


def tower_seed(seed: int, index: int, game: int) -> int:
    """The physics seed of tower ``index``'s ``game``-th game in a run with ``seed``."""
    state = np.random.SeedSequence([int(seed), int(index), int(game)]).generate_state(1)[0]
    return TRAIN_SEED_BASE + int(state) % 1_000_000_000


@dataclass
class TowerState:
    """What the caller keeps of one tower: enough to rebuild it where it stands."""

    tower: Tower
    game: int          #: how many games this tower index has started (1 for the first)
    moves: int = 0     #: moves made in this game
    ret: float = 0.0   #: return so far in this game
    physics_seed: int = 0
    #: Flat actions whose careful push stopped in this position (not offered again until a block comes out).
    tried: tuple[int, ...] = ()

    def action_mask(self, h_max: int) -> np.ndarray:
        """The legal moves of this position, less the careful pushes that stopped here."""
        mask = self.tower.action_mask(h_max)
        mask[list(self.tried)] = False
        return mask


@dataclass
class ShardStep:
    """One move in each of a shard's towers: rewards, dones, and each tower's state afterwards
    (the state *before* a finished game's reset is in ``ended``)."""

    rewards: list[float]
    dones: list[bool]
    states: list[TowerState]
    #: For each game that ended: (tower index, moves it stood, return, collapsed, final tower).
    ended: list[tuple[int, int, float, bool, Tower]] = field(default_factory=list)


def play_move(sim: Any, action: int, h_max: int, moves: int, game: str = "solo",
              preset: str = "local", extract: str = "teleport", careful: bool = False) -> tuple[float, bool, bool, bool]:
    """Play flat ``action`` in pybullet tower ``sim`` (the ``moves``-th move of its game) as ``extract``
    (``careful`` pushes stop when the tower answers): ``(reward, game over, fell, stopped)``. The
    physics decides the fall, the rules the rest; solo games score by the seed's reward, versus
    games by the outcome from the mover's view. A careful push that stops makes no move: reward 0,
    the position unchanged."""
    result = sim.extract(move_from_action(int(action), h_max), mode=extract, careful=careful)
    if result.abandoned and not result.collapsed:
        return 0.0, False, False, True
    after = sim.tower
    verdict = versus_outcome(after, fell=result.collapsed)
    if game == "solo":
        r = reward(after, moves, solo_outcome(after, fell=result.collapsed).goal, preset)
    else:
        r = verdict.returns[0]
    return float(r), bool(verdict.over), bool(after.collapsed or result.collapsed), False


class TowerShard:
    """Some of the trainer's pybullet towers; see the module docstring."""

    def __init__(self, ids: Sequence[int], levels: Sequence[int], h_max: int, stability: str = "zwick",
                 game: str = "solo", reward_preset: str = "local", seed: int = 0,
                 restore: Sequence[TowerState] | None = None, p_random_start: float = 0.0,
                 extract: str = "teleport", careful: bool = False) -> None:
        from jenga_viz.physics import PhysicsTower  # lazy: the module imports without pybullet

        self._cls = PhysicsTower
        self.ids = [int(i) for i in ids]
        self.levels = [int(v) for v in levels]
        self.h_max, self.stability, self.game, self.preset, self.seed = h_max, stability, game, reward_preset, seed
        self.p_random_start = float(p_random_start)
        self.extract, self.careful = extract, bool(careful)
        self.sims: list[Any] = []
        self.states: list[TowerState] = []
        try:
            for k, i in enumerate(self.ids):
                if restore is not None:
                    st = restore[k]
                    self.states.append(TowerState(st.tower, st.game, st.moves, st.ret, st.physics_seed, st.tried))
                    self.sims.append(self._cls.from_tower(st.tower, seed=st.physics_seed))
                else:
                    self._new_game(k, i, 1)
        except BaseException:
            self.close()
            raise

    def _new_game(self, k: int, i: int, game: int) -> None:
        rng = np.random.default_rng([int(self.seed), i, game, 1])
        fresh = Tower.initial(int(rng.choice(self.levels)), self.stability)
        seed = tower_seed(self.seed, i, game)
        sim, tower, moves = None, fresh, 0
        if self.p_random_start and rng.random() < self.p_random_start:
            # A random reachable position (as the rules engine's trainer draws them), built standing
            # in pybullet; the reward counts the moves that led there. The rare layout that pybullet
            # cannot hold is drawn again (then the fresh tower).
            for _ in range(3):
                start = random_start(fresh.initial_levels, rng, stability=self.stability)
                try:
                    sim = self._cls.from_tower(start.tower, seed=seed)
                except ValueError:
                    continue
                tower, moves = start.tower, start.prefix
                break
        if sim is None:
            sim, tower, moves = self._cls.from_tower(fresh, seed=seed), fresh, 0
        state = TowerState(tower, game, moves, 0.0, seed)
        if k < len(self.sims):
            self.sims[k].close()
            self.sims[k], self.states[k] = sim, state
        else:
            self.sims.append(sim)
            self.states.append(state)

    def pid(self) -> int:
        return os.getpid()

    def get_states(self) -> list[TowerState]:
        return list(self.states)

    def step(self, actions: Sequence[int], active: Sequence[bool] | None = None) -> ShardStep:
        """Play ``actions[k]`` in tower ``k`` of this shard (``active[k]`` False: leave it)."""
        n = len(self.ids)
        rewards, dones, ended = [0.0] * n, [False] * n, []
        for k in range(n):
            if active is not None and not active[k]:
                continue
            st = self.states[k]
            r, over, fell, stopped = play_move(self.sims[k], int(actions[k]), self.h_max, st.moves + 1, self.game,
                                               self.preset, self.extract, self.careful)
            if stopped:  # no move made; stuck when every legal block has stopped in this position
                st = TowerState(st.tower, st.game, st.moves, st.ret, st.physics_seed, (*st.tried, int(actions[k])))
                over = not st.action_mask(self.h_max).any()
            else:
                st = TowerState(self.sims[k].tower, st.game, st.moves + 1, st.ret + r, st.physics_seed)
            rewards[k], dones[k] = r, over
            self.states[k] = st
            if over:  # (tower, moves it stood -- a toppling move counted in st.moves does not --, ...)
                ended.append((self.ids[k], st.moves - fell, st.ret, fell, st.tower))
                self._new_game(k, self.ids[k], st.game + 1)
        return ShardStep(rewards, dones, list(self.states), ended)

    def close(self) -> None:
        for sim in self.sims:
            sim.close()
        self.sims = []


# --- where the shards live -------------------------------------------------------------------

_SHARD: TowerShard | None = None  # in a worker process: its shard


def die_with_parent(sig: int = 15) -> None:
    """Linux: this process gets signal ``sig`` (SIGTERM) when the process that started it dies, even by
    SIGKILL, so a killed trainer leaves no worker behind (elsewhere: nothing)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").prctl(1, sig)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_build(kwargs: dict[str, Any]) -> int:
    global _SHARD
    die_with_parent()
    if _SHARD is not None:
        _SHARD.close()
    _SHARD = TowerShard(**kwargs)
    return os.getpid()


def _worker_call(method: str, *args: Any) -> Any:
    assert _SHARD is not None, "the worker has no shard: _worker_build runs first"
    return getattr(_SHARD, method)(*args)


class _ProcessShard:
    """A shard in its own worker process (a one-worker ProcessPoolExecutor)."""

    def __init__(self, kwargs: dict[str, Any]) -> None:
        self.kwargs = kwargs
        self.pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork"))
        self.worker_pid = self.pool.submit(_worker_build, kwargs).result()

    def submit(self, method: str, *args: Any) -> Future:
        return self.pool.submit(_worker_call, method, *args)

    @staticmethod
    def result(future: Future) -> Any:
        return future.result()

    def close(self) -> None:
        try:
            self.pool.submit(_worker_call, "close").result(timeout=30)
        except Exception:  # a dead worker has nothing left to close
            pass
        self.pool.shutdown(wait=True, cancel_futures=True)


class _RayShard:
    """A shard as a Ray actor."""

    def __init__(self, kwargs: dict[str, Any]) -> None:
        import ray

        self._ray = ray
        self.actor = ray.remote(num_cpus=1)(TowerShard).remote(**kwargs)
        self.worker_pid = ray.get(self.actor.pid.remote())

    def submit(self, method: str, *args: Any) -> Any:
        return getattr(self.actor, method).remote(*args)

    def result(self, ref: Any) -> Any:
        return self._ray.get(ref)

    def close(self) -> None:
        try:
            self._ray.get(self.actor.close.remote(), timeout=30)
        except Exception:
            pass
        self._ray.kill(self.actor)


class _LocalShard:
    """A shard in this process (``submit`` plays at once)."""

    def __init__(self, kwargs: dict[str, Any]) -> None:
        self.shard = TowerShard(**kwargs)
        self.worker_pid = os.getpid()

    def submit(self, method: str, *args: Any) -> Any:
        return getattr(self.shard, method)(*args)

    @staticmethod
    def result(value: Any) -> Any:
        return value

    def close(self) -> None:
        self.shard.close()


def _ray_dead_errors() -> tuple[type[BaseException], ...]:
    try:
        from ray.exceptions import ActorDiedError, ActorUnavailableError, RayActorError
    except ImportError:
        return ()
    return (RayActorError, ActorDiedError, ActorUnavailableError)


class ShardPool:
    """``n`` towers split over ``workers`` shards in one of :data:`BACKENDS`; the trainer's view.

    ``states`` is every tower's :class:`TowerState`, kept here after each step so a dead
    worker's towers can be rebuilt where they stood.
    """

    def __init__(self, n: int, levels: Sequence[int], h_max: int, stability: str = "zwick", game: str = "solo",
                 reward_preset: str = "local", seed: int = 0, workers: int = 1, backend: str = "process",
                 ray_address: str | None = None, p_random_start: float = 0.0, extract: str = "teleport",
                 careful: bool = False) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        workers = min(check_workers(workers), n)
        self.n, self.backend = n, backend
        self.common = dict(levels=list(levels), h_max=h_max, stability=stability, game=game,
                           reward_preset=reward_preset, seed=seed, p_random_start=p_random_start, extract=extract,
                           careful=careful)
        self.splits = [list(map(int, part)) for part in np.array_split(np.arange(n), workers)]
        self._inflight: dict[int, dict[int, list[Any]]] = {}  # ticket -> shard -> [future, step args]
        self._next_ticket = 0
        if backend == "ray":
            import ray  # the optional extra: pip install -e ".[cluster]"

            if not ray.is_initialized():
                if ray_address in (None, "local"):
                    # "local" starts a Ray of our own: with no address Ray would join whatever
                    # RAY_ADDRESS or the machine's last `ray start` names.
                    ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)
                else:
                    check_ray_address(ray_address)
                    ray.init(address=ray_address, log_to_driver=False)
        self.shards: list[Any] = []
        try:
            for ids in self.splits:
                self.shards.append(self._make(dict(self.common, ids=ids)))
            self.states: list[TowerState] = [None] * n  # type: ignore[list-item]
            for ids, shard in zip(self.splits, self.shards):
                for i, st in zip(ids, shard.result(shard.submit("get_states"))):
                    self.states[i] = st
        except BaseException:
            self.close()
            raise

    def _make(self, kwargs: dict[str, Any]) -> Any:
        cls = {"local": _LocalShard, "process": _ProcessShard, "ray": _RayShard}[self.backend]
        return cls(kwargs)

    @property
    def pids(self) -> list[int]:
        """The worker process of each shard (this process for ``local``)."""
        return [s.worker_pid for s in self.shards]

    def _restart(self, k: int, exc: BaseException) -> None:
        FAILURES["workers_restarted"] += 1
        log.warning("rollout worker %d (pid %s) died (%s); rebuilding its %d tower(s) where they stood",
                    k, self.shards[k].worker_pid, exc, len(self.splits[k]))
        try:
            self.shards[k].close()
        except Exception:
            pass
        ids = self.splits[k]
        self.shards[k] = self._make(dict(self.common, ids=ids, restore=[self.states[i] for i in ids]))

    def submit(self, actions: np.ndarray, active: np.ndarray | None = None) -> int:
        """Start one move in every (active) tower without waiting; returns the ticket :meth:`collect` takes.

        Steps are queued per worker in the order they are submitted, so a worker starts the
        next one the moment it finishes the last (the trainer keeps two in flight). A tower
        must not be in two steps in flight at once.
        """
        args = [([int(actions[i]) for i in ids], None if active is None else [bool(active[i]) for i in ids])
                for ids in self.splits]
        ticket = self._next_ticket
        self._next_ticket += 1
        self._inflight[ticket] = {k: [self.shards[k].submit("step", *args[k]), args[k]]
                                  for k in range(len(self.shards))}
        return ticket

    def collect(self, ticket: int) -> list[tuple[list[int], ShardStep]]:
        """The results of step ``ticket`` (the oldest in flight: steps are collected in order).

        A shard whose worker died is rebuilt where its towers stood after the steps
        collected so far, and asked again for this step and every later one in flight.
        """
        if not self._inflight or ticket != next(iter(self._inflight)):
            raise ValueError(f"step {ticket} is not the oldest step in flight: collect in submission order")
        dead = _ray_dead_errors() + (BrokenProcessPool, EOFError, ConnectionError)
        pending = self._inflight[ticket]
        out: list[tuple[list[int], ShardStep]] = []
        for k in range(len(self.shards)):
            for attempt in range(RESTARTS_PER_STEP + 1):
                try:
                    res = self.shards[k].result(pending[k][0])
                    break
                except dead as exc:
                    if attempt == RESTARTS_PER_STEP:
                        del self._inflight[ticket]
                        raise RuntimeError(f"rollout worker {k} died {attempt + 1} times on one move: "
                                           f"giving up ({exc})") from exc
                    self._restart(k, exc)
                    for later in self._inflight.values():  # this step first, then the ones queued behind it
                        later[k][0] = self.shards[k].submit("step", *later[k][1])
            active = pending[k][1][1]
            for j, (i, st) in enumerate(zip(self.splits[k], res.states)):
                if active is None or active[j]:
                    self.states[i] = st
            out.append((self.splits[k], res))
        del self._inflight[ticket]
        return out

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> list[tuple[list[int], ShardStep]]:
        """One move in every (active) tower, waited for; a shard whose worker died is rebuilt and asked again."""
        return self.collect(self.submit(actions, active))

    def close(self) -> None:
        for s in self.shards:
            try:
                s.close()
            except Exception:
                pass
        self.shards = []
