"""A fingerprint of what the physics does: every result field but wall time, and a hash of the poses after each call.

For showing that a change leaves every outcome bit-identical (a refactor, a lever that should
change nothing): write the fingerprint before and after, then compare.

    .venv/bin/python scripts/physics_fingerprint.py write before.json
    .venv/bin/python scripts/physics_fingerprint.py write after.json ["{'collision_margin': 1e-5}"]
    .venv/bin/python scripts/physics_fingerprint.py compare before.json after.json

The calls: on a 12-level tower (seed 0) previews of four moves as teleports, careful pushes
and taps, then teleport, careful push, tap, plain push and feel moves, a settle and a fall; a
lone side block toppling an 18-level tower; three teleports of a 40-level tower (seed 1).
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
import sys
from typing import Any

from jenga_viz.physics import RECIPE, PhysicsTower
from jenga_viz.tower import Tower

MOVES = [((0, 1), "teleport", False), ((6, 0), "push", True), ((6, 0), "tap", False), ((4, 0), "push", False),
         ((7, 2), "feel", False), ((3, 1), "teleport", False), ((9, 0), "feel", False), ((2, 0), "tap", False)]


def _poses(pt: PhysicsTower) -> str:
    pos, quat = pt.poses()
    return hashlib.sha256(pos.tobytes() + quat.tobytes()).hexdigest()[:16]


def _result(r: Any) -> dict:
    d = dataclasses.asdict(r)
    d.pop("wall_seconds", None)
    return d


def fingerprint(changes: dict[str, Any]) -> list:
    recipe = dataclasses.replace(RECIPE, **changes)
    out: list = []
    with PhysicsTower.from_tower(Tower.initial(12), seed=0, recipe=recipe) as pt:
        out.append(("built", _poses(pt)))
        for mode, careful in (("teleport", False), ("push", True), ("tap", False)):
            previews = pt.preview([(0, 0), (5, 1), (6, 0), (8, 2)], mode=mode, careful=careful)
            out.append(("preview", mode, {str(k): dataclasses.asdict(v) for k, v in previews.items()}, _poses(pt)))
        for move, mode, careful in MOVES:
            if pt.tower.collapsed:
                break
            out.append((move, mode, careful, _result(pt.extract(move, mode=mode, careful=careful)), _poses(pt)))
        if not pt.tower.collapsed:
            out.append(("settle", _result(pt.settle(0.5)), _poses(pt)))
            out.append(("fall", pt.fall(0.2), _poses(pt)))
    with PhysicsTower.from_tower(Tower.initial(18), seed=0, recipe=recipe) as pt:
        pt.extract((3, 1))
        out.append(("topple", _result(pt.extract((3, 2))), _poses(pt)))
    with PhysicsTower.from_tower(Tower.initial(40), seed=1, recipe=recipe) as pt:
        for move in [(5, 1), (20, 0), (33, 2)]:
            out.append(("tall", _result(pt.extract(move)), _poses(pt)))
    return json.loads(json.dumps(out, default=str))


def main() -> None:
    if len(sys.argv) >= 3 and sys.argv[1] == "write":
        changes = ast.literal_eval(sys.argv[3]) if len(sys.argv) > 3 else {}
        with open(sys.argv[2], "w", encoding="utf-8") as fh:
            json.dump(fingerprint(changes), fh, indent=1)
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        a, b = (json.load(open(f, encoding="utf-8")) for f in sys.argv[2:4])
        same = a == b
        print("identical" if same else "DIFFERENT")
        sys.exit(0 if same else 1)
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main()
