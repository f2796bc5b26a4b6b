"""The versus agent's figures, per starting height: the table in ``docs/versus.md``.

``python -m jenga_viz.agent.versus_report [--checkpoint PATH] [--games K] [--positions P] [--json]``
prints, for every height 6..18, from :mod:`jenga_viz.agent.versus`'s evaluator:

* value kept on random positions: among positions met in games of random legal moves
  that the solver calls winning for the mover, the share where the agent's move keeps
  the win; the same over games of random *safe* moves, which run to the end;
* games won against the random player (fresh tower, first player alternating), and the
  value kept over the positions it faced winning in those games;
* games won against the solver (perfect play) from random positions the solver calls
  winning for the agent, who moves first;
* games won against the solver from the fresh tower (first player alternating): by
  Zwick's result only the side the theory favours can win these.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from jenga_viz.agent.versus import (
    DEFAULT_LEVELS,
    VersusAgent,
    evaluate_versus,
    value_kept_on_random_positions,
)


def versus_table(checkpoint: str | None = None, games: int = 40, positions: int = 100,
                 levels=DEFAULT_LEVELS, seed: int = 0) -> dict:
    """Per-height figures plus totals (see the module docstring)."""
    agent = VersusAgent.load(checkpoint)
    rows = []
    t0 = time.perf_counter()
    for n in levels:
        kept = value_kept_on_random_positions(n, positions, agent=agent, seed=seed)
        late = value_kept_on_random_positions(n, positions, agent=agent, seed=seed, safe_only=True)
        rand = evaluate_versus(n, "random", games, agent=agent, seed=seed)
        solv = evaluate_versus(n, "solver", games, agent=agent, seed=seed)
        fresh = evaluate_versus(n, "solver", games, agent=agent, seed=seed, start="initial")
        rows.append({
            "levels": n,
            "random_positions": kept["positions"],
            "random_positions_kept": kept["per_height"][str(n)]["kept"],
            "safe_game_positions": late["positions"],
            "safe_game_positions_kept": late["per_height"][str(n)]["kept"],
            "vs_random_wins": rand["wins"], "vs_random_games": rand["games"],
            "vs_random_value_kept": rand["value_kept_rate"], "vs_random_value_positions": rand["value_positions"],
            "vs_solver_wins": solv["wins"], "vs_solver_games": solv["games"],
            "vs_solver_value_kept": solv["value_kept_rate"], "vs_solver_value_positions": solv["value_positions"],
            "fresh_vs_solver_wins": fresh["wins"], "fresh_vs_solver_games": fresh["games"],
        })
    def total(key: str) -> int:
        return sum(r[key] for r in rows)
    return {
        "checkpoint": str(checkpoint or "shipped"),
        "step": agent.metadata.get("step"),
        "rows": rows,
        "value_kept_rate_random_positions": total("random_positions_kept") / max(1, total("random_positions")),
        "value_kept_rate_safe_games": total("safe_game_positions_kept") / max(1, total("safe_game_positions")),
        "vs_random_win_rate": total("vs_random_wins") / max(1, total("vs_random_games")),
        "vs_solver_win_rate_from_winning": total("vs_solver_wins") / max(1, total("vs_solver_games")),
        "wall_seconds": round(time.perf_counter() - t0, 1),
    }


def to_markdown(table: dict) -> str:
    """The table as markdown."""
    lines = [
        "| levels | value kept, random positions | value kept, random safe games | vs random: won | "
        "value kept vs random | vs solver from winning positions: won | fresh tower vs solver: won |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in table["rows"]:
        vk = r["vs_random_value_kept"]
        lines.append(
            f"| {r['levels']} | {r['random_positions_kept']}/{r['random_positions']} | "
            f"{r['safe_game_positions_kept']}/{r['safe_game_positions']} | "
            f"{r['vs_random_wins']}/{r['vs_random_games']} | "
            f"{'n/a' if vk is None else f'{vk:.1%}'} ({r['vs_random_value_positions']}) | "
            f"{r['vs_solver_wins']}/{r['vs_solver_games']} | "
            f"{r['fresh_vs_solver_wins']}/{r['fresh_vs_solver_games']} |")
    lines.append(
        f"| **all** | **{table['value_kept_rate_random_positions']:.2%}** | "
        f"**{table['value_kept_rate_safe_games']:.2%}** | "
        f"**{table['vs_random_win_rate']:.2%}** | | **{table['vs_solver_win_rate_from_winning']:.2%}** | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--games", type=int, default=40)
    p.add_argument("--positions", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    table = versus_table(args.checkpoint, args.games, args.positions, seed=args.seed)
    print(json.dumps(table, indent=2) if args.json else to_markdown(table))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
