"""``jenga-viz bench recipes``: every candidate physics recipe against every verdict.

Each candidate changes one or two levers of :class:`~jenga_viz.physics.PhysicsRecipe`
(step, iterations, warm start, ERP, split impulse, sleeping, world scale, the drop rule,
placement); each verdict is one of :mod:`jenga_viz.benchmarks.verdicts` (the old ones and
the tall-tower ones). The (candidate, verdict) runs are spread over a process pool; the
result is the table in docs/physics.md (``--markdown``) or JSON. Verdicts are
deterministic, so two runs give the same table; only the CPU seconds vary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from ..physics import RECIPE, SESSION1_RECIPE, WOOD_RECIPE, PhysicsRecipe, SettleRule
from .verdicts import Verdict, all_verdicts


def _variant(base: PhysicsRecipe, name: str, **changes: Any) -> PhysicsRecipe:
    return dataclasses.replace(base, name=name, **changes)


#: The candidates, each with the lever it moves. The first is sessions 1-2's recipe; "wood"
#: (:data:`~jenga_viz.physics.WOOD_RECIPE`, chosen on 16 Dec) and the chosen one
#: (:data:`~jenga_viz.physics.RECIPE`) are in the list under their own names.
CANDIDATES: list[tuple[PhysicsRecipe, str]] = [
    (SESSION1_RECIPE, "sessions 1-2: 240 Hz, 20 iterations, pybullet's warm start (0.1), ERP 0.5"),
    (_variant(SESSION1_RECIPE, "s1 + 60 iterations", solver_iterations=60), "solver iterations"),
    (_variant(SESSION1_RECIPE, "s1 + ERP 0.8", contact_erp=0.8), "contact ERP"),
    (_variant(SESSION1_RECIPE, "s1 + split impulse", split_impulse=True), "split impulse"),
    (_variant(SESSION1_RECIPE, "s1 + drop from support", drop_from="support"), "collapse rule"),
    (_variant(SESSION1_RECIPE, "s1 + axis placement", placement="axis"), "placement"),
    (_variant(SESSION1_RECIPE, "s1 + sleeping", sleeping=True), "sleeping"),
    (_variant(SESSION1_RECIPE, "s1 at 480 Hz", step_hz=480.0), "smaller step"),
    (_variant(SESSION1_RECIPE, "s1 at 960 Hz", step_hz=960.0), "smaller step"),
    (_variant(SESSION1_RECIPE, "s1 + warm start 0.6", warm_start=0.6), "warm start"),
    (_variant(WOOD_RECIPE, "480 Hz + warm start 0.6", sleeping=False), "step and warm start"),
    (WOOD_RECIPE, "chosen 16 Dec: 480 Hz, warm start 0.6, sleeping"),
    (_variant(WOOD_RECIPE, "wood, 12 iterations", solver_iterations=12), "solver iterations (cost)"),
    (_variant(WOOD_RECIPE, "wood + drop from support", drop_from="support"), "collapse rule"),
    (_variant(WOOD_RECIPE, "wood + axis placement", placement="axis"), "placement"),
    (_variant(WOOD_RECIPE, "wood at 240 Hz", step_hz=240.0), "larger step (cost)"),
    (_variant(WOOD_RECIPE, "wood at 240 Hz + warm start 0.8", step_hz=240.0, warm_start=0.8),
     "larger step, more warm start"),
    (_variant(WOOD_RECIPE, "wood at 320 Hz", step_hz=320.0), "larger step (cost)"),
    (_variant(WOOD_RECIPE, "wood at real size", scale=1.0,
              step_hz=WOOD_RECIPE.step_hz * math.sqrt(WOOD_RECIPE.scale)), "world scale (same real step)"),
    # Levers of cost, measured with the solver's analytics (scripts/solver_levers.py):
    (_variant(WOOD_RECIPE, "wood + contact processing 0", contact_processing_threshold=0.0),
     "contact processing threshold (cost)"),
    (_variant(WOOD_RECIPE, "wood + contact processing 0.01 mm", contact_processing_threshold=1e-5),
     "contact processing threshold (cost)"),
    (_variant(WOOD_RECIPE, "wood + residual 1e-2", solver_residual_threshold=1e-2),
     "solver residual threshold (cost)"),
    (_variant(WOOD_RECIPE, "wood, 16 iterations", solver_iterations=16), "solver iterations (cost)"),
    (_variant(WOOD_RECIPE, "wood at 400 Hz", step_hz=400.0), "larger step (cost)"),
    (_variant(WOOD_RECIPE, "wood + motion rest", rest_by="motion"), "rest read from motion, not velocity"),
    (_variant(WOOD_RECIPE, "wood + quick settle", min_settle=0.05, rest_window=0.025), "adaptive settle (cost)"),
    (_variant(WOOD_RECIPE, "wood + quick motion settle", rest_by="motion", min_settle=0.05, rest_window=0.025),
     "adaptive settle (cost)"),
    (_variant(WOOD_RECIPE, "wood + window rest", rest_by="window"), "rest read from motion over the window"),
    (_variant(WOOD_RECIPE, "wood + quick window settle", rest_by="window", min_settle=0.05, rest_window=0.025),
     "adaptive settle (cost)"),
    (_variant(WOOD_RECIPE, "wood + quick teleport settle", teleport_settle=SettleRule("window", 0.05, 0.025)),
     "chosen 21 Dec: wood, and after a teleport rest read from motion over 25 ms windows from 0.05 s on"),
    (_variant(WOOD_RECIPE, "wood + quicker teleport settle", teleport_settle=SettleRule("window", 0.03, 0.025)),
     "adaptive settle after a teleport (cost): from 0.03 s on"),
    (RECIPE, "chosen: wood, and after a teleport rest read from motion over 15 ms windows from 0.03 s on"),
    (_variant(WOOD_RECIPE, "wood + 2-check teleport settle", teleport_settle=SettleRule("window", 0.02, 0.01)),
     "adaptive settle after a teleport (cost): from 0.02 s on, over 10 ms windows (ends at the second check)"),
    (_variant(WOOD_RECIPE, "wood + 1-check teleport settle", teleport_settle=SettleRule("window", 0.01, 0.0)),
     "adaptive settle after a teleport (cost): at rest at the first check (10 ms) ends it"),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--markdown", action="store_true", help="print the docs/physics.md table")
    parser.add_argument("--positions", type=int, default=40, help="deep positions per candidate (default 40)")
    parser.add_argument("--stand-seconds", type=float, default=60.0,
                        help="the untouched 18-level stand (default 60 s)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: one per core)")
    parser.add_argument("--only", action="append", default=[], metavar="NAME",
                        help="run only the candidate named NAME, or those whose name contains it (repeatable)")
    parser.add_argument("--results", type=Path, default=None, metavar="FILE",
                        help="append each verdict to FILE (JSON lines) as it is found, and skip the ones "
                             "FILE already has: a long study can be stopped and resumed")


def _run(job: tuple[int, int, Any]) -> tuple[int, int, Verdict]:
    candidate, verdict, call = job
    return candidate, verdict, call()


def _key(recipe: PhysicsRecipe, verdict: int, positions: int, stand_seconds: float) -> str:
    return json.dumps([dataclasses.asdict(recipe), verdict, positions, stand_seconds], sort_keys=True)


def study(candidates: list[tuple[PhysicsRecipe, str]], positions: int, stand_seconds: float,
          workers: int, progress: bool = True, results_file: Path | None = None) -> list[dict[str, Any]]:
    """Run every verdict for every candidate; one dict per candidate, its verdicts in order.

    With ``results_file`` each verdict is appended to it as JSON as soon as it is known,
    and verdicts already there (same recipe, verdict and settings) are not run again.
    """
    known: dict[str, Verdict] = {}
    if results_file is not None and results_file.exists():
        for line in results_file.read_text(encoding="utf-8").splitlines():
            if line.strip():
                row = json.loads(line)
                known[row["key"]] = Verdict(**row["verdict"])
    jobs, results = [], {}
    for c, (recipe, _) in enumerate(candidates):
        for v, call in enumerate(all_verdicts(recipe, positions, stand_seconds)):
            key = _key(recipe, v, positions, stand_seconds)
            if key in known:
                results[c, v] = known[key]
            else:
                jobs.append((c, v, call))
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        # Longest first (deep positions, then stands) keeps both workers busy to the end.
        for done, (c, v, verdict) in enumerate(pool.map(_run, sorted(jobs, key=lambda j: -j[1])), 1):
            results[c, v] = verdict
            if results_file is not None:
                with results_file.open("a", encoding="utf-8") as fh:
                    fh.write(json.dumps({"key": _key(candidates[c][0], v, positions, stand_seconds),
                                         "verdict": dataclasses.asdict(verdict)}, default=str) + "\n")
            if progress:
                print(f"[{done}/{len(jobs)} {time.perf_counter() - start:.0f} s] {candidates[c][0].name}: "
                      f"{verdict.name}: {'pass' if verdict.passed else 'FAIL'} ({verdict.figure})",
                      file=sys.stderr, flush=True)
    out = []
    for c, (recipe, lever) in enumerate(candidates):
        verdicts = [verdict for (cc, _), verdict in sorted(results.items()) if cc == c]
        out.append({"recipe": dataclasses.asdict(recipe), "lever": lever,
                    "passed": sum(v.passed for v in verdicts), "of": len(verdicts),
                    "cpu_seconds": sum(v.cpu_seconds for v in verdicts),
                    "verdicts": [{"name": v.name, "passed": v.passed, "figure": v.figure,
                                  "cpu_seconds": v.cpu_seconds} for v in verdicts]})
    return out


def markdown(rows: list[dict[str, Any]]) -> str:
    """The candidates x verdicts table (one row per candidate, one column per verdict)."""
    names = [v["name"] for v in rows[0]["verdicts"]]
    lines = ["| recipe | lever | " + " | ".join(names) + " | passed | CPU s |",
             "|" + "---|" * (len(names) + 4)]
    for row in rows:
        cells = [("" if v["passed"] else "**FAIL** ") + v["figure"].replace("|", "/") for v in row["verdicts"]]
        lines.append(f"| {row['recipe']['name']} | {row['lever']} | " + " | ".join(cells)
                     + f" | {row['passed']}/{row['of']} | {row['cpu_seconds']:.0f} |")
    return "\n".join(lines)


def _matches(only: str, name: str) -> bool:
    """``--only``: a candidate's exact name picks that one alone; other text, every name that contains it."""
    exact = any(only == c[0].name for c in CANDIDATES)
    return only == name if exact else only in name


def run(args: argparse.Namespace) -> int:
    if args.positions < 1:
        raise ValueError(f"--positions must be at least 1, got {args.positions}")
    if not (math.isfinite(args.stand_seconds) and args.stand_seconds > 0):
        raise ValueError(f"--stand-seconds must be a positive number, got {args.stand_seconds}")
    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    candidates = [c for c in CANDIDATES if not args.only or any(_matches(o, c[0].name) for o in args.only)]
    if not candidates:
        raise ValueError(f"no candidate recipe matches {args.only}: choose from "
                         + ", ".join(repr(c[0].name) for c in CANDIDATES))
    from .rules import machine

    rows = study(candidates, args.positions, args.stand_seconds, args.workers, results_file=args.results)
    if args.json:
        print(json.dumps({"machine": machine(), "positions": args.positions, "stand_seconds": args.stand_seconds,
                          "candidates": rows}, indent=2))
    if args.markdown or not args.json:
        print(markdown(rows))
    return 0
