"""What one pybullet step of the tower costs under each lever, with Bullet's solver analytics as the instrument.

The figures behind docs/physics.md (*The cost levers*). For each lever (a
:class:`~jenga_viz.physics.PhysicsRecipe` variant, or Bullet sub-steps), at 18 and 40 full
levels (seed 0): the tower is built with the lever, woken, stepped ``--warm`` steps, then
``--steps`` steps are measured with ``reportSolverAnalytics``:

* contact points, and those given solver rows (closer than the contact processing threshold);
* the solver iterations used per step (of 20) and the residual left (the solver's own measure);
* CPU milliseconds per step: collision (``performCollisionDetection`` on the same state, just
  before the step) and the whole step; "solver" is the difference (solver and integration).

The machine is shared, so every lever is measured in ``--rounds`` interleaved rounds (each
round starts one lever further on); a round's cost is the lower quartile of its steps' CPU times (the steps least slowed by the
other jobs), and the table gives the median over rounds and each lever's step cost as a
ratio to the chosen recipe's in the same run (the settle does not change what a step costs).
Run: ``nice -n 10 .venv/bin/python scripts/solver_levers.py [--markdown]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time
from typing import Any

import pybullet as p

from jenga_viz.physics import RECIPE, PhysicsRecipe, PhysicsTower
from jenga_viz.tower import Tower

MM = 1e-3  # real metres per millimetre


def _lever(name: str, **changes: Any) -> tuple[str, PhysicsRecipe, int]:
    return name, dataclasses.replace(RECIPE, name=name, **changes), 1


#: (name, recipe, Bullet sub-steps per stepSimulation call at the same step length)
LEVERS: list[tuple[str, PhysicsRecipe, int]] = [
    (RECIPE.name, RECIPE, 1),
    _lever("contact processing 0", contact_processing_threshold=0.0),
    _lever("contact processing 0.01 mm", contact_processing_threshold=0.01 * MM),
    _lever("contact processing 0.05 mm", contact_processing_threshold=0.05 * MM),
    _lever("residual 1e-3", solver_residual_threshold=1e-3),
    _lever("residual 1e-2", solver_residual_threshold=1e-2),
    _lever("residual 3e-2", solver_residual_threshold=3e-2),
    _lever("breaking threshold 0.01", contact_breaking_threshold=0.01),
    _lever("breaking threshold 0.005", contact_breaking_threshold=0.005),
    _lever("margin 0.01 mm", collision_margin=0.01 * MM),
    _lever("margin 0.5 mm", collision_margin=0.5 * MM),
    ("2 sub-steps", RECIPE, 2),
    ("4 sub-steps", RECIPE, 4),
    _lever("16 iterations", solver_iterations=16),
    _lever("12 iterations", solver_iterations=12),
    _lever("no friction anchor", friction_anchor=False),
]


def measure(levels: int, recipe: PhysicsRecipe, sub_steps: int, steps: int, warm: int) -> dict[str, float]:
    """One lever at one height: the figures listed in the module docstring."""
    with PhysicsTower.from_tower(Tower.initial(levels), seed=0, recipe=recipe) as pt:
        w = pt._world
        c = w.client
        if sub_steps > 1:
            p.setPhysicsEngineParameter(fixedTimeStep=sub_steps / recipe.step_hz, numSubSteps=sub_steps,
                                        physicsClientId=c)
        p.setPhysicsEngineParameter(reportSolverAnalytics=1, physicsClientId=c)
        w.wake()
        for _ in range(warm // sub_steps):
            p.stepSimulation(physicsClientId=c)
        collision, step, iterations, residual = [], [], [], []
        for _ in range(steps // sub_steps):
            t0 = time.process_time()
            p.performCollisionDetection(physicsClientId=c)
            t1 = time.process_time()
            islands = p.stepSimulation(physicsClientId=c)
            t2 = time.process_time()
            collision.append(t1 - t0)
            step.append((t2 - t1) / sub_steps)
            iterations += [i["numIterationsUsed"] for i in islands]
            residual += [i["remainingResidual"] for i in islands]
        limit = recipe.contact_processing_threshold
        points = p.getContactPoints(physicsClientId=c)
        rows = sum(1 for cp in points if limit is None or cp[8] <= limit * w.scale)
    return {"points": len(points), "points_with_rows": rows,
            "iterations_used": statistics.fmean(iterations) if iterations else 0.0,
            "residual": statistics.median(residual) if residual else 0.0,
            "collision_ms": _quartile(collision) * 1e3 if sub_steps == 1 else float("nan"),
            "step_ms": _quartile(step) * 1e3}


def _quartile(values: list[float]) -> float:
    """The lower quartile: on a shared machine, the cost of a step less the other jobs' share."""
    return statistics.quantiles(values, n=4)[0]


def study(levels: tuple[int, ...], rounds: int, steps: int, warm: int) -> list[dict[str, Any]]:
    """Every lever at every height, ``rounds`` interleaved rounds; medians over rounds and ratios to wood."""
    runs: dict[tuple[str, int], list[dict[str, float]]] = {}
    for r in range(rounds):
        # Each round starts one lever further on: no lever always comes first (or after the same one).
        for name, recipe, sub in LEVERS[r % len(LEVERS):] + LEVERS[:r % len(LEVERS)]:
            for n in levels:
                runs.setdefault((name, n), []).append(measure(n, recipe, sub, steps, warm))
    rows = []
    for name, _, _ in LEVERS:
        row: dict[str, Any] = {"lever": name}
        for n in levels:
            got = runs[name, n]
            med = {k: statistics.median(r[k] for r in got) for k in got[0]}
            med["step_ratio"] = med["step_ms"] / statistics.median(r["step_ms"] for r in runs[RECIPE.name, n])
            row[str(n)] = med
        rows.append(row)
    return rows


def markdown(rows: list[dict[str, Any]], levels: tuple[int, ...]) -> str:
    head = "| lever | " + " | ".join(f"{n} levels: points (with rows), iterations used, residual, "
                                     f"collision / step ms, step vs the chosen recipe" for n in levels) + " |"
    lines = [head, "|---|" + "---|" * len(levels)]
    for row in rows:
        cells = []
        for n in levels:
            r = row[str(n)]
            col = "-" if r["collision_ms"] != r["collision_ms"] else f"{r['collision_ms']:.2f}"
            cells.append(f"{r['points']} ({r['points_with_rows']}), {r['iterations_used']:.1f}, {r['residual']:.2g}, "
                         f"{col} / {r['step_ms']:.2f}, {r['step_ratio']:.2f}")
        lines.append(f"| {row['lever']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, nargs="+", default=[18, 40])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--warm", type=int, default=100)
    parser.add_argument("--only", action="append", default=[],
                        help="levers whose name contains this (and the chosen recipe)")
    parser.add_argument("--markdown", action="store_true")
    args = parser.parse_args()
    if args.only:
        LEVERS[:] = [lv for lv in LEVERS if lv[0] == RECIPE.name or any(o in lv[0] for o in args.only)]
    load = os.getloadavg()
    rows = study(tuple(args.levels), args.rounds, args.steps, args.warm)
    print(json.dumps({"load_avg_before": load, "load_avg_after": os.getloadavg(), "rows": rows}, indent=1))
    if args.markdown:
        print(markdown(rows, tuple(args.levels)))


if __name__ == "__main__":
    main()
