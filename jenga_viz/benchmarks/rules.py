"""``jenga-viz bench rules``: how fast the rules run.

* single environment: ``JengaEnv(levels).step`` steps/s (built directly, so without
  Gymnasium's checker wrappers) on random legal games: recorded once, then replayed
  (the rules are deterministic), the clocks read around each game's steps, so only
  ``step`` counts, not choosing actions or ``reset``.
* batched: :class:`jenga_viz.batched.BatchedTowers` moves/s, a random legal move in
  every tower each step (``sample_actions``, counted), finished towers reset (counted).
  ``step_only`` leaves sampling and resets out. Also the cost of one ``boards()`` and
  one ``action_masks()`` call at each batch size (what a trainer pays per step on top).

Each figure is the median of ``--repeats`` runs of ``--seconds`` wall seconds. Rates use
wall time; ``cpu`` rates divide by this process's CPU time instead, which tells what
one free core does when the machine is shared (see ``machine.load_average``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import time
from typing import Any

import numpy as np
from jenga_viz.commands.args import seed_type

DEFAULT_BATCHES = (64, 1024, 4096, 16384)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--levels", type=int, default=18, help="starting levels of each tower (default 18)")
    parser.add_argument("--stability", default="zwick", choices=("zwick", "com"), help="stability model (default zwick)")
    parser.add_argument("--seconds", type=float, default=1.0, help="wall seconds per measured run (default 1)")
    parser.add_argument("--repeats", type=int, default=5, help="runs per figure; medians are reported (default 5)")
    parser.add_argument("--batch", type=int, nargs="+", default=list(DEFAULT_BATCHES),
                        help=f"batch sizes to measure (default {' '.join(map(str, DEFAULT_BATCHES))}); "
                             "the headline figure is the largest")
    parser.add_argument("--seed", type=seed_type(), default=0, help="random seed (default 0)")


def machine() -> dict[str, Any]:
    """What the figures ran on."""
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {"nproc": os.cpu_count(), "cpu_model": model, "python": platform.python_version(),
            "numpy": np.__version__, "load_average": load}


def _record_games(levels: int, stability: str, steps: int, seed: int) -> list[list[int]]:
    """Random legal games (action lists), ``steps`` actions in all; replayed by ``_run_single``."""
    from jenga_viz.envs import JengaEnv

    env = JengaEnv(levels=levels, stability=stability)
    rng = random.Random(seed)
    games: list[list[int]] = []
    total = 0
    while total < steps:
        _, info = env.reset()
        game: list[int] = []
        while True:
            legal = np.flatnonzero(info["action_mask"]).tolist()
            game.append(legal[int(rng.random() * len(legal))])
            _, _, terminated, truncated, info = env.step(game[-1])
            if terminated or truncated:
                break
        games.append(game)
        total += len(game)
    env.close()
    return games


def _run_single(levels: int, stability: str, seconds: float, games: list[list[int]]) -> tuple[float, float]:
    """(steps per wall second inside step, per CPU second): replays recorded games, the
    clocks read once per game around its steps, so neither reset nor choosing counts."""
    from jenga_viz.envs import JengaEnv

    env = JengaEnv(levels=levels, stability=stability)
    step = env.step
    clock, cpu = time.perf_counter, time.process_time
    steps, in_step, in_step_cpu = 0, 0.0, 0.0
    end = clock() + seconds
    while clock() < end:
        for game in games:
            env.reset()
            t0, c0 = clock(), cpu()
            for action in game:
                step(action)
            in_step += clock() - t0
            in_step_cpu += cpu() - c0
            steps += len(game)
            if clock() >= end:
                break
    env.close()
    return steps / in_step, steps / max(in_step_cpu, 1e-9)


def _run_batched(n: int, levels: int, stability: str, seconds: float, seed: int) -> dict[str, float]:
    from jenga_viz.batched import BatchedTowers

    bt = BatchedTowers(n, levels, stability)
    rng = np.random.default_rng(seed)
    clock, cpu = time.perf_counter, time.process_time
    steps, in_step = 0, 0.0
    t0, c0 = clock(), cpu()
    end = t0 + seconds
    while clock() < end:
        actions = bt.sample_actions(rng)
        s0 = clock()
        result = bt.step(actions)
        in_step += clock() - s0
        bt.reset(result.collapsed | result.goal)
        steps += 1
    wall, used = clock() - t0, cpu() - c0
    moves = steps * n
    # What a trainer also pays per step: the observations and the legal-action masks.
    calls = max(1, min(200, steps))
    b0 = clock()
    for _ in range(calls):
        bt.boards()
    b1 = clock()
    for _ in range(calls):
        bt.action_masks()
    b2 = clock()
    return {"moves_per_s": moves / wall, "moves_per_cpu_s": moves / max(used, 1e-9),
            "step_only_moves_per_s": moves / in_step,
            "boards_us_per_call": (b1 - b0) / calls * 1e6, "action_masks_us_per_call": (b2 - b1) / calls * 1e6}


def measure(levels: int = 18, stability: str = "zwick", seconds: float = 1.0, repeats: int = 5,
            batches: tuple[int, ...] | list[int] = DEFAULT_BATCHES, seed: int = 0) -> dict[str, Any]:
    """Run the benchmark and return its figures (medians over ``repeats`` runs)."""
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2:
        raise ValueError(f"--levels must be a whole number >= 2, got {levels!r}")
    if not 0 < seconds <= 3600:
        raise ValueError(f"--seconds must be more than 0 and at most 3600, got {seconds!r}")
    if repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {repeats!r}")
    if not batches or any(b < 1 for b in batches):
        raise ValueError(f"--batch sizes must be >= 1, got {list(batches)!r}")
    games = _record_games(levels, stability, 20_000, seed)
    # A short warm-up so first-call costs (imports, caches) stay out of the figures.
    _run_single(levels, stability, min(0.2, seconds), games)
    single = [_run_single(levels, stability, seconds, games) for _ in range(repeats)]
    per_batch: dict[str, dict[str, float]] = {}
    for n in sorted(set(batches)):
        _run_batched(n, levels, stability, min(0.2, seconds), seed)
        runs = [_run_batched(n, levels, stability, seconds, seed + r) for r in range(repeats)]
        per_batch[str(n)] = {k: round(statistics.median(r[k] for r in runs)) for k in runs[0]}
    headline = str(max(batches))
    return {
        "single_env_steps_per_s": round(statistics.median(s[0] for s in single)),
        "single_env_steps_per_cpu_s": round(statistics.median(s[1] for s in single)),
        "batched_moves_per_s": per_batch[headline]["moves_per_s"],
        "batched_moves_per_cpu_s": per_batch[headline]["moves_per_cpu_s"],
        "batch_size": int(headline),
        "batched_by_size": per_batch,
        "levels": levels,
        "stability": stability,
        "seconds_per_run": seconds,
        "repeats": repeats,
        "goals": {"single_env_steps_per_s": 50_000, "batched_moves_per_s": 5_000_000},
        "machine": machine(),
    }


def run(args: argparse.Namespace) -> int:
    figures = measure(args.levels, args.stability, args.seconds, args.repeats, args.batch, args.seed)
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0
    m = figures["machine"]
    print(f"rules benchmark: {figures['levels']} levels, {figures['stability']} model, "
          f"medians of {figures['repeats']} x {figures['seconds_per_run']} s")
    print(f"machine: {m['nproc']} x {m['cpu_model']}, load average {m['load_average']}")
    print(f"single environment (JengaEnv.step): {figures['single_env_steps_per_s']:>12,} steps/s "
          f"({figures['single_env_steps_per_cpu_s']:,} per CPU second; goal 50,000)")
    for n, row in figures["batched_by_size"].items():
        print(f"batched, {int(n):>6} towers: {row['moves_per_s']:>12,} moves/s "
              f"({row['moves_per_cpu_s']:,} per CPU second; step alone {row['step_only_moves_per_s']:,}); "
              f"boards() {row['boards_us_per_call']:,} us, action_masks() {row['action_masks_us_per_call']:,} us")
    print(f"headline batched (batch {figures['batch_size']}): {figures['batched_moves_per_s']:,} moves/s (goal 5,000,000)")
    return 0
