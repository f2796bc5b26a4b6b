"""Greedy evaluation of an agent against the solver's optimum, on the rules or on pybullet."""

from __future__ import annotations

import numpy as np

from jenga_viz.agent.api import Agent
from jenga_viz.tower import Tower, stability_failure

__all__ = ["evaluate", "play_game"]


def play_game(agent: Agent, levels: int, physics: str = "rules", seed: int = 0,
              stability: str = "zwick") -> dict:
    """One greedy game from a fresh tower.

    Returns ``moves`` (moves after which the tower still stood), ``collapsed`` and
    ``optimal`` (how many of the agent's moves kept the solver's maximum: after the move
    ``max_moves`` is exactly one less than before). On pybullet the rules pick the legal
    moves and the solver judges them on the rules state; pybullet decides whether it fell.
    """
    from jenga_viz.solver import max_moves

    tower = Tower.initial(levels, stability)
    physical = None
    if physics == "pybullet":
        from jenga_viz.physics import PhysicsTower

        physical = PhysicsTower.from_tower(tower, seed=seed)
    elif physics != "rules":
        raise ValueError(f"physics must be 'rules' or 'pybullet', got {physics!r}")
    moves = optimal = 0
    collapsed = False
    try:
        best = max_moves(tower)
        while tower.has_safe_move():
            move = agent.best_move(tower)
            if physical is None:
                after = tower.play(move)
                fell = after.collapsed
            else:
                fell = physical.extract(move).collapsed
                after = physical.tower
                fell = fell or after.collapsed
            if fell:
                collapsed = True
                break
            moves += 1
            # Judged on the rules; a pybullet state the rules call toppled has no optimum.
            now = max_moves(after) if stability_failure(after.levels, stability) is None else 0
            optimal += now == best - 1
            tower, best = after, now
    finally:
        if physical is not None:
            physical.close()
    return {"moves": moves, "collapsed": collapsed, "optimal": optimal}


def evaluate(agent: Agent, levels: int, episodes: int = 1, physics: str = "rules", seed: int = 0) -> dict:
    """``{"levels", "episodes", "mean_moves", "max_moves", "min_moves", "optimum", "collapse_rate",
    "optimal_move_rate"}`` over ``episodes`` greedy games (seeds ``seed .. seed + episodes - 1`` on pybullet)."""
    from jenga_viz.solver import max_moves

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a whole number >= 1, got {episodes!r}")
    if agent.kind != "solo":
        raise ValueError("this is a versus agent: evaluate it with jenga-viz eval --mode versus")
    if agent.levels != levels:
        raise ValueError(f"this agent was trained for {agent.levels} levels, not {levels}: "
                         f"pass a checkpoint for {levels} levels")
    games = [play_game(agent, levels, physics, seed + i) for i in range(episodes)]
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
    }
