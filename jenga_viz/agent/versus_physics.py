"""The versus agent on pybullet: games whose outcome the physics decides.

Each move is chosen on the rules position the physics keeps in step
(:attr:`PhysicsTower.tower`) and played in pybullet (teleport extraction); the mover
loses when pybullet says the tower fell, and a player left with no legal move loses.
Whether a move *should* topple is never asked of the rules here, so where the solver's
verdict and the physics differ, the physics wins. The agent itself was trained on the
rules engine only.

``python -m jenga_viz.agent.versus_physics --levels 6 10 14 18 --games 4`` prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from jenga_viz.agent.versus import VersusAgent, _opponent_moves, _start_position
from jenga_viz.tower import Tower


def play_physics_game(agent: VersusAgent, start: Tower, opponent: str, agent_first: bool,
                      rng: np.random.Generator, seed: int = 0) -> dict:
    """One game on pybullet; returns ``{"agent_won", "moves", "physics_vs_rules",
    "physics_fell_rules_stood"}``: moves on which pybullet and the rules disagreed about
    toppling, and of those the ones where pybullet fell and the rules would have stood."""
    from jenga_viz.physics import PhysicsTower

    phys = PhysicsTower.from_tower(start, seed=seed, variation=True)
    try:
        agent_to_move = agent_first
        moves = disagreements = fell_only_in_physics = 0
        while True:
            tower = phys.tower
            if not tower.legal_moves():
                return {"agent_won": not agent_to_move, "moves": moves, "physics_vs_rules": disagreements,
                        "physics_fell_rules_stood": fell_only_in_physics}
            if agent_to_move:
                move = agent.best_move(tower)
            else:
                move = _opponent_moves(opponent, [tower], rng, agent)[0]
            res = phys.extract(move, mode="teleport")
            moves += 1
            disagreements += res.collapsed != res.rules_collapsed
            fell_only_in_physics += res.collapsed and not res.rules_collapsed
            if res.collapsed:
                return {"agent_won": not agent_to_move, "moves": moves, "physics_vs_rules": disagreements,
                        "physics_fell_rules_stood": fell_only_in_physics}
            agent_to_move = not agent_to_move
    finally:
        phys.close()


def evaluate_versus_physics(levels, opponent: str = "random", games: int = 4, seed: int = 0,
                            agent: VersusAgent | None = None) -> dict:
    """Games per height on pybullet against ``opponent`` ("random": fresh tower, first player
    alternating; "solver": from rules positions the solver calls winning for the agent)."""
    agent = agent or VersusAgent.load()
    rng = np.random.default_rng(seed)
    start_kind = "winning" if opponent == "solver" else "initial"
    per: dict[str, dict] = {}
    t0 = time.perf_counter()
    for n in levels:
        row = {"games": 0, "wins": 0, "moves": 0, "physics_vs_rules": 0, "physics_fell_rules_stood": 0}
        for g in range(games):
            for _ in range(20):
                start = _start_position(n, start_kind, rng)
                try:
                    out = play_physics_game(agent, start, opponent,
                                            agent_first=start_kind == "winning" or g % 2 == 0,
                                            rng=rng, seed=seed + g)
                    break
                except ValueError as exc:  # a random start position that cannot stand in pybullet
                    if "does not stand" not in str(exc):
                        raise
                    row["unstable_starts_redrawn"] = row.get("unstable_starts_redrawn", 0) + 1
            else:
                raise RuntimeError(f"no start position at {n} levels stood in pybullet")
            row["games"] += 1
            row["wins"] += out["agent_won"]
            row["moves"] += out["moves"]
            row["physics_vs_rules"] += out["physics_vs_rules"]
            row["physics_fell_rules_stood"] += out["physics_fell_rules_stood"]
        per[str(n)] = row
    return {"opponent": opponent, "start": start_kind, "per_height": per,
            "games": sum(r["games"] for r in per.values()), "wins": sum(r["wins"] for r in per.values()),
            "wall_seconds": round(time.perf_counter() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--levels", type=int, nargs="+", default=[6, 10, 14, 18])
    p.add_argument("--games", type=int, default=4)
    p.add_argument("--opponents", nargs="+", default=["random", "solver"])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    agent = VersusAgent.load()
    out = [evaluate_versus_physics(args.levels, o, args.games, args.seed, agent) for o in args.opponents]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
