"""Greedy evaluation of an agent against the solver's optimum, on the rules or on pybullet."""

from __future__ import annotations

from typing import Callable

import numpy as np

from jenga_viz.agent.api import Agent
from jenga_viz.extraction import Extraction
from jenga_viz.tower import Tower, stability_failure

__all__ = ["evaluate", "evaluate_random_starts", "play_game", "RANDOM_START_SEED"]

#: The default seed of ``eval --start random`` (the trainer validates on other seeds).
RANDOM_START_SEED = 0


def play_game(agent: Agent, levels: int, physics: str = "rules", seed: int = 0,
              stability: str = "zwick", extract: str = "teleport", careful: bool | None = None,
              checked: bool = False) -> dict:
    """One greedy game from a fresh tower.

    Returns ``moves`` (moves after which the tower still stood), ``collapsed`` and
    ``optimal`` (how many of the agent's moves kept the solver's maximum: after the move
    ``max_moves`` is exactly one less than before). On pybullet the rules pick the legal
    moves and the solver judges them on the rules state; pybullet decides whether it fell.

    On pybullet, ``extract`` is ``teleport``, ``push``, ``tap`` (a push at 2 m/s, never
    careful) or ``feel`` (a careful push, then a tap when it stops); pushes are careful unless
    ``careful=False`` (the page's default): when one stops, the agent tries its next
    choice, and a position where every legal push stops ends the game (``stuck``).
    ``checked``: the agent plays its best move that the physics preview says stands
    (:func:`jenga_viz.agent.checked.checked_move`); when none stands it tries its best push
    that would only stop (never one that topples while such a push is left), and checks again;
    when only toppling moves are left besides the pushes that stopped, the game ends ``stuck``.
    Also returned on pybullet:
    ``abandoned`` pushes, ``overruled`` first choices, ``tapped`` (feel moves whose push
    stopped, so the block was tapped out) and ``max_displacement_mm``, the largest
    displacement of a block other than the pulled one by any move.
    """
    from jenga_viz.agent.driver import PhysicsWorld, RulesWorld, World, checked as checked_policy, greedy, play_game
    from jenga_viz.solver import max_moves

    careful = Extraction.chosen(extract, extract == "push" if careful is None else bool(careful)).careful
    tower = Tower.initial(levels, stability)
    physical = None
    world: World
    if physics == "pybullet":
        from jenga_viz.agent.checked import TowerPreviews
        from jenga_viz.physics import PhysicsTower

        physical = PhysicsTower.from_tower(tower, seed=seed)
        world = PhysicsWorld(physical, extract, careful)
        policy = checked_policy(agent, TowerPreviews(physical, extract, careful)) if checked else greedy(agent)  # type: ignore[arg-type]
    elif physics != "rules":
        raise ValueError(f"physics must be 'rules' or 'pybullet', got {physics!r}")
    elif checked or extract != "teleport":
        raise ValueError("--checked and --extract push, tap or feel need --physics pybullet")
    else:
        world, policy = RulesWorld(tower), greedy(agent)
    best = [max_moves(tower), 0]  # the solver's maximum before the last move, and the optimal moves so far

    def judge(move: tuple[int, int], played, record) -> None:
        # Judged on the rules; a pybullet state the rules call toppled has no optimum.
        if played.abandoned or played.collapsed:
            return
        after = played.tower
        now = max_moves(after) if stability_failure(after.levels, stability) is None else 0
        best[1] += now == best[0] - 1
        best[0] = now

    try:
        record = play_game(world, policy, on_move=judge)
    finally:
        if physical is not None:
            physical.close()
    out = {"moves": record.moves, "collapsed": record.collapsed, "optimal": best[1]}
    if physical is not None:
        out.update(abandoned=record.abandoned, overruled=record.overruled, tapped=record.tapped, stuck=record.stuck,
                   max_displacement_mm=record.max_displacement_mm)
    return out


def _check_solo_agent(agent: Agent, levels: int) -> None:
    if agent.kind != "solo":
        raise ValueError("this is a versus agent: evaluate it with jenga-viz eval --mode versus")
    if agent.levels != levels:
        raise ValueError(f"this agent was trained for {agent.levels} levels, not {levels}: "
                         f"pass a checkpoint for {levels} levels")


def evaluate(agent: Agent, levels: int, episodes: int = 1, physics: str = "rules", seed: int = 0,
             extract: str = "teleport", careful: bool | None = None, checked: bool = False,
             on_game: Callable[[int, int, dict], None] | None = None) -> dict:
    """``{"levels", "episodes", "mean_moves", "max_moves", "min_moves", "optimum", "collapse_rate",
    "optimal_move_rate"}`` over ``episodes`` greedy games (seeds ``seed .. seed + episodes - 1`` on pybullet);
    on pybullet also ``extract``, ``checked``, ``moves_all``, ``abandoned`` (mean per game), ``overruled``, ``tapped``,
    ``stuck_rate`` and ``max_displacement_mm`` (see :func:`play_game`). ``on_game(index, seed, game)``
    is called after each game (pybullet games take minutes: the CLI prints progress with it)."""
    from jenga_viz.solver import max_moves

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a whole number >= 1, got {episodes!r}")
    _check_solo_agent(agent, levels)
    games = []
    for i in range(episodes):
        games.append(play_game(agent, levels, physics, seed + i, extract=extract, careful=careful, checked=checked))
        if on_game is not None:
            on_game(i, seed + i, games[-1])
    moves = np.array([g["moves"] for g in games])
    total = int(moves.sum())
    return {
        "levels": levels,
        "episodes": episodes,
        "mean_moves": float(moves.mean()),
        "max_moves": int(moves.max()),
        "min_moves": int(moves.min()),
        "optimum": max_moves(Tower.initial(levels)),
        "collapse_rate": float(np.mean([g["collapsed"] for g in games])),
        "optimal_move_rate": float(sum(g["optimal"] for g in games) / total) if total else 0.0,
        "physics": physics,
        **({"extract": extract, "careful": extract == "push" and careful is not False, "checked": checked,
            "seeds": [seed + i for i in range(episodes)], "moves_all": [int(m) for m in moves],
            "abandoned": float(np.mean([g["abandoned"] for g in games])),
            "overruled": float(np.mean([g["overruled"] for g in games])),
            "tapped": float(np.mean([g["tapped"] for g in games])),
            "stuck_rate": float(np.mean([g["stuck"] for g in games])),
            "max_displacement_mm": float(max(g["max_displacement_mm"] for g in games))}
           if physics == "pybullet" else {}),
    }


def evaluate_random_starts(agent: Agent, levels: int, positions: int = 500, seed: int = RANDOM_START_SEED) -> dict:
    """Greedy games from ``positions`` random reachable positions (:mod:`~jenga_viz.positions`),
    each against the solver's optimum from that position, on the rules engine.

    Returns ``{"levels", "positions", "seed", "optimal_share", "mean_shortfall", "worst_shortfall",
    "collapse_rate", "shortfalls"}``: a game's shortfall is the solver's ``max_moves`` from its
    start less the moves the agent made before the tower fell or no safe move was left.
    """
    from jenga_viz.agent.validate import RandomStarts

    _check_solo_agent(agent, levels)
    games = RandomStarts(levels, positions, seed).play(agent.net)
    short = games["shortfall"]
    return {"levels": levels, "positions": positions, "seed": seed,
            "optimal_share": float(np.mean(short == 0)), "mean_shortfall": float(short.mean()),
            "worst_shortfall": int(short.max()), "collapse_rate": float(games["collapsed"].mean()),
            "shortfalls": [int(v) for v in short]}
