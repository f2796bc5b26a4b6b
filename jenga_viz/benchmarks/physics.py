"""``jenga-viz bench physics``: pybullet move timings, frame-rate headroom, and rules-vs-physics agreement.

Figures (medians, wall seconds on this machine):

* ``teleport_move_s``: one teleport move including its settle on the 18-level tower (goal <= 0.25 s);
* ``push_move_s``: the same for a push move; ``tap_move_s`` for a tap (``--push-moves`` of each);
* ``sim_per_wall_30fps``: simulated seconds per wall second while producing 30 frames/s
  (above 1 the web app can play a move out in real time);
* the agreement study: ``--games`` random legal games (uniform over the rules' legal
  moves) played in the physics; every move is also judged by the zwick and com rules on
  the same position, and the table says how often each agrees with pybullet, per move
  and per pattern the pulled block leaves on its level.

``--baseline RECIPE`` times another recipe too, figure by figure beside the current one in
the same run, and reports each timing as a ratio (new / old): on a shared machine only
such ratios compare.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections import defaultdict

from typing import TYPE_CHECKING

import numpy as np

from ..physics_preview import EXTRACT_MODES
from ..tower import Tower, pattern_to_digits
from jenga_viz.commands.args import seed_type

if TYPE_CHECKING:
    from ..physics import PhysicsRecipe


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--games", type=int, default=20, help="random games in the agreement study (default 20)")
    parser.add_argument("--safe-games", type=int, default=10,
                        help="games in the agreement study that pick only zwick-safe moves (default 10)")
    parser.add_argument("--longest-games", type=int, default=5,
                        help="games played along the solver's longest line, to the optimum (default 5)")
    parser.add_argument("--levels", type=int, default=18, help="tower height (default 18)")
    parser.add_argument("--tall-levels", type=int, default=40, help="the tall tower's height (default 40)")
    parser.add_argument("--moves", type=int, default=12, help="timed teleport moves (default 12)")
    parser.add_argument("--push-moves", type=int, default=4, help="timed push moves, and as many taps (default 4)")
    parser.add_argument("--seed", type=seed_type(), default=0, help="seed for block variation and move choice")
    parser.add_argument("--extract", choices=EXTRACT_MODES, default="teleport",
                        help="how the agreement study's games take blocks out (default teleport; push is a plain push)")
    parser.add_argument("--recipe", default=None, metavar="RECIPE",
                        help="time and study this recipe (a name from bench recipes) instead of the current one")
    parser.add_argument("--baseline", default="none", metavar="RECIPE",
                        help="also time this recipe (a name from bench recipes), figure by figure beside the current "
                             "one, and report the ratios (default none)")


def _timed_moves(tower: Tower, count: int, mode: str, seed: int,
                 recipe: "PhysicsRecipe | None" = None) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds of ``count`` rules-safe moves in ``mode`` from ``tower``, rebuilding it if it falls.

    CPU seconds (this process) are reported beside wall seconds because the machine is
    shared: wall time grows with other people's load, CPU time much less.
    """
    from ..physics import RECIPE, PhysicsTower

    recipe = recipe or RECIPE
    rng = np.random.default_rng(seed)
    times: list[float] = []
    cpu: list[float] = []
    pt = PhysicsTower.from_tower(tower, seed=seed, recipe=recipe)
    try:
        while len(times) < count:
            safe = pt.tower.safe_moves()
            if pt.tower.collapsed or not safe:
                pt.close()
                seed += 1
                pt = PhysicsTower.from_tower(tower, seed=seed, recipe=recipe)
                continue
            move = safe[int(rng.integers(len(safe)))]
            start = time.process_time()
            result = pt.extract(move, mode=mode)
            cpu.append(time.process_time() - start)
            times.append(result.wall_seconds)
    finally:
        pt.close()
    return times, cpu


def _frames_rate(tower: Tower, seed: int, moves: int = 6, fps: float = 30.0,
                 recipe: "PhysicsRecipe | None" = None) -> dict:
    """Simulated seconds per wall second while handing out ``fps`` frames per simulated second.

    ``moves``: rules-safe teleport moves played with frames, as the page shows them (the
    tower sleeps between moves). ``awake``: the same tower held awake for 2 s (the
    recipe without sleeping), every block simulated: the worst case, as during a fall.
    """
    import dataclasses

    from ..physics import RECIPE, PhysicsTower

    recipe = recipe or RECIPE
    rng = np.random.default_rng(seed)
    frames = [0]

    def count(_a: np.ndarray, _b: np.ndarray) -> None:
        frames[0] += 1

    out = {}
    with PhysicsTower.from_tower(tower, seed=seed, recipe=recipe) as pt:
        sim = wall = cpu = 0.0
        for _ in range(moves):
            safe = pt.tower.safe_moves()
            move = safe[int(rng.integers(len(safe)))]
            start, cpu0 = time.perf_counter(), time.process_time()
            result = pt.extract(move, on_frame=count, fps=fps)
            wall, cpu = wall + time.perf_counter() - start, cpu + time.process_time() - cpu0
            sim += result.sim_seconds
        out["moves"] = {"sim_seconds": sim, "wall_seconds": wall, "cpu_seconds": cpu, "frames": frames[0],
                        "sim_per_wall": sim / wall, "sim_per_cpu": sim / cpu}
    frames[0] = 0
    with PhysicsTower.from_tower(tower, seed=seed, recipe=dataclasses.replace(recipe, sleeping=False)) as pt:
        start, cpu0 = time.perf_counter(), time.process_time()
        result = pt.settle(2.0, early_stop=False, on_frame=count, fps=fps)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu0
        out["awake"] = {"sim_seconds": result.sim_seconds, "wall_seconds": wall, "cpu_seconds": cpu,
                        "frames": frames[0], "sim_per_wall": result.sim_seconds / wall,
                        "sim_per_cpu": result.sim_seconds / cpu}
    return out


def _preview_time(tower: Tower, seed: int, repeats: int = 3, recipe: "PhysicsRecipe | None" = None) -> dict:
    """Wall seconds to preview every legal move of ``tower`` (one worker per core), and per move in one process;
    ``tap_wall_s``: every legal move previewed as a tap, once (what the page's Risk overlay costs with taps)."""
    from ..physics import RECIPE, PhysicsTower

    walls = []
    with PhysicsTower.from_tower(tower, seed=seed, recipe=recipe or RECIPE) as pt:
        moves = len(pt.tower.legal_moves())
        for _ in range(repeats):
            start = time.perf_counter()
            previews = pt.preview()
            walls.append(time.perf_counter() - start)
        toppling = sum(p.collapsed for p in previews.values())
        start = time.perf_counter()
        pt.preview(pt.tower.legal_moves()[:6], workers=1)
        one = (time.perf_counter() - start) / 6
        start = time.perf_counter()
        pt.preview(mode="tap")
        tap = time.perf_counter() - start
    return {"moves": moves, "toppling": toppling, "wall_s": statistics.median(walls), "wall_s_all": walls,
            "workers": os.cpu_count(), "one_worker_s_per_move": one, "tap_wall_s": tap}


#: Height bands of the deep agreement study: (label, lowest, highest) tower height in levels.
HEIGHT_BANDS = (("18-25", 18, 25), ("26-35", 26, 35), ("36-45", 36, 45), ("46+", 46, 10**6))
POLICIES = ("legal", "safe", "longest")


def _band(height: int) -> str | None:
    return next((label for label, lo, hi in HEIGHT_BANDS if lo <= height <= hi), None)


def _rates(table: dict[str, dict[str, int]]) -> dict[str, dict[str, float]]:
    """Counts per row of the agreement study as rates."""
    return {k: {"moves": r["moves"], "physics_collapse_rate": r["physics_collapsed"] / r["moves"],
                "zwick_agreement": r["zwick_agree"] / r["moves"], "com_agreement": r["com_agree"] / r["moves"]}
            for k, r in sorted(table.items())}


def agreement_study(games: int, levels: int, seed: int, policy: str = "legal", extract: str = "teleport",
                    recipe: "PhysicsRecipe | None" = None) -> dict:
    """Play ``games`` random games in pybullet; judge every move by the zwick and com rules too.

    Every move is played as ``extract`` (``teleport``, a plain ``push``, a ``tap`` or a ``feel``),
    in towers built with ``recipe`` (default :data:`~jenga_viz.physics.RECIPE`).

    ``policy="legal"`` picks uniformly among the rules' legal moves (toppling ones
    included), so games are short; ``"safe"`` picks among zwick-safe moves while there are
    any, so games go deep; ``"longest"`` picks among the moves that keep the solver's
    maximum, so games are played to the rules' optimum (98 moves and 50 levels from 18).
    A game ends when pybullet says the tower fell (the physics is the judge here) or no
    move is left. Agreement is counted per move, per pattern the pulled block leaves on
    its level, and per height band of the tower the move was made in.
    """
    from ..physics import RECIPE, PhysicsTower
    from ..solver import analyse

    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}: choose one of {', '.join(POLICIES)}")
    rng = np.random.default_rng(seed + {"legal": 1000, "safe": 2000, "longest": 3000}[policy])
    disagreements: list[dict] = []
    moves = 0
    agree = {"zwick": 0, "com": 0}
    per_pattern: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    per_band: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    confusion = {m: defaultdict(int) for m in agree}
    game_lengths = []
    wall = time.perf_counter()
    for g in range(games):
        with PhysicsTower.from_tower(Tower.initial(levels), seed=seed + g, recipe=recipe or RECIPE) as pt:
            length = 0
            while True:
                legal = pt.tower.legal_moves()
                if not legal:
                    break
                if policy == "safe":
                    legal = Tower(pt.tower.levels).safe_moves() or legal
                elif policy == "longest":
                    legal = analyse(Tower(pt.tower.levels)).longest_moves or legal
                move = legal[int(rng.integers(len(legal)))]
                level, slot = move
                left = pt.tower.levels[level] & ~(1 << slot)
                height = len(pt.tower.levels)
                verdicts = {m: Tower(pt.tower.levels, m).play(move).collapsed for m in agree}
                before = pt.tower.layout()
                result = pt.extract(move, mode=extract)
                if any(v != result.collapsed for v in verdicts.values()) and len(disagreements) < 12:
                    disagreements.append({"layout": before, "move": list(move), "pybullet_fell": result.collapsed,
                                          "zwick_fell": verdicts["zwick"], "com_fell": verdicts["com"],
                                          "reason": result.reason})
                length += 1
                moves += 1
                row = per_pattern[pattern_to_digits(left)]
                band = per_band[_band(height) or "below 18"]
                for counts in (row, band):
                    counts["moves"] += 1
                    counts["physics_collapsed"] += int(result.collapsed)
                for m, v in verdicts.items():
                    same = v == result.collapsed
                    agree[m] += int(same)
                    row[f"{m}_agree"] += int(same)
                    band[f"{m}_agree"] += int(same)
                    confusion[m][f"rules_{'fell' if v else 'stood'}_physics_{'fell' if result.collapsed else 'stood'}"] += 1
                if result.collapsed:
                    break
            game_lengths.append(length)
    wall = time.perf_counter() - wall

    return {"policy": policy, "extract": extract, "recipe": (recipe or RECIPE).name, "games": games, "moves": moves,
            "wall_seconds": wall,
            "mean_game_length": statistics.fmean(game_lengths) if game_lengths else 0.0,
            "game_lengths": game_lengths,
            "zwick_agreement": agree["zwick"] / moves if moves else float("nan"),
            "com_agreement": agree["com"] / moves if moves else float("nan"),
            "confusion": {m: dict(c) for m, c in confusion.items()},
            "per_pattern_left": _rates(per_pattern), "per_height_band": _rates(per_band),
            "disagreements": disagreements}


#: The timing figures, each measured for the baseline recipe and then for this one, side by side.
TIMED = ("teleport_move_s", "teleport_move_cpu_s", "tall_teleport_move_s", "tall_teleport_move_cpu_s", "push_move_s",
         "push_move_cpu_s", "tap_move_s", "tap_move_cpu_s", "sim_per_wall_30fps", "sim_per_wall_30fps_awake",
         "preview_all_s")


def _check_args(args: argparse.Namespace) -> None:
    for name in ("games", "safe_games", "longest_games", "levels", "tall_levels", "moves", "push_moves"):
        value = getattr(args, name)
        least = 0 if name.endswith("games") else 1
        if value < least:
            raise ValueError(f"--{name.replace('_', '-')} must be at least {least}, got {value}")
    if args.levels < 3 or args.tall_levels < 3:
        raise ValueError("--levels and --tall-levels must be at least 3 to have a legal move")
    from ..physics import MAX_LEVELS

    if max(args.levels, args.tall_levels) > MAX_LEVELS:
        raise ValueError(f"--levels and --tall-levels must be at most {MAX_LEVELS} (a physics tower's limit)")


def _timings(recipes: list["PhysicsRecipe"], args: argparse.Namespace) -> list[dict]:
    """Every timing figure for each recipe; figure by figure, the recipes one after another (so a
    change of load between figures reaches them all alike)."""
    tall = Tower.from_layout(" ".join(["111"] * args.tall_levels))
    out: list[dict] = [{} for _ in recipes]
    for i, r in enumerate(recipes):
        t, c = _timed_moves(Tower.initial(args.levels), args.moves, "teleport", args.seed, r)
        out[i].update(teleport_move_s=statistics.median(t), teleport_move_s_all=t,
                      teleport_move_cpu_s=statistics.median(c))
    for i, r in enumerate(recipes):
        t, c = _timed_moves(tall, args.moves, "teleport", args.seed, r)
        out[i].update(tall_teleport_move_s=statistics.median(t), tall_teleport_move_cpu_s=statistics.median(c))
    for mode in ("push", "tap"):
        for i, r in enumerate(recipes):
            t, c = _timed_moves(Tower.initial(args.levels), args.push_moves, mode, args.seed, r)
            out[i].update({f"{mode}_move_s": statistics.median(t), f"{mode}_move_s_all": t,
                           f"{mode}_move_cpu_s": statistics.median(c)})
    for i, r in enumerate(recipes):
        frames = _frames_rate(tall, args.seed, recipe=r)
        out[i].update(sim_per_wall_30fps=frames["moves"]["sim_per_wall"],
                      sim_per_wall_30fps_awake=frames["awake"]["sim_per_wall"], frames=frames)
    for i, r in enumerate(recipes):
        preview = _preview_time(Tower.initial(args.levels), args.seed, recipe=r)
        out[i].update(preview_all_s=preview["wall_s"], preview=preview)
    return out


def _named_recipe(option: str, name: str | None) -> "PhysicsRecipe | None":
    """The recipe ``--recipe`` or ``--baseline`` names: a candidate of ``bench recipes`` (None: none)."""
    from ..physics import RECIPE, SESSION1_RECIPE
    from .recipes import CANDIDATES

    if name is None or name == "none":
        return None
    known = {r.name: r for r, _ in CANDIDATES} | {RECIPE.name: RECIPE, SESSION1_RECIPE.name: SESSION1_RECIPE}
    if name not in known:
        raise ValueError(f"unknown {option} {name!r}: choose one of {', '.join(map(repr, known))}")
    return known[name]


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    from ..physics import RECIPE

    baseline = _named_recipe("--baseline", args.baseline)
    recipe = _named_recipe("--recipe", args.recipe) or RECIPE
    import pybullet

    from .rules import machine

    load_before = os.getloadavg()
    recipes = [baseline, recipe] if baseline is not None else [recipe]
    *old, new = _timings(recipes, args)
    studies = [agreement_study(n, args.levels, args.seed, policy, args.extract, recipe)
               for n, policy in ((args.games, "legal"), (args.safe_games, "safe"), (args.longest_games, "longest"))
               if n]
    deep = [s for s in studies if s["policy"] != "legal"]
    deep_moves = sum(s["moves"] for s in deep)
    out = {
        "machine": {**machine(), "platform": platform.platform(), "pybullet_api": pybullet.getAPIVersion(),
                    "load_avg_before": load_before, "load_avg_after": os.getloadavg()},
        "recipe": recipe.name,
        "levels": args.levels,
        "tall_levels": args.tall_levels,
        **new,
        "deep_agreement": (sum(s["zwick_agreement"] * s["moves"] for s in deep) / deep_moves) if deep_moves else None,
        "agreement": studies,
    }
    if old:
        out["baseline"] = {"recipe": baseline.name, **old[0]}
        out["ratios"] = {k: new[k] / old[0][k] for k in TIMED if old[0][k]}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        _print(out, args)
    return 0


def _print(out: dict, args: argparse.Namespace) -> None:
    """The text report of :func:`run`."""
    m, preview = out["machine"], out["preview"]
    print(f"machine: {m['nproc']} CPUs ({m['cpu_model']}), load {m['load_avg_before'][0]:.1f} -> "
          f"{m['load_avg_after'][0]:.1f}; recipe {out['recipe']!r}")
    print(f"teleport move incl. settle ({args.levels} levels): median {out['teleport_move_s']:.3f} s "
          f"over {args.moves} moves (goal <= 0.25 s); CPU {out['teleport_move_cpu_s']:.3f} s")
    print(f"teleport move incl. settle ({args.tall_levels} levels): median {out['tall_teleport_move_s']:.3f} s "
          f"(goal <= 0.5 s); CPU {out['tall_teleport_move_cpu_s']:.3f} s")
    print(f"push move incl. settle: median {out['push_move_s']:.3f} s over {args.push_moves} moves; "
          f"CPU {out['push_move_cpu_s']:.3f} s")
    print(f"tap move incl. settle: median {out['tap_move_s']:.3f} s over {args.push_moves} moves; "
          f"CPU {out['tap_move_cpu_s']:.3f} s")
    print(f"simulated s per wall s at 30 frames/s, {args.tall_levels} levels: {out['sim_per_wall_30fps']:.2f} playing "
          f"moves (goal >= 1), {out['sim_per_wall_30fps_awake']:.2f} with every block awake")
    print(f"preview of all {preview['moves']} legal moves ({args.levels} levels, {preview['workers']} workers): "
          f"median {preview['wall_s']:.2f} s (goal <= 1.5 s); {preview['one_worker_s_per_move']:.3f} s per move "
          f"in one worker; as taps {preview['tap_wall_s']:.2f} s")
    if "ratios" in out:
        print(f"this recipe against {out['baseline']['recipe']!r} in the same run (new / old): "
              + ", ".join(f"{k} {v:.2f}" for k, v in out["ratios"].items()))
    for study in out["agreement"]:
        _print_study(study)
    if out["deep_agreement"] is not None:
        print(f"deep-game agreement (safe and longest games): {out['deep_agreement']:.2%} per move (goal >= 99.9 %)")


def _print_study(study: dict) -> None:
    print(f"agreement over {study['games']} {study['policy']}-move games ({study['extract']}), {study['moves']} moves "
          f"({study['wall_seconds']:.0f} s): zwick {study['zwick_agreement']:.1%}, com {study['com_agreement']:.1%}")
    for title, table in (("level left", study["per_pattern_left"]), ("height", study["per_height_band"])):
        print(f"{title:>10} {'moves':>6} {'pybullet fell':>13} {'zwick agrees':>12} {'com agrees':>10}")
        for key, row in table.items():
            print(f"{key:>10} {row['moves']:>6} {row['physics_collapse_rate']:>13.0%} "
                  f"{row['zwick_agreement']:>12.0%} {row['com_agreement']:>10.0%}")
    for d in study["disagreements"]:
        print(f"  disagree: {d['layout']} move {tuple(d['move'])}: pybullet {'fell' if d['pybullet_fell'] else 'stood'}"
              f", zwick {'fell' if d['zwick_fell'] else 'stood'}, com {'fell' if d['com_fell'] else 'stood'}"
              + (f" ({d['reason']})" if d["reason"] else ""))
