"""``jenga-viz train``: train a DQN agent headless.

A progress bar shows the live greedy score (moves / solver optimum); metrics go to a CSV
beside the checkpoint (cleanrl-style names: ``charts/episodic_return``,
``losses/td_loss``, ``eval/greedy_moves``); every ``--eval-every`` environment steps a
greedy validation game is played and the checkpoint is written atomically.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mode", choices=("single", "versus"), default="single",
                        help="single-player DQN (default) or the two-player self-play agent "
                             "(versus: one model for 6..LEVELS levels; see jenga_viz/agent/versus_cli.py)")
    parser.add_argument("--levels", type=int, required=True, help="starting tower height")
    parser.add_argument("--physics", choices=("rules", "pybullet"), default="rules",
                        help="environment: the batched rules engine (default) or pybullet (slow, fine-tuning)")
    parser.add_argument("--dir", action=argparse.BooleanOptionalAction, default=True,
                        help="directional input channel (default on)")
    parser.add_argument("--heu", action=argparse.BooleanOptionalAction, default=True,
                        help="heuristic features (default on)")
    parser.add_argument("--preset", choices=("tuned", "seed"), default="tuned",
                        help="hyper-parameters: tuned (shipped agents; default) or seed (the paper's)")
    parser.add_argument("--steps", type=int, default=None, help="total environment steps (moves) to train for")
    parser.add_argument("--eval-every", type=int, default=None, help="validate and checkpoint every this many steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lr", type=float, default=None, help="learning rate (default: the preset's)")
    parser.add_argument("--out", type=Path, default=None,
                        help="checkpoint path (default runs/dqn-levels-NN.safetensors)")
    parser.add_argument("--metrics", type=Path, default=None, help="metrics CSV (default: beside the checkpoint)")
    parser.add_argument("--resume", action="store_true", help="continue from --out: step count and epsilon schedule")
    parser.add_argument("--init", type=Path, default=None,
                        help="start from this checkpoint's weights (e.g. fine-tune a rules agent on pybullet)")
    parser.add_argument("--stop-at-optimum", action="store_true",
                        help="stop at the first validation game reaching the solver's optimum")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the machine is shared)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if getattr(args, "mode", "single") == "versus":
        from jenga_viz.agent.versus_cli import run_train
        return run_train(args)
    from jenga_viz.agent.dqn import Trainer, make_config

    if args.levels < 3 or args.levels > 30:
        raise ValueError(f"--levels must lie in 3..30, got {args.levels}")
    out = args.out or Path("runs") / f"dqn-levels-{args.levels:02d}.safetensors"
    metrics = args.metrics or out.with_suffix(".csv")
    if args.resume and args.init:
        raise ValueError("--resume and --init both name a starting point: give one")
    if args.resume and not out.exists():
        raise ValueError(f"--resume: no checkpoint at {out}: train without --resume first, or pass --out")
    if out.exists() and not args.resume and args.init is None and out.resolve().parent.name == "checkpoints":
        raise ValueError(f"{out} is a shipped checkpoint: pass another --out, or --resume to continue it")
    overrides = dict(levels=args.levels, physics=args.physics, dir=args.dir, heu=args.heu, seed=args.seed,
                     out=str(out), metrics=str(metrics), stop_at_optimum=args.stop_at_optimum,
                     threads=args.threads, eval_every=args.eval_every, lr=args.lr)
    if args.steps is not None:
        overrides["total_steps"] = args.steps
    if args.physics == "pybullet":  # each move is a simulation: few towers, frequent checkpoints
        overrides.setdefault("num_envs", 2)
        overrides["eval_every"] = args.eval_every or 200
        overrides["learning_starts"] = 0 if args.init else 500
    cfg = make_config(args.preset, **overrides)
    start = out if args.resume else args.init
    trainer = Trainer(cfg, resume=start, progress=not args.no_progress)
    if args.init is not None:  # a fresh run from these weights: counts restart
        trainer.step = trainer.episode = trainer.updates = 0
    summary = trainer.run()
    summary["checkpoint"] = str(out)
    summary["metrics"] = str(metrics)
    if args.json:
        print(json.dumps(summary))
    else:
        v = summary["validation"] or {}
        print(f"trained {summary['steps']} steps, {summary['episodes']} games, {summary['updates']} updates in "
              f"{summary['wall_s']:.1f} s; greedy {v.get('moves')}/{summary['optimum']} moves; checkpoint {out}")
    return 0
