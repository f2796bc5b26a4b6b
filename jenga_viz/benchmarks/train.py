"""``jenga-viz bench train``: wall seconds from scratch to the first checkpoint whose greedy
game reaches the solver's optimum (e.g. 50 of 50 moves on 10 levels), tuned preset, counting
only checkpoints after at least ``min_updates`` (1,000) gradient updates -- the trainer's
own stopping rule, since an untrained network can play one perfect game by luck.

The clock starts before the network is built and stops when that checkpoint is on disk.
Several repeats (different seeds) give a median. Wall seconds move with the machine's load;
the process's CPU seconds over the same span (``cpu_seconds``) do not, much.

``--physics pybullet``: training moves per second on pybullet (teleport) with 1 and 2
worker processes (``--workers-list``) and the same ``--envs`` towers, tuned preset, learning
from move ``--learning-starts``; the clock runs from the first move to the last (the
workers are started and their towers built before it starts; no validation). With 4 or
more towers the trainer plays them in two banks, one bank's moves in flight while it learns
from the other's (as ``train --physics pybullet --envs 4`` does), so the same moves are
made, and the same network learnt, with either worker count. The ratio of 2 workers to 1
is the speed-up parallel rollouts give; ``--repeats`` rounds (1 and 2 workers in turn)
give its median.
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
    parser.add_argument("--repeats", type=int, default=3, help="runs (seeds 0..N-1; pybullet: rounds of every worker count); the median is reported")
    parser.add_argument("--max-steps", type=int, default=400_000, help="give up after this many environment steps")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--physics", choices=("rules", "pybullet"), default="rules",
                        help="pybullet: training moves/s with 1 and 2 worker processes instead")
    parser.add_argument("--workers-list", default="1,2", help="pybullet: the worker counts to time")
    parser.add_argument("--envs", type=int, default=4, help="pybullet: towers played at once")
    parser.add_argument("--moves", type=int, default=600, help="pybullet: training moves timed per worker count")
    parser.add_argument("--learning-starts", type=int, default=100, help="pybullet: moves before learning")
    parser.add_argument("--latency", action="store_true",
                        help="instead: time agent.q_values + agent.best_move per position (shipped agents)")
    parser.add_argument("--json", action="store_true")


def _latency(args: argparse.Namespace) -> int:
    """Median and p95 milliseconds for ``q_values`` + ``best_move`` over the positions of a greedy game."""
    import torch

    from jenga_viz.agent.api import Agent, default_checkpoint
    from jenga_viz.agent.driver import Choice, RulesWorld, play_game
    from jenga_viz.tower import Move, Tower

    torch.set_num_threads(args.threads)
    levels = [args.levels] if args.levels != 10 else [3, 10, 18]
    out = []
    for n in levels:
        agent = Agent.load(default_checkpoint(n), levels=n)
        times: list[float] = []

        def timed(tower: Tower, _tried: frozenset[Move], agent: Agent = agent, times: list[float] = times) -> Choice:
            t0 = time.perf_counter()
            agent.q_values(tower)
            move = agent.best_move(tower)
            times.append((time.perf_counter() - t0) * 1e3)
            return Choice(move)

        play_game(RulesWorld(Tower.initial(n)), timed)
        times.sort()
        out.append({"levels": n, "positions": len(times), "median_ms": statistics.median(times),
                    "p95_ms": times[int(0.95 * (len(times) - 1))], "max_ms": times[-1]})
        if not args.json:
            print(f"{n:2d} levels: q_values + best_move median {out[-1]['median_ms']:.2f} ms, "
                  f"p95 {out[-1]['p95_ms']:.2f} ms over {len(times)} positions")
    if args.json:
        print(json.dumps({"target": "train --latency", "results": out, "load_avg": os.getloadavg()}))
    return 0


def run(args: argparse.Namespace) -> int:
    import torch

    from jenga_viz.agent.train import Trainer, make_config

    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    if args.latency:
        return _latency(args)
    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    if args.physics == "pybullet":
        return _pybullet(args)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.repeats):
            out = Path(tmp) / f"bench-{seed}.safetensors"
            reached_at: list[float] = []
            cpu_at: list[float] = []
            start, cpu_start = time.perf_counter(), time.process_time()
            cfg = make_config("tuned", levels=args.levels, seed=seed, total_steps=args.max_steps,
                              stop_at_optimum=True, out=str(out), threads=args.threads)
            trainer = Trainer(cfg)

            def on_checkpoint(path: Path, meta: dict, trainer=trainer, start=start, cfg=cfg,
                              cpu_start=cpu_start) -> None:
                # A checkpoint counts once it is learnt (>= min_updates), as the trainer's stop rule:
                # an untrained network can play one perfect game by luck.
                if (not reached_at and meta["validation_score"] == trainer.optimum
                        and meta["updates"] >= cfg.min_updates):
                    reached_at.append(time.perf_counter() - start)
                    cpu_at.append(time.process_time() - cpu_start)

            summary = trainer.run(on_checkpoint=on_checkpoint)
            runs.append({"seed": seed, "seconds": reached_at[0] if reached_at else None,
                         "cpu_seconds": cpu_at[0] if cpu_at else None,
                         "reached": bool(reached_at), "steps": summary["steps"], "updates": summary["updates"],
                         "games": summary["games"], "greedy_moves": (summary["validation"] or {}).get("moves"),
                         "optimum": summary["optimum"]})
            if not args.json:
                r = runs[-1]
                print(f"seed {seed}: {'%.1f s (%.1f s CPU)' % (r['seconds'], r['cpu_seconds']) if r['reached'] else 'not reached'} "
                      f"({r['steps']} steps, {r['updates']} updates, greedy {r['greedy_moves']}/{r['optimum']})")
    done = [r["seconds"] for r in runs if r["reached"]]
    result = {
        "target": "train", "levels": args.levels, "preset": "tuned", "repeats": args.repeats,
        "median_seconds": statistics.median(done) if len(done) == len(runs) else None,
        "median_cpu_seconds": (statistics.median(r["cpu_seconds"] for r in runs)
                               if len(done) == len(runs) else None),
        "reached": len(done), "runs": runs,
        "machine": {"cpus": os.cpu_count(), "torch_threads": args.threads, "load_avg": os.getloadavg(),
                    "processor": platform.processor() or platform.machine(), "torch": torch.__version__},
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"median {result['median_seconds']} s over {args.repeats} runs ({len(done)} reached the optimum)")
    return 0


class _NoValidation:
    """A validator that scores nothing: the pybullet benchmark times moves, not validation games."""

    optimum = None
    description = "none (benchmark)"
    metric = "eval/none"
    world = "pybullet"

    def validate(self, net) -> dict:
        return {"score": 0.0}


def _pybullet(args: argparse.Namespace) -> int:
    """Training moves per second on pybullet with each worker count (see the module docstring)."""
    import torch

    from jenga_viz.agent.play import PhysicsGames
    from jenga_viz.agent.train import Trainer, make_config
    from jenga_viz.rollouts import check_workers

    try:
        counts = [check_workers(int(w)) for w in str(args.workers_list).split(",")]
    except ValueError as exc:
        raise ValueError(f"--workers-list must be whole numbers separated by commas ({exc})") from None
    if args.envs < max(counts):
        raise ValueError(f"--envs {args.envs} is fewer towers than workers ({max(counts)})")
    if args.moves < args.envs:
        raise ValueError(f"--moves must be at least --envs ({args.envs})")
    results = []
    # Rounds alternate the worker counts (1, 2, 1, 2, ...) so that a change in the shared
    # machine's load falls on both; each round's ratio is taken within the round.
    for round_ in range(args.repeats):
        for workers in counts:
            cfg = make_config("tuned", levels=args.levels, physics="pybullet", workers=workers, num_envs=args.envs,
                              total_steps=args.moves, eval_every=10**9, learning_starts=args.learning_starts,
                              threads=args.threads, seed=0)
            games = PhysicsGames(args.envs, cfg.heights, cfg.h_max, seed=0, workers=workers)
            trainer = Trainer(cfg, games=games, validator=_NoValidation())
            cpu0, load0 = time.process_time(), os.getloadavg()[0]
            summary = trainer.run()
            wall = summary["wall_s"]
            results.append({"round": round_, "workers": workers, "moves": summary["steps"],
                            "games": summary["games"], "updates": summary["updates"], "wall_s": wall,
                            "moves_per_s": summary["steps"] / wall, "learner_cpu_s": time.process_time() - cpu0,
                            "load_avg_start": load0, "load_avg_end": os.getloadavg()[0]})
            if not args.json:
                r = results[-1]
                print(f"round {round_ + 1}: {workers} worker(s): {r['moves_per_s']:.1f} moves/s ({r['moves']} moves, "
                      f"{r['games']} games, {r['updates']} updates in {wall:.1f} s; load {load0:.1f} -> "
                      f"{r['load_avg_end']:.1f})")
    by = {w: statistics.median(r["moves_per_s"] for r in results if r["workers"] == w) for w in counts}
    ratios = []
    if 1 in counts and 2 in counts:
        for round_ in range(args.repeats):
            rate = {r["workers"]: r["moves_per_s"] for r in results if r["round"] == round_}
            ratios.append(rate[2] / rate[1])
    out = {"target": "train", "physics": "pybullet", "levels": args.levels, "envs": args.envs, "preset": "tuned",
           "repeats": args.repeats, "results": results, "median_moves_per_s": {str(w): v for w, v in by.items()},
           "ratios_2_to_1": ratios, "ratio_2_to_1": statistics.median(ratios) if ratios else None,
           "machine": {"cpus": os.cpu_count(), "torch_threads": args.threads,
                       "processor": platform.processor() or platform.machine(), "torch": torch.__version__}}
    out["goal_ratio_ge_1_6"] = out["ratio_2_to_1"] is not None and out["ratio_2_to_1"] >= 1.6
    if args.json:
        print(json.dumps(out))
    elif out["ratio_2_to_1"] is not None:
        print(f"2 workers / 1 worker: median {out['ratio_2_to_1']:.2f}x over {len(ratios)} round(s) "
              f"({', '.join(f'{x:.2f}' for x in ratios)}; goal >= 1.6x) on {os.cpu_count()} cores")
    return 0
