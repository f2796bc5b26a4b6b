"""Experience for the trainer: the games played in banks, the seats, and the n-step backups.

:class:`Collector` plays a :class:`~jenga_viz.agent.play.Games` in its banks (the rules engine:
one bank, every game in every step; pybullet with four or more towers: two banks, one bank's
moves in flight while the learner learns from the other's) and yields what each bank's step
brought back (:class:`Collected`): the backed-up transitions, the games that ended, and the
moves made. The next step of a bank is chosen, with the network as it is then, only when the
trainer asks for the next :class:`Collected`, so the network that chooses a bank's moves is fixed
by the order of the loop, never by timing: a run is the same with one worker or many.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np
import torch

from jenga_viz.agent.config import TrainConfig
from jenga_viz.agent.play import Games, Seats, banks_of
from jenga_viz.agent.replay import NStepBackups, Transitions

__all__ = ["Collected", "Collector"]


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


@dataclass
class Collected:
    """What one bank's step brought back."""

    moves: int                          #: moves made
    transitions: Transitions | None     #: backups that completed (for the replay buffer)
    finished: list[tuple[int, int, float, bool]]  #: (game, moves it stood, return, collapsed) of ended games
    eps: float                          #: the exploration rate its moves were chosen with


class Collector:
    """Plays ``games`` for a trainer of ``cfg`` (see the module docstring).

    ``seats[0]`` holds the first bank's seats (versus: its win rates are the ones logged).
    """

    def __init__(self, games: Games, cfg: TrainConfig, net: torch.nn.Module, rng: np.random.Generator) -> None:
        self.games, self.cfg, self.net = games, cfg, net
        self.banks = banks_of(games)
        # Each bank has its own seats and n-step backups, in the bank's own indices.
        self.seats = [Seats(bank.n, cfg.mode == "versus", rng, cfg.p_self, cfg.p_random, cfg.pool_size,
                            cfg.snapshot_explore) for bank in self.banks]
        self.backups = [NStepBackups(bank.n, cfg.n_step, cfg.gamma, games.h_max,
                                     sign=-1.0 if cfg.mode == "versus" else 1.0) for bank in self.banks]
        self.snapshot()

    def snapshot(self) -> None:
        """Add the network as it is now to every bank's opponent pool (versus)."""
        for seats in self.seats:
            seats.snapshot(self.net)

    def collect(self, moves_left: Callable[[], int], epsilon: Callable[[], float]) -> Iterator[Collected]:
        """Yield each bank's step as it comes back, in turn. After each yield, that bank's next step is
        chosen and started if ``moves_left()`` (asked then) allows any; the generator ends when nothing
        is left in flight. Closing it early drops the steps still in flight."""
        in_flight: list[_InFlight | None] = [None] * len(self.banks)
        b = 0
        while True:
            fl = in_flight[b]
            if fl is not None:
                in_flight[b] = None
                yield self._take(b, fl)
            left = moves_left() - sum(f.count for f in in_flight if f is not None)
            if left > 0:
                in_flight[b] = self._start(b, epsilon(), left)
            elif all(f is None for f in in_flight):
                return
            b = (b + 1) % len(self.banks)

    def _start(self, b: int, eps: float, left: int) -> _InFlight:
        bank, seats = self.banks[b], self.seats[b]
        obs, masks = bank.observe()
        learner_moved = seats.learner_moves(bank.moves)
        actions, on_policy = seats.act(self.net, obs, masks, bank.random_actions(), bank.moves, eps)
        count = min(bank.n, left)  # the last moves of the run: only as many games move as moves are left
        ticket = bank.submit(actions, None if count == bank.n else np.arange(bank.n) < count)
        return _InFlight(ticket, obs, masks, actions, on_policy, learner_moved, eps, count)

    def _take(self, b: int, fl: _InFlight) -> Collected:
        bank, seats, cfg = self.banks[b], self.seats[b], self.cfg
        res = bank.collect(fl.ticket)
        out = None
        if fl.count == bank.n:  # a partial last step is played but not backed up
            out = self.backups[b].push(fl.obs, fl.masks, fl.actions, res.rewards * cfg.reward_scale,
                                       res.next_patterns, res.next_masks, res.dones,
                                       fl.on_policy if cfg.nstep_cut else None)
        seats.record(res.finished, res.rewards, fl.learner_moved)
        if res.finished:
            seats.new_games(np.array([f[0] for f in res.finished]))
        return Collected(fl.count, out, res.finished, fl.eps)

    def close(self) -> None:
        self.games.close()
