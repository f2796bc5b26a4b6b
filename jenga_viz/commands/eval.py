"""``jenga-viz eval``: play an agent greedily and compare it with the solver's optimum.

Without ``--checkpoint`` the shipped checkpoint for the height is used. ``--levels`` takes
one height, or a list/range (``3-18``) to evaluate each shipped agent in turn.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mode", choices=("single", "versus"), default="single",
                        help="single-player agent vs the optimum (default) or the two-player agent vs an opponent")
    parser.add_argument("--opponent", choices=("random", "random_safe", "solver", "dqn"), default="random",
                        help="versus: the opponent (solver games start from positions it calls winning for the agent)")
    parser.add_argument("--games", type=int, default=100, help="versus: games to play")
    parser.add_argument("--levels", required=True, help="tower height, or a range such as 3-18 (shipped agents)")
    parser.add_argument("--checkpoint", type=Path, default=None, help="checkpoint (default: the shipped one)")
    parser.add_argument("--physics", choices=("rules", "pybullet"), default="rules")
    parser.add_argument("--episodes", type=int, default=1,
                        help="games to play (greedy play on the rules is deterministic; pybullet varies by seed)")
    parser.add_argument("--seed", type=int, default=0, help="first pybullet seed")
    parser.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    if getattr(args, "mode", "single") == "versus":
        from jenga_viz.agent.versus_cli import run_eval
        return run_eval(args)
    from jenga_viz.agent.api import Agent, default_checkpoint
    from jenga_viz.agent.evaluate import evaluate
    from jenga_viz.commands.solve import parse_levels

    heights = parse_levels(args.levels)
    if args.checkpoint is not None and len(heights) > 1:
        raise ValueError("--checkpoint names one agent: give a single --levels with it")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    results = []
    for levels in heights:
        path = args.checkpoint or default_checkpoint(levels)
        agent = Agent.load(path, levels=levels)
        res = evaluate(agent, levels, episodes=args.episodes, physics=args.physics, seed=args.seed)
        res["checkpoint"] = str(path)
        results.append(res)
        if not args.json:
            print(f"{levels:2d} levels: mean {res['mean_moves']:.1f}, max {res['max_moves']}, min {res['min_moves']} "
                  f"moves (optimum {res['optimum']}); collapse rate {res['collapse_rate']:.2f}; "
                  f"optimal moves {100 * res['optimal_move_rate']:.1f}% [{args.physics}, {args.episodes} games]")
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results))
    return 0
