"""Does a level left on one side block still fall? The lone-block probe of docs/physics.md (*The cost levers*).

A settle that ends too soon finds a tower "at rest" while a lone side block has only begun to
tip; the tower is then put to sleep (its velocities zeroed) and the block stands for ever. The
13 verdicts of ``jenga-viz bench recipes`` try four such towers; this probe tries 48 per recipe
(:func:`~jenga_viz.benchmarks.verdicts.lone_block_probe_cases`: 18, 30 and 45 levels; the
first, second, middle and third-from-top level; either side; physics seeds 0 and 1), each a
teleport of the centre block and then of one side block, and counts the towers that stood.
Run: ``.venv/bin/python scripts/lone_block_probe.py [--recipe NAME ...] [--workers N] [--json]``
(names from ``bench recipes``; default: wood, the chosen recipe and the cheaper teleport settles).
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor

from jenga_viz.benchmarks.recipes import CANDIDATES
from jenga_viz.benchmarks.verdicts import lone_block_probe_cases, lone_side_block_falls
from jenga_viz.physics import RECIPE

DEFAULT_RECIPES = ("wood", RECIPE.name, "wood + 2-check teleport settle", "wood + 1-check teleport settle")
RECIPES = {recipe.name: recipe for recipe, _ in CANDIDATES}


def _case(job: tuple[str, int, int, int, int]) -> dict:
    name, levels, at, keep, seed = job
    run = lone_side_block_falls(levels, at, within=1.5, recipe=RECIPES[name], keep=keep, seed=seed)
    return {"recipe": name, "levels": levels, "at": at, "keep": keep, "seed": seed, "fell": run["fell"],
            "seconds": run["seconds"], "reason": run["reason"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipe", action="append", default=[], metavar="NAME", help="a recipe of bench recipes")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    names = args.recipe or list(DEFAULT_RECIPES)
    unknown = [n for n in names if n not in RECIPES]
    if unknown:
        parser.error(f"unknown recipe {unknown[0]!r}; the names are those of jenga-viz bench recipes")
    jobs = [(name, *case) for name in names for case in lone_block_probe_cases()]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(_case, jobs))
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for name in names:
        mine = [r for r in rows if r["recipe"] == name]
        stood = [r for r in mine if not r["fell"]]
        where = ", ".join(f"L{r['at']} of {r['levels']} (side {r['keep']}, seed {r['seed']})" for r in stood)
        print(f"{name}: {len(mine) - len(stood)} of {len(mine)} fell" + (f"; stood: {where}" if stood else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
