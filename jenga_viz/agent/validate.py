"""How a trainer scores its network while it learns (the score a checkpoint records).

* :class:`GreedyGame` (solo): one greedy game on the rules engine from a fresh tower;
  the score is the moves it made before the tower fell or no safe move was left, out
  of the solver's optimum.
* :class:`PhysicsGreedyGames` (solo, trained on pybullet): greedy games on pybullet
  towers built with fixed validation seeds (:data:`VALIDATION_SEEDS`, apart from the
  training towers' seeds and the seeds ``eval`` examples use); the score is the mean of
  the moves they made before the tower fell or no safe move was left. A pybullet-trained
  checkpoint is judged in the world it trained on.
* :class:`ValueKept` (versus): a fixed set of positions from random games at every
  height that the solver calls winning for the player to move; the score is the share
  where the network's greedy move keeps the win. The solver only scores; it never
  provides a training label.

Both take the network as it is (``validate(net) -> dict``, with ``"score"``) and know
their ``optimum`` (the best score there is), so a trainer can stop at it.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol, Sequence

import numpy as np
import torch

from jenga_viz.agent.encoding import towers_to_arrays
from jenga_viz.agent.play import q_values, seed_rewards
from jenga_viz.agent.targets import greedy_actions
from jenga_viz.batched import BatchedTowers
from jenga_viz.tower import Move, Tower, move_from_action, reward

__all__ = ["Validator", "GreedyGame", "RandomStarts", "RANDOM_VALIDATION_SEED", "PhysicsGreedyGames", "ValueKept", "greedy_games", "play_greedy", "play_greedy_pybullet",
           "validation_positions", "VALIDATION_SEEDS"]

#: The physics seeds of pybullet validation games (training towers use seeds from 1,000,000 up).
VALIDATION_SEEDS: tuple[int, ...] = (500_000, 500_001)


class Validator(Protocol):
    """Scores a network; ``optimum`` is the best score there is (None: unknown)."""

    optimum: float | None
    #: One line: what the score measures (stored in the checkpoint).
    description: str
    #: The metrics log's name for the score.
    metric: str
    #: The world the games are played in (``rules`` or ``pybullet``).
    world: str

    def validate(self, net: torch.nn.Module) -> dict[str, Any]: ...


@torch.no_grad()
def greedy_games(net: torch.nn.Module, starts: Sequence[Tower], reward_preset: str = "local") -> dict[str, np.ndarray]:
    """Greedy games on the rules engine from every position of ``starts`` at once (one batch).

    Returns arrays, one entry per start: ``moves`` (moves after which the tower still stood),
    ``collapsed`` and ``return`` (the seed's reward, its ``moves`` term counted from the start).
    A game ends where the rules say: the tower fell, or no safe move is left.
    """
    if not starts:
        raise ValueError("greedy_games needs at least one starting position")
    towers = BatchedTowers(len(starts), max(t.initial_levels for t in starts), starts[0].stability,
                           h_max=net.cfg.h_max)  # type: ignore[attr-defined]
    for i, t in enumerate(starts):
        towers.set_tower(i, t)
    n = len(starts)
    total = np.zeros(n)
    live = ~towers.collapsed & towers.has_safe_move()
    fell = np.zeros(n, dtype=bool)
    while live.any():
        masks = towers.action_masks()
        a = greedy_actions(q_values(net, towers.patterns, masks), masks)
        res = towers.step(np.where(live, a, 0), live)
        total += np.where(live, seed_rewards(towers.patterns, towers.moves, res.collapsed, res.goal, reward_preset), 0)
        fell |= res.collapsed & live
        live &= ~(res.collapsed | res.goal)
    return {"moves": towers.moves - fell, "collapsed": fell, "return": total}


def play_greedy(net: torch.nn.Module, levels: int, stability: str = "zwick",
                reward_preset: str = "local") -> dict[str, Any]:
    """One greedy game on the rules engine from a fresh tower: moves (that left it standing), return, collapsed."""
    g = greedy_games(net, [Tower.initial(levels, stability)], reward_preset)
    return {"moves": int(g["moves"][0]), "return": float(g["return"][0]), "collapsed": bool(g["collapsed"][0])}


#: The seed of the random positions a trainer validates on (``eval --start random`` defaults to 0).
RANDOM_VALIDATION_SEED = 700_001


class RandomStarts:
    """Greedy games on the rules engine from a fixed set of random reachable positions, each
    against the solver's optimum from there: how well a network knows the game off the fresh
    tower's line (:mod:`~jenga_viz.positions`)."""

    def __init__(self, levels: int, count: int, seed: int = RANDOM_VALIDATION_SEED, stability: str = "zwick",
                 reward_preset: str = "local") -> None:
        from jenga_viz.positions import random_starts
        from jenga_viz.solver import max_moves

        self.levels, self.count, self.seed, self.reward_preset = levels, count, seed, reward_preset
        self.towers = [s.tower for s in random_starts(levels, count, seed, stability)]
        self.optimum = np.array([max_moves(t) for t in self.towers]) if stability == "zwick" else None

    def play(self, net: torch.nn.Module) -> dict[str, np.ndarray]:
        """Every position's greedy game: ``shortfall`` (the solver's optimum from the start less
        the moves made; zwick only) and ``collapsed``, arrays in the order of :attr:`towers`."""
        if self.optimum is None:
            raise ValueError("the solver judges zwick towers only")
        games = greedy_games(net, self.towers, self.reward_preset)
        return {"shortfall": self.optimum - games["moves"], "collapsed": games["collapsed"]}

    def measure(self, net: torch.nn.Module) -> dict[str, float]:
        """``random_optimal_share`` (games that made the optimum from their start) and
        ``random_mean_shortfall`` (moves short of it, on average)."""
        if self.optimum is None:
            return {}
        short = self.play(net)["shortfall"]
        return {"random_optimal_share": float(np.mean(short == 0)), "random_mean_shortfall": float(short.mean())}


def _eval_mode(net: torch.nn.Module, play: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """``play()`` with ``net`` in eval mode, its training mode restored after."""
    was_training = net.training
    net.eval()
    try:
        return play()
    finally:
        net.train(was_training)


class GreedyGame:
    """Solo: one greedy game from a fresh tower; score = moves made (the optimum: the solver's).

    ``random_positions``: also play from that many random reachable positions
    (:class:`RandomStarts`) and report the share where the network made the optimum; a
    trainer ranks checkpoints by the score, then by that share.
    """

    metric = "eval/greedy_moves"
    world = "rules"

    def __init__(self, levels: int, stability: str = "zwick", reward_preset: str = "local",
                 random_positions: int = 0) -> None:
        from jenga_viz.solver import max_moves

        self.levels, self.stability, self.reward_preset = levels, stability, reward_preset
        self.optimum = max_moves(Tower.initial(levels, stability)) if stability == "zwick" else None
        self.random = RandomStarts(levels, random_positions, stability=stability,
                                   reward_preset=reward_preset) if random_positions else None
        self.description = f"moves of one greedy game from a fresh {levels}-level tower on the rules engine"
        if self.random is not None:
            self.description += f", and the share of {random_positions} random positions played to the optimum"

    def validate(self, net: torch.nn.Module) -> dict[str, Any]:
        def play() -> dict[str, Any]:
            game = play_greedy(net, self.levels, self.stability, self.reward_preset)
            return {"score": game["moves"], "eval/greedy_moves": game["moves"], "eval/greedy_return": game["return"],
                    **game, **_random_measures(self.random, net)}
        return _eval_mode(net, play)


def _random_measures(random: RandomStarts | None, net: torch.nn.Module) -> dict[str, float]:
    """The random-start measures under both their names (the checkpoint's and the metrics log's)."""
    if random is None:
        return {}
    got = random.measure(net)
    return {**got, **{f"eval/{k}": v for k, v in got.items()}}


@torch.no_grad()
def play_greedy_pybullet(net: torch.nn.Module, levels: int, seed: int, stability: str = "zwick",
                         reward_preset: str = "local", extract: str = "teleport", careful: bool = False) -> dict[str, Any]:
    """One greedy game on a fresh pybullet tower (physics seed ``seed``, moves as ``extract``; a careful
    push that stops is not tried again in that position): moves (that left it standing), the seed's
    return, collapsed, and the careful pushes that stopped."""
    from jenga_viz.agent.api import Agent
    from jenga_viz.agent.driver import PhysicsWorld, greedy, play_game
    from jenga_viz.physics import PhysicsTower

    sim = PhysicsTower.from_tower(Tower.initial(levels, stability), seed=seed)
    total = [0.0]

    def score(move: Move, played: Any, record: Any) -> None:
        if played.abandoned:
            return
        done = played.collapsed or not played.tower.has_safe_move()
        total[0] += reward(played.tower, len(record.history), done and not played.collapsed, reward_preset)

    try:
        record = play_game(PhysicsWorld(sim, extract, careful), greedy(Agent(net, {"kind": "solo"})),  # type: ignore[arg-type]
                           on_move=score)
    finally:
        sim.close()
    return {"moves": record.moves, "return": total[0], "collapsed": record.collapsed, "abandoned": record.abandoned}


class PhysicsGreedyGames:
    """Solo on pybullet: greedy games from fresh towers with fixed physics seeds; score = mean moves made."""

    metric = "eval/greedy_moves"
    world = "pybullet"

    def __init__(self, levels: int, seeds: Sequence[int] = VALIDATION_SEEDS, stability: str = "zwick",
                 reward_preset: str = "local", random_positions: int = 0, extract: str = "teleport",
                 careful: bool = False) -> None:
        from jenga_viz.solver import max_moves

        if not seeds:
            raise ValueError("pybullet validation needs at least one seed")
        self.levels, self.stability, self.reward_preset = levels, stability, reward_preset
        self.seeds = [int(s) for s in seeds]
        self.extract, self.careful = extract, careful
        self.optimum = max_moves(Tower.initial(levels, stability)) if stability == "zwick" else None
        how = f"{'careful ' if careful else ''}{extract}"
        self.description = (f"mean moves of {len(self.seeds)} greedy games from fresh {levels}-level pybullet "
                            f"towers ({how}, physics seeds {', '.join(map(str, self.seeds))})")
        # Off the fresh tower's line the rules engine judges (a pybullet game per position would cost minutes).
        self.random = RandomStarts(levels, random_positions, stability=stability,
                                   reward_preset=reward_preset) if random_positions else None
        if self.random is not None:
            self.description += f", and the share of {random_positions} random positions played to the optimum (rules)"

    def validate(self, net: torch.nn.Module) -> dict[str, Any]:
        def play() -> dict[str, Any]:
            games = [play_greedy_pybullet(net, self.levels, s, self.stability, self.reward_preset, self.extract,
                                          self.careful) for s in self.seeds]
            moves = float(np.mean([g["moves"] for g in games]))
            ret = float(np.mean([g["return"] for g in games]))
            return {"score": moves, "eval/greedy_moves": moves, "eval/greedy_return": ret, "moves": moves,
                    "return": ret, "min_moves": min(g["moves"] for g in games),
                    "collapsed": float(np.mean([g["collapsed"] for g in games])),
                    "abandoned": float(np.mean([g["abandoned"] for g in games])), **_random_measures(self.random, net)}
        return _eval_mode(net, play)


def _random_game_positions(levels: int, rng: np.random.Generator, count: int,
                           safe_only: bool = False) -> list[Tower]:
    """Positions (standing, a safe move left) met in games of uniformly random legal moves
    (``safe_only``: random safe moves, so games run to the end and late positions are met too)."""
    out: list[Tower] = []
    while len(out) < count:
        t = Tower.initial(levels)
        game: list[Tower] = []
        while not t.is_terminal():
            game.append(t)
            moves = t.safe_moves() if safe_only else t.legal_moves()
            t = t.play(moves[rng.integers(len(moves))])
        # Spread over the game rather than only its early plies.
        take = rng.permutation(len(game))[: max(1, len(game) // 4)]
        out.extend(game[i] for i in sorted(take))
    return out[:count]


def validation_positions(levels: Sequence[int], per_height: int, seed: int,
                         safe_only: bool = False) -> tuple[list[Tower], list[set[Move]]]:
    """Winning positions (for the player to move) from random games at every height, with their
    winning moves (solver)."""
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


class ValueKept:
    """Versus: the share of fixed winning positions where the greedy move keeps the win (optimum 1)."""

    metric = "eval/value_kept"
    world = "rules"
    optimum = 1.0

    def __init__(self, levels: Sequence[int], per_height: int = 30, seed: int = 12345) -> None:
        self.levels = list(levels)
        self.towers, self.winning = validation_positions(self.levels, per_height, seed)
        self.description = (f"value kept on {per_height} winning positions per height {self.levels[0]}-"
                            f"{self.levels[-1]} from random games (solver verdicts)")

    @torch.no_grad()
    def validate(self, net: torch.nn.Module) -> dict[str, Any]:
        if not self.towers:
            return {"score": float("nan"), "eval/value_kept": float("nan")}
        h = net.cfg.h_max  # type: ignore[attr-defined]
        patterns, masks = towers_to_arrays(self.towers, h)
        was_training = net.training
        net.eval()
        try:
            best = greedy_actions(q_values(net, patterns, masks), masks)
        finally:
            net.train(was_training)
        kept = float(np.mean([move_from_action(int(a), h) in w for a, w in zip(best, self.winning)]))
        return {"score": kept, "eval/value_kept": kept, "positions": len(self.towers)}
