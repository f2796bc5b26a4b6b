"""How far the top of a tall tower sinks under each step / iterations / warm-start choice.

The figures behind "Why tall towers fell" in docs/physics.md. The tower (8 x ``010`` under
28 full levels, seed 0, block variation) is built without the build's settle, then simulated
with no collapse checks; the table is how far the highest block sank in the first 0.2 real
seconds (the contacts finding their load) and then from 0.2 s to 0.7 s (the creep that goes on). Run: ``.venv/bin/python scripts/tall_tower_sinking.py``.
"""

from __future__ import annotations

import dataclasses

from jenga_viz.benchmarks.verdicts import TALL_LAYOUTS
from jenga_viz.physics import SESSION1_RECIPE, WOOD_RECIPE, PhysicsRecipe, PhysicsTower, SettleResult

LAYOUT = TALL_LAYOUTS["8 x 010 under 28 full"]
SETTLE_S, CREEP_S = 0.2, 0.5


class _Unsettled(PhysicsTower):
    """A PhysicsTower whose build skips the settle (and its refusal), so sinking can be watched."""

    _built = False

    def _settle(self, max_seconds, hand, on_frame=None, fps=30.0, early_stop=True) -> SettleResult:
        if not self._built:
            self._built = True
            self._world.rest = self._world.positions_orns()
            return SettleResult(collapsed=False, max_drift_mm=0.0)
        return super()._settle(max_seconds, hand, on_frame, fps, early_stop)


def top_sink_mm(recipe: PhysicsRecipe) -> tuple[float, float]:
    """Millimetres the highest block sinks in the first SETTLE_S after the build, then in CREEP_S more."""
    with _Unsettled.from_layout(LAYOUT, seed=0, recipe=recipe) as tower:
        built, _ = tower.poses()
        top = int(built[:, 2].argmax())
        tower.fall(SETTLE_S)
        settled, _ = tower.poses()
        tower.fall(CREEP_S)
        later, _ = tower.poses()
        return float(built[top, 2] - settled[top, 2]) * 1e3, float(settled[top, 2] - later[top, 2]) * 1e3


def main() -> None:
    rows = [
        ("240 Hz, 20 iterations, warm start 0.1 (sessions 1-2)", SESSION1_RECIPE),
        ("240 Hz, 80 iterations, warm start 0.1", dataclasses.replace(SESSION1_RECIPE, solver_iterations=80)),
        ("480 Hz, 20 iterations, warm start 0.1", dataclasses.replace(SESSION1_RECIPE, step_hz=480.0)),
        ("960 Hz, 20 iterations, warm start 0.1", dataclasses.replace(SESSION1_RECIPE, step_hz=960.0)),
        ("240 Hz, 20 iterations, warm start 0.7", dataclasses.replace(SESSION1_RECIPE, warm_start=0.7)),
        ("480 Hz, 20 iterations, warm start 0.6, no sleeping", dataclasses.replace(WOOD_RECIPE, sleeping=False)),
        ("480 Hz, 20 iterations, warm start 0.6, sleeping (wood)", WOOD_RECIPE),
    ]
    print(f"| step, iterations, warm start | top block sank, first {SETTLE_S} s | then in {CREEP_S} s more |")
    print("|---|---|---|")
    for name, recipe in rows:
        first, creep = top_sink_mm(recipe)
        print(f"| {name} | {first:.3f} mm | {creep:.3f} mm |", flush=True)


if __name__ == "__main__":
    main()
