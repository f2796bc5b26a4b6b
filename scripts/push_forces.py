"""Plain (not careful) pushes in seeded towers: the force of a clean push against a dragging one.

The figures behind the careful-push limits in docs/physics.md (``CAREFUL_FORCE_N``). Each
tower plays rules-safe random pushes (plain, so every push runs to its end) and each push is
sorted by what it did to the other blocks: *clean* (none moved more than 1 mm), *drag*
(another block moved more or turned more than 2 degrees: ``moved_blocks``; the tower stood) or *fell*. Run:
``.venv/bin/python scripts/push_forces.py [--levels 12 18 30] [--seeds 4] [--pushes 8]``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from jenga_viz.physics import CAREFUL_FORCE_N, PhysicsTower
from jenga_viz.tower import Tower


def pushes(levels: int, seed: int, count: int) -> list[dict]:
    """``count`` rules-safe random plain pushes on a seeded tower of ``levels`` (fewer if it falls)."""
    rng = np.random.default_rng(seed)
    out = []
    with PhysicsTower.from_tower(Tower.initial(levels), seed=seed) as tower:
        for _ in range(count):
            moves = tower.tower.safe_moves() or tower.tower.legal_moves()
            if not moves:
                break
            move = moves[int(rng.integers(len(moves)))]
            r = tower.extract(move, mode="push", careful=False)
            kind = "fell" if r.collapsed else ("drag" if r.moved_blocks else "clean")
            out.append({"levels": levels, "seed": seed, "move": list(move), "kind": kind,
                        "peak_force_n": round(r.peak_force_n, 3), "max_displacement_mm": round(r.max_displacement_mm, 2)})
            if r.collapsed:
                break
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, nargs="+", default=[12, 18, 30])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--pushes", type=int, default=8)
    parser.add_argument("--json", action="store_true", help="print every push as JSON lines too")
    args = parser.parse_args()
    rows = [row for levels in args.levels for seed in range(args.seeds) for row in pushes(levels, seed, args.pushes)]
    if args.json:
        for row in rows:
            print(json.dumps(row))
    print("| tower | pushes | clean: count, peak force range | drag: count, peak force range | fell |"
          f" a careful push (> 1 mm, > 2 deg or > {CAREFUL_FORCE_N} N) would stop |")
    print("|---|---|---|---|---|---|")
    for levels in args.levels:
        mine = [r for r in rows if r["levels"] == levels]
        cells = []
        for kind in ("clean", "drag"):
            f = [r["peak_force_n"] for r in mine if r["kind"] == kind]
            cells.append(f"{len(f)}, {min(f):.2f}-{max(f):.2f} N" if f else "0")
        fell = sum(r["kind"] == "fell" for r in mine)
        stop = sum(r["kind"] != "clean" or r["peak_force_n"] > CAREFUL_FORCE_N for r in mine)
        print(f"| {levels} levels, seeds 0-{args.seeds - 1} | {len(mine)} | {cells[0]} | {cells[1]} | {fell} | {stop} |")


if __name__ == "__main__":
    main()
