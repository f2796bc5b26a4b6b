"""A pybullet mirror of one :class:`~jenga_viz.tower.Tower`: a wooden tower that stands, wobbles and falls.

The rules (which moves are legal, where a pulled block goes) come from ``Tower``; the
physics only decides whether the tower stood. ``PhysicsTower.tower`` is the rules state
kept in step with the bodies, its ``collapsed`` flag set by the physics verdict.

Recipe (measurements and reasons in ``docs/physics.md``):

* **Blocks** from measured Jenga statistics (mean 74.77 x 25.05 x 14.64 mm, 12.9 g) with
  seeded per-block variation (sigma 0.24 / 0.23 / 0.04 mm, 2.1 g, clipped at 2 sigma);
  blocks of a level lie side by side with a 0.5 mm gap. Wood on wood friction 0.45,
  block on table 0.5 (Bullet multiplies the two bodies' coefficients, so each body gets
  the square root). A plane is the table.
* **A 10x world with g unchanged.** Lengths are multiplied by ``SCALE`` = 10, masses and
  g are not: statics (which tower stands) are unchanged, motion runs ``sqrt(10)`` times
  slower, so a 480 Hz step is a 0.66 ms step of the real tower, and Bullet's fixed
  tolerances become ten times smaller relative to a block. Everything this module
  returns is in real units: metres, seconds of real time, newtons.
* **Contacts**: rigid bodies in maximal coordinates, ``frictionAnchor`` on, contact and
  friction ERP 0.5, 20 solver iterations, warm start 0.6 (a tall stack carries its load
  from step to step), deterministic pair ordering. A tower at rest sleeps; every move
  wakes it. The recipe (:data:`RECIPE`) and why: docs/physics.md.
* **Moves**: ``teleport`` (the seed's), ``push`` (a fingertip slides the block out at
  50 mm/s, and can stop carefully when the tower answers) and ``tap`` (the same fingertip
  at 2 m/s: too quick for friction to drag the blocks above along).

Collapse (see :meth:`PhysicsTower.settle`): a block other than the one in hand tilts more
than ``TILT_DEG`` (15 degrees), drops more than half a block height below its rest pose,
or touches the table while not on level 0.

Threads: a ``PhysicsTower`` belongs to one owner thread. Every public method takes the
tower's lock, so a call from a second thread waits until the running one finishes; calls
never interleave. ``on_frame`` callbacks run on the calling thread while the lock is held
(they may call :meth:`poses`, but must not hand the tower to another thread).

Determinism: each tower has its own ``p.DIRECT`` client, fixed step counts and seeded
variation, and nothing depends on wall-clock time, so the same seed and moves give the
same verdicts and poses bit for bit (on the same machine and pybullet build).

The package, one room a job: :mod:`.recipe` (the measured block, the simulation levers and
the collapse and rest thresholds), :mod:`.world` (the pybullet world of one tower: its build,
poses, and the step loop that reaches every verdict), :mod:`.hand` (the fingertip that pushes
a block, and the placement of a pulled block on top) and :mod:`.moves` (:class:`PhysicsTower`:
the rules' moves played in that world, with the rules state kept in step).
"""

from ..physics_preview import ExtractMode, MovePreview
from .hand import (CAREFUL_FORCE_N, FORCE_SECONDS, HAND_MARGIN, PUSH_BEYOND, PUSH_MAX_FORCE, PUSH_SPEED,
                   PUSHER_SIZE, RETURN_MIN_M, TAP_SPEED, PushCallback)
from .moves import ExtractResult, PhysicsTower
from .recipe import (ABSURD_M, BLOCK_MEAN, BLOCK_SIGMA, BUILD_GAP, CHECK_SECONDS, DROP_GAP, DROP_M, FRICTION_TABLE,
                     FRICTION_WOOD, MASS_MEAN, MASS_SIGMA, MAX_LEVELS, MIN_SETTLE, MOVED_DEG, MOVED_M,
                     PLACE_SECONDS, RECIPE, REST_BALL_SECONDS, REST_SPEED, REST_SPIN, REST_WINDOW, SESSION1_RECIPE,
                     SIDE_GAP, TILT_DEG, WOOD_RECIPE, PhysicsRecipe, SettleRule)
from .world import FrameCallback, PhysicsError, SettleResult

__all__ = [
    "PhysicsTower", "PhysicsRecipe", "SettleRule", "RECIPE", "WOOD_RECIPE", "SESSION1_RECIPE", "PhysicsError", "ExtractResult", "SettleResult",
    "MovePreview", "ExtractMode", "FrameCallback", "PushCallback",
    "BLOCK_MEAN", "BLOCK_SIGMA", "MASS_MEAN", "MASS_SIGMA", "SIDE_GAP", "BUILD_GAP", "FRICTION_WOOD",
    "FRICTION_TABLE", "TILT_DEG", "DROP_M", "REST_SPEED", "REST_SPIN", "REST_BALL_SECONDS", "REST_WINDOW", "MIN_SETTLE", "MAX_LEVELS",
    "CHECK_SECONDS", "MOVED_M", "MOVED_DEG", "PLACE_SECONDS", "DROP_GAP", "ABSURD_M",
    "PUSH_SPEED", "TAP_SPEED", "PUSH_MAX_FORCE", "PUSH_BEYOND", "HAND_MARGIN", "PUSHER_SIZE", "FORCE_SECONDS",
    "CAREFUL_FORCE_N", "RETURN_MIN_M",
]
