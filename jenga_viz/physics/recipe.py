"""The physics recipe: the measured wooden block, the simulation levers, and the collapse and rest thresholds.

Every number here is in real units (metres, kilograms, seconds of real time); the world
built from them is ``scale`` times larger (see :class:`PhysicsRecipe`). Why each value:
docs/physics.md (*The recipe, and why*).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

# --- block statistics (real units) ----------------------------------------------
BLOCK_MEAN = (0.07477, 0.02505, 0.01464)  #: length, width, height in metres
BLOCK_SIGMA = (0.00024, 0.00023, 0.00004)
MASS_MEAN = 0.0129  #: kg
MASS_SIGMA = 0.0021
SIDE_GAP = 0.0005  #: gap between neighbouring blocks of a level, metres
BUILD_GAP = 0.0  #: vertical gap between levels when the tower is built
FRICTION_WOOD = 0.45  #: block on block
FRICTION_TABLE = 0.5  #: block on table


# --- simulation recipe ----------------------------------------------------------
@dataclass(frozen=True)
class SettleRule:
    """When a settle ends: rest read by ``rest_by`` for ``rest_window`` seconds, never before
    ``min_settle`` (see :class:`PhysicsRecipe`)."""

    rest_by: Literal["speed", "motion", "window"] = "speed"
    min_settle: float = 0.1
    rest_window: float = 0.05


@dataclass(frozen=True)
class PhysicsRecipe:
    """How the pybullet world is set up and judged: every field is a lever measured in docs/physics.md.

    ``scale``: world lengths are ``scale`` times real, g and masses unchanged (statics
    unchanged, motion ``sqrt(scale)`` times slower). ``step_hz``: steps per simulated
    second of the scaled world. ``warm_start``: the share of last step's contact impulses
    the solver starts from (pybullet's default is 0.1; a tall stack needs most of it, or
    each step re-learns the weight it carries and the contacts sink). ``drop_from``: a
    block "dropped" when it sank more than half a block below its rest pose (``"rest"``)
    or below its rest pose less the sinking of the level it stands on (``"support"``).
    ``placement``: the pulled block is laid over the real centre of the level below
    (``"local"``) or over the tower's axis (``"axis"``). ``sleeping``: Bullet puts a
    tower at rest to sleep (every move wakes it). ``split_impulse``: penetration is corrected
    in a pass of its own that adds no velocity (Bullet's split impulse, for every contact).

    Levers of cost rather than of the solution (None: Bullet's default, nothing set):
    ``contact_processing_threshold`` (real metres): a contact point farther apart than this
    gets no solver rows (Bullet's default is effectively infinite: every point within the
    contact breaking threshold, about 0.8 mm here, gets rows). ``solver_residual_threshold``:
    the solver stops iterating once the largest correction is below it (default 1e-7).
    ``contact_breaking_threshold``: Bullet's factor of a body's size within which contact
    points are kept (default 0.02). ``collision_margin`` (real metres): the boxes' margin
    (pybullet's default 0.1 mm here; a box keeps its size).

    The settle (see :meth:`~jenga_viz.physics.world.World.run`): a move's simulation ends
    once every block has been at rest for ``rest_window`` seconds, and never before
    ``min_settle``. ``rest_by="speed"``: at rest means every block's velocity, read at each
    check, is below :data:`REST_SPEED` and :data:`REST_SPIN`; ``"motion"``: every block
    moved and turned less since the last check than those speeds allow in that time;
    ``"window"``: no block left the ball those speeds cover in :data:`REST_BALL_SECONDS`
    around where it was when the window began (however it jittered inside it). Each
    step the solver leaves a residue of about g dt (6.5 mm/s here) in a loaded block's
    velocity that never becomes motion, so a velocity read can say "moving" of a tower that
    stands still; the motion it makes cannot. ``teleport_settle``: the rule of the settle after
    a teleport (None: the same as every other settle's).
    """

    name: str = "wood"
    scale: float = 10.0
    step_hz: float = 480.0
    solver_iterations: int = 20
    warm_start: float = 0.6
    contact_erp: float = 0.5
    friction_erp: float = 0.5
    friction_anchor: bool = True
    split_impulse: bool = False
    drop_from: Literal["rest", "support"] = "rest"
    placement: Literal["local", "axis"] = "local"
    sleeping: bool = True
    contact_processing_threshold: float | None = None
    solver_residual_threshold: float | None = None
    contact_breaking_threshold: float | None = None
    collision_margin: float | None = None
    min_settle: float = 0.1
    rest_window: float = 0.05
    rest_by: Literal["speed", "motion", "window"] = "speed"
    teleport_settle: SettleRule | None = None

    @property
    def settle_rule(self) -> SettleRule:
        """The rule of every settle but a teleport's (when ``teleport_settle`` is set)."""
        return SettleRule(self.rest_by, self.min_settle, self.rest_window)

    @property
    def time_scale(self) -> float:
        """Scaled-world seconds per real second."""
        return math.sqrt(self.scale)

    @property
    def steps_per_second(self) -> float:
        """Steps per real second."""
        return self.step_hz * self.time_scale

    @property
    def real_dt(self) -> float:
        """Real seconds per step."""
        return 1.0 / self.steps_per_second

    def steps(self, seconds: float) -> int:
        """Steps in ``seconds`` of real time (at least one)."""
        return max(1, int(round(seconds * self.steps_per_second)))


#: "wood" as chosen on 16 Dec 2026 (docs/physics.md): 480 Hz, warm start 0.6, sleeping, and a
#: settle that reads rest from velocities, from 0.1 s on, over 0.05 s windows.
WOOD_RECIPE = PhysicsRecipe()
#: The recipe every PhysicsTower uses unless told otherwise: wood, with a settle after a teleport
#: that reads rest from motion over 15 ms windows from 0.03 s on (docs/physics.md, *The cost levers*).
RECIPE = dataclasses.replace(WOOD_RECIPE, name="wood + quickest teleport settle",
                             teleport_settle=SettleRule("window", 0.03, 0.015))
#: The recipe of sessions 1-2 (240 Hz, pybullet's warm start), kept for the study's table.
SESSION1_RECIPE = PhysicsRecipe(name="session-1", step_hz=240.0, warm_start=0.1, sleeping=False)

# --- collapse and rest thresholds (real units) ----------------------------------
TILT_DEG = 15.0  #: a block tilted more than this has fallen
DROP_M = BLOCK_MEAN[2] / 2  #: ... or dropped more than half a block height
REST_SPEED = 0.01  #: m/s: below this (and REST_SPIN) every block counts as at rest
REST_SPIN = 0.2  #: rad/s
#: The ``"window"`` rest rule: a block at rest stays within the distance (and turn) these speeds
#: cover in this time (0.5 mm, 0.01 rad) of where it was when the rest window began.
REST_BALL_SECONDS = 0.05
REST_WINDOW = RECIPE.rest_window  #: seconds every block must stay at rest before settle stops early
MIN_SETTLE = RECIPE.min_settle  #: settle never stops earlier than this (a topple takes time to show)
MAX_LEVELS = 150  #: the tallest tower built (2.2 m; the record is 40 2/3 levels, far under the blow-up guard)
CHECK_SECONDS = 0.0105  #: real seconds between collapse/rest checks
#: A block that moved more than this, or turned more than MOVED_DEG, "moved": in a move's
#: result, and for a careful push, the sign that the tower answered.
MOVED_M = 0.001
MOVED_DEG = 2.0
PLACE_SECONDS = 1.5  #: at most this long to settle after placing
DROP_GAP = 0.0005  #: a placed block is released this far above its support
ABSURD_M = 5.0  #: a pose farther than this from the tower's foot means the simulation blew up
