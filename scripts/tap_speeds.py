"""How fast a tap must be: blocks of a fresh tower pushed out at several speeds, and games.

Why taps (docs/physics.md, *Tap*): a block carrying the level above drags it by friction
while it is pushed; friction can speed that part up by at most mu g, so in the time t the
push lasts it moves it at most mu g t^2 / 2. At 50 mm/s (``push``) t is 0.75 s and the tower
goes along; at 2 m/s (``tap``) t is 20 ms. For each speed this previews a plain push of every
legal block of a fresh tower (each from the untouched tower) and counts the pushes that
topple it and those that leave every other block within 1 mm and 3 mm; with ``--games`` it
also plays the shipped agent's greedy game at that speed (seed 0), as ``jenga-viz eval
--physics pybullet --extract tap`` plays it. The speed is set by patching
``physics.TAP_SPEED`` for the study (the move itself is the ``tap`` extraction). Run:
``.venv/bin/python scripts/tap_speeds.py [--levels 18] [--seeds 0 1 2] [--speeds 0.05 0.5 1 2 3] [--games]``.
"""

from __future__ import annotations

import argparse
import json

from jenga_viz import physics
from jenga_viz.physics import PhysicsTower
from jenga_viz.tower import Tower


def survey(levels: int, seed: int, speed: float) -> dict:
    """Plain taps at ``speed`` m/s of every legal block of a fresh tower: fell, clean within 1 and 3 mm, worst."""
    physics.TAP_SPEED = speed
    with PhysicsTower.from_tower(Tower.initial(levels), seed=seed) as tower:
        previews = tower.preview(mode="tap")
    stood = [p.max_displacement_mm for p in previews.values() if not p.collapsed]
    return {"levels": levels, "seed": seed, "speed": speed, "moves": len(previews),
            "fell": len(previews) - len(stood), "within_1mm": sum(d <= 1.0 for d in stood),
            "within_3mm": sum(d <= 3.0 for d in stood), "worst_mm": max(stood, default=0.0)}


def game(levels: int, speed: float) -> dict:
    """The shipped agent's greedy game (seed 0) with every block tapped out at ``speed``."""
    from jenga_viz.agent.api import Agent, default_checkpoint
    from jenga_viz.agent.evaluate import play_game

    physics.TAP_SPEED = speed
    agent = Agent.load(default_checkpoint(levels), levels=levels)
    return {"speed": speed, **play_game(agent, levels, "pybullet", 0, extract="tap")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, default=18)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--speeds", type=float, nargs="+", default=[0.05, 0.25, 0.5, 1.0, 2.0, 3.0])
    parser.add_argument("--games", action="store_true", help="also play the shipped agent's game at each speed")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = [survey(args.levels, seed, v) for v in args.speeds for seed in args.seeds]
    games = [game(args.levels, v) for v in args.speeds] if args.games else []
    if args.json:
        print(json.dumps({"surveys": rows, "games": games}))
        return
    for r in rows:
        print(f"{r['speed']:5.2f} m/s, {r['levels']} levels, seed {r['seed']}: {r['fell']} of {r['moves']} topple, "
              f"{r['within_1mm']} leave the rest within 1 mm, {r['within_3mm']} within 3 mm; worst {r['worst_mm']:.1f} mm")
    for g in games:
        print(f"{g['speed']:5.2f} m/s game (seed 0): {g['moves']} moves, {'fell' if g['collapsed'] else 'stood'}, "
              f"largest displacement {g['max_displacement_mm']:.1f} mm")


if __name__ == "__main__":
    main()
