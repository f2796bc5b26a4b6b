"""``jenga-viz bench train``: wall seconds, CPU seconds, moves and updates from scratch to the
first checkpoint at the optimum, as the trainer's own stopping rule counts it: the greedy game
from a fresh tower makes the solver's optimum (e.g. 50 of 50 moves on 10 levels), the preset's
random validation positions are played to the optimum too, and at least ``min_updates``
gradient updates were made (an untrained network can play one perfect game by luck). On the
rules engine with the tuned preset; ``--physics pybullet --from-scratch``: on pybullet with the
physics preset (validated on pybullet); ``--init CKPT``: from a checkpoint's weights.

The clock starts before the network is built and stops when that checkpoint is on disk.
Several repeats (seeds ``0..N-1``) give medians. Wall seconds move with the machine's load;
CPU seconds (this process and its workers) over the same span do not, much.

``--physics pybullet`` without ``--from-scratch``: training moves per second on pybullet (teleport) with 1 and 2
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
    parser.add_argument("--max-steps", type=int, default=None,
                        help="give up after this many environment moves (default 400,000 on the rules, 20,000 on pybullet)")
    parser.add_argument("--preset", choices=("tuned", "physics", "seed", "fc"), default=None,
                        help="the learning algorithm (default: tuned on the rules, physics on pybullet)")
    parser.add_argument("--from-scratch", action=argparse.BooleanOptionalAction, default=None,
                        help="pybullet: time training from scratch to the optimum (moves, updates, wall and CPU "
                             "seconds) instead of the moves/s of 1 and 2 workers")
    parser.add_argument("--init", type=Path, default=None,
                        help="time training from this checkpoint's weights to the optimum instead of from scratch")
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
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    if args.latency:
        return _latency(args)
    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    if args.from_scratch and args.init:
        raise ValueError("--from-scratch and --init both say where training starts: give one")
    if args.physics == "pybullet" and not (args.from_scratch or args.init):
        return _pybullet(args)
    if args.physics == "rules" and args.from_scratch is False:
        raise ValueError("--from-scratch is for --physics pybullet (the rules benchmark always starts from scratch)")
    return _to_optimum(args)


def _to_optimum(args: argparse.Namespace) -> int:
    """Seeds ``0..repeats-1``: wall and CPU seconds, moves and updates from scratch (or ``--init``) to
    the first checkpoint at the optimum, as the trainer's own stopping rule counts it: the
    fresh tower at the solver's optimum, the preset's random validation positions too, and at
    least the preset's ``min_updates`` gradient updates."""
    import torch

    from jenga_viz.agent.train import DEFAULT_PRESET, Trainer, make_config
    from jenga_viz.benchmarks.procfs import tree_cpu_seconds

    preset = args.preset or DEFAULT_PRESET[args.physics]
    world = {} if args.physics == "rules" else dict(physics="pybullet", workers=os.cpu_count() or 1)
    max_steps = args.max_steps or (400_000 if args.physics == "rules" else 20_000)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.repeats):
            out = Path(tmp) / f"bench-{seed}.safetensors"
            reached: dict = {}
            start, cpu_start = time.perf_counter(), tree_cpu_seconds(os.getpid())
            cfg = make_config(preset, levels=args.levels, seed=seed, total_steps=max_steps, stop_at_optimum=True,
                              out=str(out), threads=args.threads, **world,
                              **({"learning_starts": 0} if args.init else {}))
            trainer = Trainer(cfg, init=args.init)

            def on_checkpoint(path: Path, meta: dict, trainer=trainer, start=start, cfg=cfg,
                              cpu_start=cpu_start, reached=reached) -> None:
                v = trainer.last_validation or {}
                if not reached and trainer.at_optimum(v) and meta["updates"] >= cfg.min_updates:
                    reached.update(seconds=time.perf_counter() - start,
                                   cpu_seconds=tree_cpu_seconds(os.getpid()) - cpu_start, moves=meta["step"],
                                   updates=meta["updates"], games=meta["games"])

            summary = trainer.run(on_checkpoint=on_checkpoint)
            runs.append({"seed": seed, "reached": bool(reached), **reached, "steps_run": summary["steps"],
                         "greedy_moves": (summary["validation"] or {}).get("score"), "optimum": summary["optimum"],
                         "random_optimal_share": (summary["validation"] or {}).get("random_optimal_share")})
            if not args.json:
                r = runs[-1]
                print(f"seed {seed}: " + (f"{r['seconds']:.1f} s ({r['cpu_seconds']:.1f} s CPU), {r['moves']} moves, "
                                          f"{r['updates']} updates" if r["reached"] else
                                          f"not reached in {r['steps_run']} moves") +
                      f" (greedy {r['greedy_moves']}/{r['optimum']})", flush=True)
    done = [r for r in runs if r["reached"]]
    every = len(done) == len(runs)

    def median(key: str) -> float | None:
        return statistics.median(r[key] for r in done) if every else None

    result = {
        "target": "train", "physics": args.physics, "levels": args.levels, "preset": preset,
        "init": str(args.init) if args.init else None, "repeats": args.repeats,
        "median_seconds": median("seconds"), "median_cpu_seconds": median("cpu_seconds"),
        "median_moves": median("moves"), "median_updates": median("updates"),
        "reached": len(done), "runs": runs,
        "machine": {"cpus": os.cpu_count(), "torch_threads": args.threads, "load_avg": os.getloadavg(),
                    "processor": platform.processor() or platform.machine(), "torch": torch.__version__},
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"median {result['median_seconds']} s, {result['median_moves']} moves over {args.repeats} runs "
              f"({len(done)} reached the optimum)")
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
