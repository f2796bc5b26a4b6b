"""The physics verdicts: what the pybullet tower must do, as functions of a recipe.

Each verdict builds towers with a :class:`~jenga_viz.physics.PhysicsRecipe`, simulates them
and returns a :class:`Verdict` (passed or not, and the figure behind it). The default test
suite asserts them for the chosen recipe; ``jenga-viz bench recipes`` runs every candidate
recipe against every verdict for the table in docs/physics.md. One definition serves both,
so the table and the tests cannot drift apart.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Callable

import numpy as np

from ..physics import RECIPE, PhysicsError, PhysicsRecipe, PhysicsTower
from ..tower import Tower

#: Com-stable tall layouts (top level first): ``n`` stripped levels under ``full`` full ones.
TALL_LAYOUTS: dict[str, str] = {
    "18 x 010 under 22 full": " ".join(["111"] * 22 + ["010"] * 18),
    "8 x 010 under 28 full": " ".join(["111"] * 28 + ["010"] * 8),
    "18 x 101 under 22 full": " ".join(["111"] * 22 + ["101"] * 18),
    "12 x 011 under 25 full": " ".join(["111"] * 25 + ["011"] * 12),
    "011/110 x 15 under 20 full": " ".join(["111"] * 20 + (["011", "110"] * 8)[:15]),
}
STAND_SECONDS = 10.0


@dataclass(frozen=True)
class Verdict:
    """One verdict's outcome: ``passed``, a one-line ``figure`` for the table, and the raw numbers."""

    name: str
    passed: bool
    figure: str
    cpu_seconds: float = 0.0
    details: dict[str, Any] = field(default_factory=dict)


def _timed(name: str, fn: Callable[[], tuple[bool, str, dict[str, Any]]]) -> Verdict:
    """Run one verdict; a tower the recipe cannot build or that blows up fails it, with the reason."""
    start = time.process_time()
    try:
        passed, figure, details = fn()
    except (ValueError, PhysicsError) as exc:
        passed, figure, details = False, f"refused: {str(exc).split(': ', 1)[-1]}", {"error": str(exc)}
    return Verdict(name, bool(passed), figure, time.process_time() - start, details)


def stand(layout: str, seed: int, seconds: float = STAND_SECONDS, recipe: PhysicsRecipe = RECIPE,
          variation: bool = True) -> dict[str, Any]:
    """Build ``layout`` and let it stand ``seconds``: ``{"stood", "drift_mm", "reason"}``.

    A layout the physics refuses to build counts as not standing, with the refusal as reason.
    """
    try:
        pt = PhysicsTower.from_layout(layout, seed=seed, variation=variation, recipe=recipe)
    except ValueError as exc:
        return {"stood": False, "drift_mm": math.nan, "reason": str(exc).split(": ", 1)[-1]}
    with pt:
        result = pt.settle(seconds, early_stop=False)
    return {"stood": not result.collapsed, "drift_mm": result.max_drift_mm, "reason": result.reason}


def tall_layout_stands(name: str, seeds: tuple[int, ...] = (0, 1, 2), recipe: PhysicsRecipe = RECIPE,
                       seconds: float = STAND_SECONDS) -> Verdict:
    """A com-stable tall layout of :data:`TALL_LAYOUTS` stands ``seconds`` on every seed."""
    def run() -> tuple[bool, str, dict[str, Any]]:
        runs = [stand(TALL_LAYOUTS[name], s, seconds, recipe) for s in seeds]
        stood = sum(r["stood"] for r in runs)
        drifts = [r["drift_mm"] for r in runs if r["stood"]]
        figure = f"{stood}/{len(runs)} stand" + (f", sway <= {max(drifts):.1f} mm" if drifts else "")
        fails = [r["reason"] for r in runs if not r["stood"]]
        if fails:
            figure += f" ({fails[0]})"
        return stood == len(runs), figure, {"runs": runs}
    return _timed(f"tall: {name}", run)


def deep_positions(count: int, levels: int = 18, moves: tuple[int, int] = (60, 85), seed: int = 0) -> list[str]:
    """``count`` layouts reached by ``moves[0]``..``moves[1]`` rules-safe random moves from ``levels`` levels.

    A random safe game that runs out of safe moves before ``moves[0]`` is skipped; one
    that ends between the bounds gives its last position.
    """
    rng = np.random.default_rng(seed)
    out: list[str] = []
    while len(out) < count:
        target = int(rng.integers(moves[0], moves[1] + 1))
        tower = Tower.initial(levels)
        played = 0
        while played < target:
            safe = tower.safe_moves()
            if not safe:
                break
            tower = tower.play(safe[int(rng.integers(len(safe)))])
            played += 1
        if played >= moves[0]:
            out.append(tower.layout())
    return out


def deep_positions_stand(count: int = 40, share: float = 0.95, recipe: PhysicsRecipe = RECIPE,
                         seconds: float = STAND_SECONDS) -> Verdict:
    """At least ``share`` of ``count`` positions of 60-85 rules-safe random moves from 18 levels stand."""
    def run() -> tuple[bool, str, dict[str, Any]]:
        layouts = deep_positions(count)
        runs = [stand(layout, i, seconds, recipe) for i, layout in enumerate(layouts)]
        stood = sum(r["stood"] for r in runs)
        heights = [len(layout.split()) for layout in layouts]
        figure = f"{stood}/{count} stand ({min(heights)}-{max(heights)} levels)"
        return stood >= share * count, figure, {"runs": runs, "heights": heights}
    return _timed(f"deep positions ({count})", run)


def untouched_stand(seconds: float = 60.0, recipe: PhysicsRecipe = RECIPE) -> Verdict:
    """An untouched 18-level tower stands ``seconds`` within 1 mm of where it was built."""
    def run() -> tuple[bool, str, dict[str, Any]]:
        with PhysicsTower.from_tower(Tower.initial(18), seed=0, recipe=recipe) as pt:
            start, _ = pt.poses()
            result = pt.settle(seconds, early_stop=False)
            end, _ = pt.poses()
        moved = float(np.linalg.norm(end - start, axis=1).max() * 1e3)
        ok = not result.collapsed and result.max_drift_mm < 1.0 and moved < 1.0
        return ok, f"drift {result.max_drift_mm:.2f} mm, end {moved:.2f} mm", {
            "drift_mm": result.max_drift_mm, "moved_mm": moved, "reason": result.reason}
    return _timed(f"18 levels untouched {seconds:.0f} s", run)


def centres_pulled_stand(recipe: PhysicsRecipe = RECIPE, seconds: float = STAND_SECONDS) -> Verdict:
    """Every centre of levels 0-15 of an 18-level tower pulled, then ``seconds`` standing."""
    def run() -> tuple[bool, str, dict[str, Any]]:
        with PhysicsTower.from_tower(Tower.initial(18), seed=0, recipe=recipe) as pt:
            for level in range(16):
                result = pt.extract((level, 1))
                if result.collapsed:
                    return False, f"fell pulling level {level} ({result.reason})", {}
            end = pt.settle(seconds, early_stop=False)
        return not end.collapsed, f"stands, sway {end.max_drift_mm:.1f} mm" if not end.collapsed else end.reason, {}
    return _timed("16 centres pulled", run)


def centre_column_stands(recipe: PhysicsRecipe = RECIPE, seconds: float = STAND_SECONDS) -> Verdict:
    """Twelve centre-only levels under six full ones stand ``seconds``."""
    def run() -> tuple[bool, str, dict[str, Any]]:
        r = stand(" ".join(["111"] * 6 + ["010"] * 12), 0, seconds, recipe)
        return r["stood"], f"stands, sway {r['drift_mm']:.1f} mm" if r["stood"] else r["reason"], r
    return _timed("12 x 010 under 6 full", run)


def lone_side_block_falls(levels: int, at: int, within: float, recipe: PhysicsRecipe = RECIPE,
                          keep: int = 0, seed: int = 0) -> dict[str, Any]:
    """Leave level ``at`` of a full ``levels``-level tower (physics ``seed``) on its side block ``keep``
    (0 or 2; the centre is pulled first, then the other side): did it fall, how fast?"""
    if keep not in (0, 2):
        raise ValueError(f"keep must be a side slot, 0 or 2, got {keep!r}")
    with PhysicsTower.from_tower(Tower.initial(levels), seed=seed, recipe=recipe) as pt:
        first = pt.extract((at, 1))
        if first.collapsed:
            return {"fell": False, "seconds": math.nan, "reason": f"the side pair fell first: {first.reason}"}
        second = pt.extract((at, 2 - keep))
    return {"fell": second.collapsed and second.sim_seconds <= within, "seconds": second.sim_seconds,
            "reason": second.reason}


#: The lone-block probe of docs/physics.md (*The cost levers*): heights, the levels left on one block
#: (first, second, middle, third from the top), either side, two physics seeds: 48 towers.
PROBE_HEIGHTS = (18, 30, 45)
PROBE_SEEDS = (0, 1)


def lone_block_probe_cases() -> list[tuple[int, int, int, int]]:
    """``(levels, at, keep, seed)`` of every tower of the lone-block probe."""
    return [(n, at, keep, seed) for n in PROBE_HEIGHTS for at in sorted({0, 1, n // 2, n - 3})
            for keep in (0, 2) for seed in PROBE_SEEDS]


def lone_block_probe(recipe: PhysicsRecipe = RECIPE) -> Verdict:
    """Every tower of :func:`lone_block_probe_cases` left on one side block falls. A settle that ends
    too soon finds such a tower at rest while the block has only begun to tip, and the sleeping tower
    then stands for ever; the four towers of :func:`lone_side_blocks_fall` did not find that cliff."""
    def run() -> tuple[bool, str, dict[str, Any]]:
        cases = lone_block_probe_cases()
        stood = [c for c in cases if not lone_side_block_falls(c[0], c[1], 1.5, recipe, keep=c[2], seed=c[3])["fell"]]
        figure = f"{len(cases) - len(stood)}/{len(cases)} fell"
        if stood:
            figure += "; stood: " + ", ".join(f"L{at} of {n} (side {keep}, seed {seed})" for n, at, keep, seed in stood[:3])
            figure += f" and {len(stood) - 3} more" if len(stood) > 3 else ""
        return not stood, figure, {"stood": stood}
    return _timed(f"lone-block probe ({len(lone_block_probe_cases())})", run)


def lone_side_blocks_fall(cases: tuple[tuple[int, int, float], ...] = ((18, 3, 0.2), (40, 0, 1.0), (40, 15, 1.0),
                                                                       (40, 30, 1.0)),
                          recipe: PhysicsRecipe = RECIPE) -> Verdict:
    """A level left on one side block topples (18 levels: level 3 within 0.2 s; 40 levels: 0, 15, 30 within 1 s)."""
    def run() -> tuple[bool, str, dict[str, Any]]:
        runs = {f"{n}/{at}": lone_side_block_falls(n, at, within, recipe) for n, at, within in cases}
        figure = ", ".join(f"L{k.split('/')[1]} of {k.split('/')[0]}: "
                           + (f"{r['seconds']:.2f} s" if r["fell"] else "stood") for k, r in runs.items())
        return all(r["fell"] for r in runs.values()), figure, runs
    return _timed("lone side block falls", run)


def emptied_level_falls(recipe: PhysicsRecipe = RECIPE) -> Verdict:
    """Pulling the centre of a centre-only level (leaving it empty) topples the tower."""
    def run() -> tuple[bool, str, dict[str, Any]]:
        with PhysicsTower.from_layout(" ".join(["111"] * 20 + ["010"] * 4 + ["111"] * 6), seed=0,
                                      recipe=recipe) as pt:
            result = pt.extract((7, 1))
        return result.collapsed, f"{'fell' if result.collapsed else 'stood'} in {result.sim_seconds:.2f} s", {
            "reason": result.reason}
    return _timed("emptied level falls", run)


def same_seed_same_poses(recipe: PhysicsRecipe = RECIPE) -> Verdict:
    """The same seed and moves give bit-identical poses; another seed does not."""
    moves = [((0, 1), "teleport"), ((4, 0), "push"), ((7, 2), "teleport")]

    def play(seed: int) -> tuple[list[tuple[bool, float, float]], np.ndarray]:
        with PhysicsTower.from_tower(Tower.initial(18), seed=seed, recipe=recipe) as pt:
            verdicts = []
            for move, mode in moves:
                if pt.tower.collapsed:
                    break
                r = pt.extract(move, mode=mode)
                verdicts.append((r.collapsed, r.peak_force_n, r.sim_seconds))
            return verdicts, np.concatenate(pt.poses(), axis=1)

    def run() -> tuple[bool, str, dict[str, Any]]:
        v1, a = play(5)
        v2, b = play(5)
        _, c = play(6)
        same = v1 == v2 and np.array_equal(a, b)
        return same and not np.array_equal(a, c), "bit-identical" if same else "differs", {}
    return _timed("same seed, same poses", run)


def push_force_follows_load(recipe: PhysicsRecipe = RECIPE) -> Verdict:
    """Pushing a side block (mean blocks) needs over twice the force at level 1 as at level 15."""
    def run() -> tuple[bool, str, dict[str, Any]]:
        forces = {}
        for level in (1, 15):
            with PhysicsTower.from_tower(Tower.initial(18), seed=0, variation=False, recipe=recipe) as pt:
                result = pt.extract((level, 0), mode="push")
                if result.collapsed:
                    return False, f"pushing level {level} toppled it ({result.reason})", {}
                forces[level] = result.peak_force_n
        return forces[1] > 2 * forces[15] > 0, f"{forces[1]:.2f} / {forces[15]:.2f} N", forces
    return _timed("push force level 1 / 15", run)


def all_verdicts(recipe: PhysicsRecipe = RECIPE, positions: int = 40,
                 stand_seconds: float = 60.0) -> list[Callable[[], Verdict]]:
    """Every verdict for ``recipe``, as picklable zero-argument calls (for a process pool)."""
    calls: list[Callable[[], Verdict]] = [
        partial(untouched_stand, stand_seconds, recipe),
        partial(centres_pulled_stand, recipe),
        partial(centre_column_stands, recipe),
        partial(lone_side_blocks_fall, recipe=recipe),
        partial(emptied_level_falls, recipe),
        partial(same_seed_same_poses, recipe),
        partial(push_force_follows_load, recipe),
    ]
    calls += [partial(tall_layout_stands, name, recipe=recipe) for name in TALL_LAYOUTS]
    calls.append(partial(deep_positions_stand, positions, recipe=recipe))
    calls.append(partial(lone_block_probe, recipe))  # last, so the cached results of the others keep their keys
    return calls
