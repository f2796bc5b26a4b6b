"""``jenga-viz bench train``: wall seconds from scratch to the first checkpoint whose greedy
game reaches the solver's optimum (e.g. 50 of 50 moves on 10 levels), tuned preset.

The clock starts before the network is built and stops when that checkpoint is on disk.
Several repeats (different seeds) give a median.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--levels", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3, help="runs (seeds 0..N-1); the median is reported")
    parser.add_argument("--max-steps", type=int, default=400_000, help="give up after this many environment steps")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    import torch

    from jenga_viz.agent.dqn import Trainer, make_config

    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.repeats):
            out = Path(tmp) / f"bench-{seed}.safetensors"
            reached_at: list[float] = []
            start = time.perf_counter()
            cfg = make_config("tuned", levels=args.levels, seed=seed, total_steps=args.max_steps,
                              stop_at_optimum=True, out=str(out), threads=args.threads)
            trainer = Trainer(cfg)

            def on_checkpoint(path: Path, meta: dict, trainer=trainer, start=start) -> None:
                if not reached_at and meta["validation_score"] == trainer.optimum:
                    reached_at.append(time.perf_counter() - start)

            summary = trainer.run(on_checkpoint=on_checkpoint)
            runs.append({"seed": seed, "seconds": reached_at[0] if reached_at else None,
                         "reached": bool(reached_at), "steps": summary["steps"], "updates": summary["updates"],
                         "episodes": summary["episodes"], "greedy_moves": (summary["validation"] or {}).get("moves"),
                         "optimum": summary["optimum"]})
            if not args.json:
                r = runs[-1]
                print(f"seed {seed}: {'%.1f s' % r['seconds'] if r['reached'] else 'not reached'} "
                      f"({r['steps']} steps, {r['updates']} updates, greedy {r['greedy_moves']}/{r['optimum']})")
    done = [r["seconds"] for r in runs if r["reached"]]
    result = {
        "target": "train", "levels": args.levels, "preset": "tuned", "repeats": args.repeats,
        "median_seconds": statistics.median(done) if len(done) == len(runs) else None,
        "reached": len(done), "runs": runs,
        "machine": {"cpus": os.cpu_count(), "torch_threads": args.threads, "load_avg": os.getloadavg(),
                    "processor": platform.processor() or platform.machine(), "torch": torch.__version__},
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"median {result['median_seconds']} s over {args.repeats} runs ({len(done)} reached the optimum)")
    return 0
