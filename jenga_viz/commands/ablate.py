"""``jenga-viz ablate``: the seed's Table 1 (Dir/Heu x heights x seeds) beside the paper's
numbers, Figures 6/7 as PNG plots, and (``--sarsa``) the tabular SARSA baseline's table sizes.

Outputs go to ``--out`` (default ``docs/``): ``ablation-<preset>.md`` (the table),
``ablation-<preset>.json`` (every run), ``ablation-<preset>-<N>-levels.png`` and, with
``--sarsa``, ``sarsa-<games>.md``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--levels", type=int, nargs="+", default=[5, 10], help="heights (default 5 10)")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per setting (default 3)")
    parser.add_argument("--episodes", type=int, default=250, help="training games per run (the seed: ~250)")
    parser.add_argument("--eval-every", type=int, default=10, help="greedy validation game every N games")
    parser.add_argument("--preset", choices=("seed", "fc", "tuned"), default="seed",
                        help="seed: the paper's algorithm (default); fc: the first shipped agents' (the seed's fully "
                             "connected head, dueling and a per-level head); tuned: today's shipped agents'")
    parser.add_argument("--out", type=Path, default=Path("docs"), help="folder for the table and plots")
    parser.add_argument("--sarsa", action="store_true", help="also run the tabular SARSA baseline")
    parser.add_argument("--sarsa-levels", type=int, nargs="+", default=[3, 4, 5, 6, 8, 10])
    parser.add_argument("--sarsa-episodes", type=int, default=250)
    parser.add_argument("--no-dqn", action="store_true", help="skip the DQN ablation (SARSA only)")
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


def _sarsa(args: argparse.Namespace) -> tuple[str, list[dict]]:
    from jenga_viz.agent.sarsa import train_sarsa

    rows = []
    lines = ["| Levels | Games | States stored | State-action pairs stored | Reachable standing states | "
             "Greedy moves | Optimum |", "|---|---|---|---|---|---|---|"]
    for n in args.sarsa_levels:
        r = train_sarsa(n, args.sarsa_episodes, count_reachable=n <= 6)
        rows.append(r.to_json())
        reach = f"{r.reachable:,}" if r.reachable is not None else "> 200,000 (not counted)"
        lines.append(f"| {n} | {r.episodes} | {r.states:,} | {r.state_actions:,} | {reach} | {r.greedy_moves} | "
                     f"{r.optimum} |")
        print(f"SARSA {n:2d} levels: {r.states} states, {r.state_actions} state-action pairs stored after "
              f"{r.episodes} games; greedy {r.greedy_moves}/{r.optimum}; reachable {reach}")
    return "\n".join(lines), rows


def run(args: argparse.Namespace) -> int:
    from jenga_viz.agent.ablation import run_ablation, table_markdown, write_outputs
    from jenga_viz.agent.api import TRAINABLE_LEVELS

    lo, hi = TRAINABLE_LEVELS.start, TRAINABLE_LEVELS.stop - 1
    for flag, heights in (("--levels", args.levels), ("--sarsa-levels", args.sarsa_levels)):
        for n in heights:
            if n not in TRAINABLE_LEVELS:
                raise ValueError(f"{flag}: {n} is outside {lo}..{hi}")
        if len(set(heights)) != len(heights):
            raise ValueError(f"{flag} names a height twice: {' '.join(map(str, heights))}")
    if args.seeds < 1 or args.episodes < 1 or args.eval_every < 1 or args.sarsa_episodes < 1:
        raise ValueError("--seeds, --episodes, --eval-every and --sarsa-episodes must be >= 1")
    if args.no_dqn and not args.sarsa:
        raise ValueError("--no-dqn without --sarsa leaves nothing to run: add --sarsa")
    # The folder is made (or refused) before the study, not after it has run for an hour.
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out {args.out} is a file: name a folder for the table and plots")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out {args.out}: cannot make the folder ({exc.strerror or exc})") from None
    summary: dict = {}
    if not args.no_dqn:
        print(f"ablation: {len(args.levels)} heights x 4 settings x {args.seeds} seeds, {args.episodes} games each "
              f"({args.preset} preset)")
        result = run_ablation(args.levels, args.seeds, args.episodes, args.preset, args.eval_every)
        paths = write_outputs(result, args.out)
        print(table_markdown(result))
        print("wrote " + ", ".join(str(p) for p in paths))
        summary["dqn"] = {"wall_s": result["wall_s"], "files": [str(p) for p in paths]}
    if args.sarsa:
        md, rows = _sarsa(args)
        (args.out / f"sarsa-{args.sarsa_episodes}.md").write_text(md + "\n")
        print(md)
        summary["sarsa"] = rows
    if args.json:
        print(json.dumps(summary))
    return 0
