"""The seed's baseline: tabular SARSA with the TD update (Appendix I).

``Q[s, a] += alpha * (r + gamma * Q[s', a'] - Q[s, a])`` with ``a'`` drawn from the same
epsilon-greedy policy (on-policy). The table holds one entry per visited state-action
pair, keyed by the tower's level patterns, which is the seed's scaling problem: the
number of states it must store grows exponentially with the height.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from jenga_viz.tower import Move, Tower, reward, solo_outcome

__all__ = ["SarsaAgent", "SarsaResult", "train_sarsa", "reachable_states"]


@dataclass
class SarsaResult:
    levels: int
    episodes: int
    states: int
    state_actions: int
    greedy_moves: int
    optimum: int
    seconds: float
    reachable: int | None

    def to_json(self) -> dict:
        return dict(self.__dict__)


class SarsaAgent:
    """A Q-table over (tower levels, move), epsilon-greedy over legal moves."""

    def __init__(self, alpha: float = 0.1, gamma: float = 0.99, epsilon: float = 0.1, seed: int = 0) -> None:
        self.alpha, self.gamma, self.epsilon = alpha, gamma, epsilon
        self.q: dict[tuple[int, ...], dict[Move, float]] = {}
        self.rng = np.random.default_rng(seed)

    def _row(self, tower: Tower) -> dict[Move, float]:
        row = self.q.get(tower.levels)
        if row is None:
            row = self.q[tower.levels] = {m: 0.0 for m in tower.legal_moves()}
        return row

    def greedy(self, tower: Tower) -> Move:
        row = self._row(tower)
        best = max(row.values())
        # ties broken by the first move listed (deterministic greedy play)
        return next(m for m, v in row.items() if v == best)

    def act(self, tower: Tower) -> Move:
        row = self._row(tower)
        if self.rng.random() < self.epsilon:
            moves = list(row)
            return moves[self.rng.integers(len(moves))]
        return self.greedy(tower)

    def episode(self, levels: int, preset: str = "local") -> int:
        """One training game with SARSA updates; returns the moves it lasted."""
        s = Tower.initial(levels)
        a = self.act(s)
        t = 0
        while True:
            s2 = s.play(a)
            t += 1
            end = solo_outcome(s2)
            r = reward(s2, t, end.goal, preset)
            row = self._row(s)
            if end.over:
                row[a] += self.alpha * (r - row[a])
                return t - s2.collapsed
            a2 = self.act(s2)
            row[a] += self.alpha * (r + self.gamma * self._row(s2)[a2] - row[a])
            s, a = s2, a2

    def play(self, levels: int) -> int:
        """Greedy moves from a fresh tower (the table grows for states it has not seen)."""
        from jenga_viz.agent.driver import Choice, RulesWorld, play_game

        return play_game(RulesWorld(Tower.initial(levels)), lambda tower, _tried: Choice(self.greedy(tower))).moves

    @property
    def state_actions(self) -> int:
        return sum(len(r) for r in self.q.values())


def reachable_states(levels: int, cap: int = 200_000) -> int | None:
    """Distinct standing positions reachable from a fresh tower (None if more than ``cap``)."""
    start = Tower.initial(levels)
    seen = {start.levels}
    todo = deque([start])
    while todo:
        t = todo.popleft()
        for m in t.safe_moves():
            nxt = t.play(m).levels
            if nxt not in seen:
                seen.add(nxt)
                if len(seen) > cap:
                    return None
                todo.append(Tower(nxt, t.stability))
    return len(seen)


def train_sarsa(levels: int, episodes: int = 250, seed: int = 0, alpha: float = 0.1, gamma: float = 0.99,
                epsilon: float = 0.1, count_reachable: bool = True) -> SarsaResult:
    """Train tabular SARSA for ``episodes`` games and report what it had to store."""
    from jenga_viz.solver import max_moves

    agent = SarsaAgent(alpha, gamma, epsilon, seed)
    start = time.perf_counter()
    for _ in range(episodes):
        agent.episode(levels)
    seconds = time.perf_counter() - start
    states, pairs = len(agent.q), agent.state_actions
    greedy = agent.play(levels)
    return SarsaResult(levels, episodes, states, pairs, greedy, max_moves(Tower.initial(levels)), seconds,
                       reachable_states(levels) if count_reachable else None)
