"""How many blocks of a fresh seeded tower a careful push gets out: the loose blocks, level by level.

Why push games end early (docs/physics.md, *Loose blocks*): with rigid blocks of seeded
heights (sigma 0.04 mm) the level above rests on the tallest points below it, so a full
level has load-free ("loose") blocks only where the level above does not touch them. Each
legal move of a fresh tower is previewed as a careful push (``PhysicsTower.preview(mode=
"push", careful=True)``, every move from the same untouched tower) and sorted: *out* (the
push ran through and the tower stood), *stopped* (the tower answered: a tight block) or
*fell*. With ``--second`` the script then pulls each level's first loose block (in a copy)
and previews that level's two remaining blocks: are they still loose? Run:
``.venv/bin/python scripts/loose_blocks.py [--levels 18] [--seeds 0 1 2] [--second]``.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

from jenga_viz.physics import PhysicsTower
from jenga_viz.tower import Tower


def _kind(preview) -> str:
    return "fell" if preview.collapsed else ("stopped" if preview.abandoned else "out")


def survey(levels: int, seed: int, second: bool) -> dict:
    """Per level of a fresh tower: the careful-push verdict of each legal block (and, with ``second``, of
    the two left after the level's first loose block is out)."""
    with PhysicsTower.from_tower(Tower.initial(levels), seed=seed) as tower:
        previews = tower.preview(mode="push", careful=True)
    per_level: dict[int, dict[int, str]] = {}
    for (level, slot), p in sorted(previews.items()):
        per_level.setdefault(level, {})[slot] = _kind(p)
    out = {"levels": levels, "seed": seed, "per_level": {str(k): v for k, v in per_level.items()},
           "loose_per_level": Counter(sum(v == "out" for v in slots.values()) for slots in per_level.values())}
    if second:
        after: dict[int, dict[int, str]] = {}
        for level, slots in per_level.items():
            loose = [s for s, v in slots.items() if v == "out"]
            if not loose:
                continue
            with PhysicsTower.from_tower(Tower.initial(levels), seed=seed) as tower:
                result = tower.extract((level, loose[0]), mode="push", careful=True)
                if result.collapsed or result.abandoned:
                    continue
                rest = [(level, s) for s in range(3) if s != loose[0] and tower.tower.is_legal((level, s))]
                if rest:
                    after[level] = {s: _kind(p) for (_, s), p in tower.preview(rest, mode="push", careful=True).items()}
        out["after_first"] = {str(k): v for k, v in after.items()}
        out["loose_after_first"] = Counter(sum(v == "out" for v in slots.values()) for slots in after.values())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, default=18)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--second", action="store_true", help="also: after each level's first loose block is out")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = [survey(args.levels, seed, args.second) for seed in args.seeds]
    if args.json:
        print(json.dumps(rows))
        return
    for r in rows:
        kinds = Counter(v for slots in r["per_level"].values() for v in slots.values())
        print(f"{r['levels']} levels, seed {r['seed']}: {dict(kinds)} over {len(r['per_level'])} pullable levels; "
              f"loose blocks per level: {dict(sorted(r['loose_per_level'].items()))}")
        if "after_first" in r:
            print(f"  after the first loose block of a level is out, loose blocks left in it: "
                  f"{dict(sorted(r['loose_after_first'].items()))} over {len(r['after_first'])} levels")


if __name__ == "__main__":
    main()
