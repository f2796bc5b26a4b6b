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
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
import pybullet as p

from .physics_preview import ExtractMode, MovePreview, check_extract_mode, preview_moves
from .tower import Move, Tower, is_whole, place_on_top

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


#: The recipe every PhysicsTower uses unless told otherwise (chosen in docs/physics.md).
RECIPE = PhysicsRecipe()
#: The recipe of sessions 1-2 (240 Hz, pybullet's warm start), kept for the study's table.
SESSION1_RECIPE = PhysicsRecipe(name="session-1", step_hz=240.0, warm_start=0.1, sleeping=False)

# --- collapse and rest thresholds (real units) ----------------------------------
TILT_DEG = 15.0  #: a block tilted more than this has fallen
DROP_M = BLOCK_MEAN[2] / 2  #: ... or dropped more than half a block height
REST_SPEED = 0.01  #: m/s: below this (and REST_SPIN) every block counts as at rest
REST_SPIN = 0.2  #: rad/s
REST_WINDOW = 0.05  #: seconds every block must stay at rest before settle stops early
MIN_SETTLE = 0.1  #: settle never stops earlier than this (a topple takes time to show)
MAX_LEVELS = 150  #: the tallest tower built (2.2 m; the record is 40 2/3 levels, far under the blow-up guard)
CHECK_SECONDS = 0.0105  #: real seconds between collapse/rest checks
MOVED_M = 0.001  #: a block that moved more than this, or tilted more than MOVED_DEG, "moved"
MOVED_DEG = 2.0
PLACE_SECONDS = 1.5  #: at most this long to settle after placing
DROP_GAP = 0.0005  #: a placed block is released this far above its support
ABSURD_M = 5.0  #: a pose farther than this from the tower's foot means the simulation blew up

# --- push (real units) ----------------------------------------------------------
PUSH_SPEED = 0.05  #: m/s, steady pusher speed along the block's long axis
#: m/s, a tap: the block flicked out in about 20 ms. Friction on the block's top face can
#: speed the tower above it up by at most mu g, so in time t it drags that part at most
#: mu g t^2 / 2 (under a millimetre here, against 30 mm and more at PUSH_SPEED); measured
#: speeds in docs/physics.md (*Moves*, the tap).
TAP_SPEED = 2.0
PUSH_MAX_FORCE = 50.0  #: N, the pusher's strength
PUSH_BEYOND = 0.004  #: m the block's centre is pushed past the tower's side before the hand takes it ...
HAND_MARGIN = 0.001  #: ... or, sooner, when its centre is this close to its support's far edge
PUSHER_SIZE = (0.012, 0.010, 0.008)  #: across, along, height (metres)
FORCE_SECONDS = 0.0105  #: the push force is averaged over this long; its peak is the peak force
# --- careful push: it stops when the tower answers (see docs/physics.md for the force limit)
CAREFUL_MOVED_M = 0.001  #: another block moved more than this from where it was ...
CAREFUL_TURN_DEG = 2.0  #: ... or turned more than this ...
CAREFUL_FORCE_N = 3.0  #: ... or the push force passed this
RETURN_MIN_M = 0.0005  #: an abandoned block pushed out farther than this is pushed back into its slot

FrameCallback = Callable[[np.ndarray, np.ndarray], None]
#: ``on_push(position, wxyz, force_n)``: the pusher's pose (real metres) and the push force.
PushCallback = Callable[[np.ndarray, np.ndarray, float], None]


class PhysicsError(RuntimeError):
    """The simulation produced a NaN, infinite or absurd pose; rebuild from the rules state."""


@dataclass(frozen=True)
class ExtractResult:
    """What one move did in the physics.

    ``collapsed`` is the physics verdict; ``rules_collapsed`` what ``Tower.play`` says.
    ``moved_blocks`` lists bodies (other than the pulled one) that moved more than 1 mm
    or tilted more than 2 degrees. ``peak_force_n`` is the peak push force (0.0 for a
    teleport). ``sim_seconds`` is real-time-equivalent simulated time. ``abandoned``: a
    careful push stopped because the tower answered (the block stays in its slot, the
    rules state is unchanged); ``pushed_mm`` is how far the block was pushed.
    ``max_displacement_mm`` is the largest displacement of any other block by the move.
    ``tapped``: a feel move whose careful push stopped, so the block was tapped out.
    """

    collapsed: bool
    moved_blocks: tuple[int, ...]
    peak_force_n: float
    sim_seconds: float
    wall_seconds: float
    rules_collapsed: bool = False
    reason: str | None = None
    placed: Move | None = None
    max_drift_mm: float = 0.0
    abandoned: bool = False
    pushed_mm: float = 0.0
    max_displacement_mm: float = 0.0
    tapped: bool = False


@dataclass(frozen=True)
class SettleResult:
    """``collapsed``; ``max_drift_mm``, the largest displacement of a block from its rest pose."""

    collapsed: bool
    max_drift_mm: float
    sim_seconds: float = 0.0
    at_rest: bool = False
    reason: str | None = None


@dataclass(frozen=True)
class _PushOutcome:
    """What the pusher did: the simulation while pushing, the peak force, how far, and why it stopped early."""

    result: SettleResult
    peak_force_n: float
    pushed_m: float
    abandoned: str | None


def _tilt_deg(quat_xyzw: tuple[float, float, float, float]) -> float:
    """Angle between a block's up axis and the world's up axis (either way up)."""
    x, y, _, _ = quat_xyzw
    cos = 1.0 - 2.0 * (x * x + y * y)  # z-z element of the rotation matrix
    return math.degrees(math.acos(min(1.0, abs(cos))))


class PhysicsTower:
    """A pybullet tower mirroring a :class:`Tower`; see the module docstring for the recipe.

    Build one with :meth:`from_tower` or :meth:`from_layout`; call :meth:`close` (or use
    it as a context manager) when done. Body ``i`` keeps its identity for the tower's
    life: the pulled block is the same body, now on top.
    """

    # construction ---------------------------------------------------------------
    def __init__(self, tower: Tower, seed: int = 0, variation: bool = True,
                 recipe: PhysicsRecipe = RECIPE) -> None:
        if not isinstance(tower, Tower):
            raise ValueError(f"PhysicsTower needs a Tower, got {type(tower).__name__}")
        if tower.collapsed:
            raise ValueError("cannot build a physics tower from a collapsed Tower: start from a standing one")
        if not isinstance(recipe, PhysicsRecipe):
            raise ValueError(f"recipe must be a PhysicsRecipe, got {type(recipe).__name__}")
        if not 1 <= len(tower.levels) <= MAX_LEVELS or any(not 0 < lv <= 0b111 for lv in tower.levels):
            raise ValueError(f"a physics tower has 1 to {MAX_LEVELS} levels of 1 to 3 blocks, got "
                             f"{len(tower.levels)} levels {tower.levels[:8]!r}{'...' if len(tower.levels) > 8 else ''}")
        if not is_whole(seed) or seed < 0:
            raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
        self._lock = threading.RLock()
        self._seed = int(seed)
        self._recipe = recipe
        self._scale = recipe.scale
        self._check_every = max(1, int(round(CHECK_SECONDS * recipe.steps_per_second)))
        self.tower = tower
        self._client = p.connect(p.DIRECT)
        try:
            self._build(tower, np.random.default_rng(self._seed), variation)
            result = self._settle(3.0, hand=None)
            if result.collapsed:
                raise ValueError(f"layout {tower.layout()!r} does not stand in the physics: {result.reason}")
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_tower(cls, tower: Tower, seed: int = 0, variation: bool = True,
                   recipe: PhysicsRecipe = RECIPE) -> "PhysicsTower":
        """A physics tower for ``tower``; ``variation=False`` makes every block the mean block."""
        return cls(tower, seed=seed, variation=variation, recipe=recipe)

    @classmethod
    def from_layout(cls, text: str, seed: int = 0, variation: bool = True,
                    stability: str = "zwick", recipe: PhysicsRecipe = RECIPE) -> "PhysicsTower":
        """From layout notation (top level first); refuses what ``Tower.from_layout`` refuses."""
        return cls(Tower.from_layout(text, stability), seed=seed, variation=variation, recipe=recipe)

    def _build(self, tower: Tower, rng: np.random.Generator, variation: bool) -> None:
        c = self._client
        r, SCALE = self._recipe, self._scale  # SCALE: world metres per real metre
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=1.0 / r.step_hz, numSolverIterations=r.solver_iterations,
                                    warmStartingFactor=r.warm_start, deterministicOverlappingPairs=1,
                                    physicsClientId=c)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self._table = p.createMultiBody(0, plane, useMaximalCoordinates=True, physicsClientId=c)
        self._wood = math.sqrt(FRICTION_WOOD)
        p.changeDynamics(self._table, -1, lateralFriction=FRICTION_TABLE / self._wood, physicsClientId=c)
        dims, masses, slots, bodies = [], [], [], []
        z = 0.0
        for level, pattern in enumerate(tower.levels):
            # Three blocks are drawn per level, present or not, so a layout's blocks do not
            # depend on which slots are empty.
            draw = rng.standard_normal((3, 4)).clip(-2, 2) * float(variation)
            level_dims = np.array(BLOCK_MEAN) + draw[:, :3] * BLOCK_SIGMA
            level_mass = MASS_MEAN + draw[:, 3] * MASS_SIGMA
            top = 0.0
            for slot in range(3):
                if not pattern >> slot & 1:
                    continue
                d = level_dims[slot]
                pos, orn = self._slot_pose(level, slot, z + d[2] / 2, d[1])
                half = (d[1] / 2, d[0] / 2, d[2] / 2)  # long axis along y before rotation
                col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[v * SCALE for v in half],
                                             physicsClientId=c)
                body = p.createMultiBody(float(level_mass[slot]), col,
                                         basePosition=[v * SCALE for v in pos], baseOrientation=orn,
                                         useMaximalCoordinates=True, physicsClientId=c)
                p.changeDynamics(body, -1, lateralFriction=self._wood, frictionAnchor=int(r.friction_anchor),
                                 activationState=self._activation(), physicsClientId=c)
                if r.sleeping:  # asleep only when slower than "at rest" (real 10 mm/s, in world units)
                    p.changeDynamics(body, -1, sleepThreshold=REST_SPEED * r.time_scale, physicsClientId=c)
                bodies.append(body)
                dims.append(d)
                masses.append(float(level_mass[slot]))
                slots.append((level, slot))
                top = max(top, d[2])
            z += top + BUILD_GAP
        # Contact ERP applies to contacts made from now on.
        p.setPhysicsEngineParameter(contactERP=r.contact_erp, frictionERP=r.friction_erp, physicsClientId=c)
        if r.split_impulse:  # a threshold above zero puts every penetration in the split pass
            p.setPhysicsEngineParameter(useSplitImpulse=1, splitImpulsePenetrationThreshold=1.0, physicsClientId=c)
        self._bodies = bodies
        self._index = {b: i for i, b in enumerate(bodies)}  # pybullet id -> body index
        self._dims = np.array(dims, dtype=float)
        self._masses = masses
        self._slots: list[Move] = slots
        self._pusher: int | None = None
        self._pusher_constraint: int | None = None
        self._rest = self._positions_orns()
        self._closed = False

    def _activation(self) -> int:
        """The activation state a block starts with: may Bullet put it to sleep?"""
        if self._recipe.sleeping:
            return p.ACTIVATION_STATE_ENABLE_SLEEPING
        return p.ACTIVATION_STATE_DISABLE_SLEEPING

    def _sleep(self) -> None:
        """A tower found at rest goes to sleep (sleeping recipes only): its leftover jitter is dropped."""
        if self._recipe.sleeping:
            c = self._client
            for b in self._bodies:
                p.resetBaseVelocity(b, (0, 0, 0), (0, 0, 0), physicsClientId=c)
                p.changeDynamics(b, -1, activationState=p.ACTIVATION_STATE_SLEEP, physicsClientId=c)

    def _wake(self) -> None:
        """Wake every block before a move or a settle (sleeping recipes only)."""
        if self._recipe.sleeping:
            for b in self._bodies:
                p.changeDynamics(b, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=self._client)

    def _slot_pose(self, level: int, slot: int, z: float, width: float) -> tuple[tuple[float, float, float], tuple]:
        """Nominal pose of a block of ``width`` in ``(level, slot)`` with its centre at height ``z``."""
        offset = (slot - 1) * (BLOCK_MEAN[1] / 2 + width / 2 + SIDE_GAP)
        if level % 2 == 0:  # even levels: long axis along y, slots across x
            return (offset, 0.0, z), (0.0, 0.0, 0.0, 1.0)
        return (0.0, offset, z), p.getQuaternionFromEuler((0.0, 0.0, math.pi / 2))

    # views ----------------------------------------------------------------------
    @property
    def block_count(self) -> int:
        """Number of bodies (blocks) in the tower; constant for its life."""
        return len(self._bodies)

    @property
    def seed(self) -> int:
        return self._seed

    @property
    def recipe(self) -> PhysicsRecipe:
        """The simulation recipe this tower was built with."""
        return self._recipe

    def block_dimensions(self) -> np.ndarray:
        """``(N, 3)`` length, width, height of each body in metres.

        In a body's own frame the width lies along x, the length along y, the height along z.
        """
        return self._dims.copy()

    def block_masses(self) -> np.ndarray:
        """``(N,)`` mass of each body in kilograms."""
        return np.array(self._masses)

    def block_slots(self) -> list[Move]:
        """The rules position ``(level, slot)`` of each body, index-aligned with :meth:`poses`."""
        with self._lock:
            return list(self._slots)

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(N, 3)`` in metres and orientations as ``(N, 4)`` wxyz quaternions."""
        with self._lock:
            self._check_open()
            pos, orn = self._positions_orns()
            return pos, orn[:, [3, 0, 1, 2]]

    def _positions_orns(self) -> tuple[np.ndarray, np.ndarray]:
        c = self._client
        pos = np.empty((len(self._bodies), 3))
        orn = np.empty((len(self._bodies), 4))
        for i, b in enumerate(self._bodies):
            x, q = p.getBasePositionAndOrientation(b, physicsClientId=c)
            pos[i] = x
            orn[i] = q
        pos /= self._scale
        if not (np.isfinite(pos).all() and np.isfinite(orn).all()) or np.abs(pos).max() > ABSURD_M:
            raise PhysicsError("the physics blew up (a block pose is not finite or absurdly far): "
                               "rebuild the PhysicsTower from its rules state")
        return pos, orn

    # simulation core ------------------------------------------------------------
    def _check(self, hand: int | None, rest_pos: np.ndarray) -> tuple[str | None, bool, float]:
        """(collapse reason or None, every block at rest, largest drift in metres)."""
        c = self._client
        n = len(self._bodies)
        pos = np.empty((n, 3))
        tilt = np.zeros(n)
        at_rest = True
        fast = (REST_SPEED * self._recipe.time_scale) ** 2  # real -> scaled: speeds times sqrt(scale)
        spin = (REST_SPIN / self._recipe.time_scale) ** 2  # spins divided by it
        for i, b in enumerate(self._bodies):
            x, q = p.getBasePositionAndOrientation(b, physicsClientId=c)
            pos[i] = x
            if i == hand:
                continue
            tilt[i] = _tilt_deg(q)
            if at_rest:
                v, w = p.getBaseVelocity(b, physicsClientId=c)
                if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > fast or w[0] * w[0] + w[1] * w[1] + w[2] * w[2] > spin:
                    at_rest = False
        if not np.isfinite(pos).all() or np.abs(pos).max() > ABSURD_M * self._scale:
            i = int(np.flatnonzero(~np.isfinite(pos).all(axis=1) | (np.abs(pos) > ABSURD_M * self._scale).any(axis=1))[0])
            raise PhysicsError(f"the physics blew up (block {i} at {tuple(pos[i])}): rebuild the PhysicsTower "
                               "from its rules state")
        delta = pos / self._scale - rest_pos
        mine = np.ones(n, dtype=bool)
        if hand is not None:
            mine[hand] = False
        drift = float(np.sqrt((delta[mine] ** 2).sum(axis=1)).max()) if mine.any() else 0.0
        drop = -delta[:, 2]
        if self._recipe.drop_from == "support":
            drop = drop - self._support_drop(drop, mine)
        reason = None
        for i in np.flatnonzero(mine):
            if tilt[i] > TILT_DEG:
                reason = f"{self._name(i)} tilted {tilt[i]:.0f} degrees"
                break
            if drop[i] > DROP_M:
                reason = f"{self._name(i)} dropped {drop[i] * 1e3:.1f} mm"
                break
        if reason is None:
            for contact in p.getContactPoints(bodyA=self._table, physicsClientId=c):
                i = self._index.get(contact[2])
                if i is not None and i != hand and self._slots[i][0] != 0:
                    reason = f"{self._name(i)} touched the table"
                    break
        return reason, at_rest, drift

    def _name(self, i: int) -> str:
        level, slot = self._slots[i]
        return f"block {i} (level {level}, slot {slot})"

    def _support_drop(self, drop: np.ndarray, mine: np.ndarray) -> np.ndarray:
        """Per block, how far the level it stands on sank (its blocks' mean drop; 0 on the table)."""
        levels = np.array([lv for lv, _ in self._slots])
        sunk = np.zeros(levels.max() + 2)
        for lv in range(levels.max() + 1):
            here = mine & (levels == lv)
            if here.any():
                sunk[lv + 1] = drop[here].mean()
        return sunk[levels]

    def _run(self, max_seconds: float, hand: int | None, on_frame: FrameCallback | None, fps: float,
             per_step: Callable[[int], bool] | None = None, early_stop: bool = True) -> tuple[SettleResult, int]:
        """Step until rest (if ``early_stop``), collapse, ``per_step`` returns True, or ``max_seconds``."""
        c = self._client
        self._wake()
        rest_pos = self._rest[0]
        max_steps = self._recipe.steps(max_seconds)
        min_steps = int(round(MIN_SETTLE * self._recipe.steps_per_second))
        window = int(round(REST_WINDOW * self._recipe.steps_per_second))
        frame_every = self._recipe.steps_per_second / fps if on_frame is not None else math.inf
        next_frame = 0.0
        rest_since: int | None = None
        reason, at_rest, drift = None, False, 0.0
        step = 0
        stop = False
        if on_frame is not None:
            on_frame(*self._frame())
            next_frame = frame_every
        while step < max_steps:
            p.stepSimulation(physicsClientId=c)
            step += 1
            if per_step is not None and per_step(step):
                stop = True
            if on_frame is not None and step >= next_frame:
                on_frame(*self._frame())
                next_frame += frame_every
            if step % self._check_every == 0 or stop or step == max_steps:
                reason, at_rest, d = self._check(hand, rest_pos)
                drift = max(drift, d)
                if reason is not None:
                    break
                if at_rest:
                    rest_since = step if rest_since is None else rest_since
                else:
                    rest_since = None
                if early_stop and rest_since is not None and step >= min_steps and step - rest_since >= window:
                    break
            if stop:
                break
        collapsed = reason is not None
        return SettleResult(collapsed, drift * 1e3, step * self._recipe.real_dt,
                            bool(at_rest and not collapsed), reason), step

    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        pos, orn = self._positions_orns()
        return pos, orn[:, [3, 0, 1, 2]]

    def _settle(self, max_seconds: float, hand: int | None, on_frame: FrameCallback | None = None,
                fps: float = 30.0, early_stop: bool = True) -> SettleResult:
        result, _ = self._run(max_seconds, hand, on_frame, fps, early_stop=early_stop)
        if not result.collapsed:
            self._rest = self._positions_orns()
            if result.at_rest:
                self._sleep()
        return result

    # public simulation ----------------------------------------------------------
    def settle(self, max_seconds: float = 2.0, on_frame: FrameCallback | None = None, fps: float = 30.0,
               early_stop: bool = True) -> SettleResult:
        """Simulate until every block is at rest, a collapse is seen, or ``max_seconds`` pass.

        At rest: every block slower than 10 mm/s and 0.2 rad/s for 0.05 s (checked after at
        least 0.1 s). Collapse: a block tilts more than 15 degrees, drops more than half a
        block height below its rest pose (the pose at the end of the last settle that
        stood), or touches the table while not on level 0. ``max_drift_mm`` is the largest
        displacement from the rest pose seen. A collapse found here sets
        ``tower.collapsed``. ``early_stop=False`` runs the full ``max_seconds``.
        """
        if not (isinstance(max_seconds, (int, float)) and math.isfinite(max_seconds) and max_seconds > 0):
            raise ValueError(f"max_seconds must be a positive number of seconds, got {max_seconds!r}")
        _check_fps(fps, on_frame=on_frame)
        with self._lock:
            self._check_open()
            result = self._settle(float(max_seconds), None, on_frame, fps, early_stop)
            if result.collapsed and not self.tower.collapsed:
                self.tower = Tower(self.tower.levels, self.tower.stability, True, f"pybullet: {result.reason}")
            return result

    def fall(self, seconds: float = 2.0, on_frame: FrameCallback | None = None, fps: float = 30.0) -> int:
        """Keep simulating for ``seconds`` with no checks and no early stop: to show a fall.

        :meth:`settle` and :meth:`extract` stop at the first sign of collapse (right for a
        verdict, too early for a picture). Returns how many frames ``on_frame`` received.
        Changes no verdict and no rules state.
        """
        if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
            raise ValueError(f"seconds must be a positive number of seconds, got {seconds!r}")
        _check_fps(fps, on_frame=on_frame)
        with self._lock:
            self._check_open()
            self._wake()
            steps = self._recipe.steps(seconds)
            frame_every = self._recipe.steps_per_second / fps
            next_frame = frame_every
            frames = 0
            for step in range(1, steps + 1):
                p.stepSimulation(physicsClientId=self._client)
                if on_frame is not None and step >= next_frame:
                    on_frame(*self._frame())
                    frames += 1
                    next_frame += frame_every
            self._positions_orns()  # the explosion guard
            return frames

    def extract(self, move: Move, mode: ExtractMode = "teleport",
                on_frame: FrameCallback | None = None, fps: float = 30.0, careful: bool = False,
                on_push: PushCallback | None = None) -> ExtractResult:
        """Pull ``move`` = ``(level, slot)`` out and place it on top, as the rules say.

        ``teleport`` (the seed's method): the block vanishes into the hand, the tower is
        simulated standing without it, then it is dropped onto the top. ``push``: a
        pusher drives the block out along its long axis at 50 mm/s while the tower reacts
        through friction, recording the peak push force; once clear the block is placed
        on top. ``tap``: the same push at :data:`TAP_SPEED` (2 m/s), a flick too quick for
        friction to drag the tower above the block along. ``feel``: a careful push, and when
        it stops, a tap from the slot it was put back in (a skilled player's feel, then flick;
        the result says ``tapped``). ``careful=True`` (push only) stops
        as soon as the tower answers: another block moved more than 1 mm or turned more than
        2 degrees, or the force passed :data:`CAREFUL_FORCE_N`; the block is put back in its
        slot, the rules state does not change and the result says ``abandoned``. ``on_frame(positions, wxyz)``
        is called every ``1/fps`` simulated seconds; during a push ``on_push(position,
        wxyz, force_n)`` gets the pusher's pose and the force at the same times.
        Illegal moves raise ``ValueError`` and change nothing.
        """
        check_extract_mode(mode, careful)
        _check_fps(fps, on_frame=on_frame, on_push=on_push)
        with self._lock:
            self._check_open()
            why = self.tower.forbidden_reason(move)
            if why is not None:
                raise ValueError(f"illegal move {move!r}: {why}")
            if mode == "feel":
                return self._feel(move, on_frame, fps, on_push)
            level, slot = int(move[0]), int(move[1])
            start = time.perf_counter()
            rules_collapsed = self.tower.play((level, slot)).collapsed
            index = self._slots.index((level, slot))
            before = self._rest[0].copy(), self._rest[1].copy()
            removed = list(self.tower.levels)
            removed[level] &= ~(1 << slot)
            if mode != "teleport":  # push or tap (feel is played by _feel)
                speed = TAP_SPEED if mode == "tap" else PUSH_SPEED
                push = self._push(index, on_frame, fps, careful, on_push, speed=speed)
            else:
                push = _PushOutcome(SettleResult(False, 0.0), 0.0, 0.0, None)
            hold = push.result
            sim, drift = hold.sim_seconds, hold.max_drift_mm
            if hold.collapsed:
                self.tower = Tower(tuple(removed), self.tower.stability, True, f"pybullet: {hold.reason}")
                return self._result(True, index, before, push, sim, start, rules_collapsed, hold.reason, None, drift)
            if push.abandoned is not None:
                # The tower answered. The official rules: a block moved out of place is put
                # back before another is tried; so the block is pushed back into its slot from
                # its other end (carefully: it stops there too if the tower answers), and the
                # tower settles.
                if push.pushed_m > RETURN_MIN_M:
                    back = self._push(index, on_frame, fps, careful=True, on_push=on_push,
                                      back_by=push.pushed_m).result
                    sim, drift = sim + back.sim_seconds, max(drift, back.max_drift_mm)
                    if back.collapsed:
                        self.tower = Tower(self.tower.levels, self.tower.stability, True, f"pybullet: {back.reason}")
                        return self._result(True, index, before, push, sim, start, rules_collapsed, back.reason,
                                            None, drift, abandoned=True)
                after = self._settle(PLACE_SECONDS, None, on_frame, fps)
                if after.collapsed:
                    self.tower = Tower(self.tower.levels, self.tower.stability, True, f"pybullet: {after.reason}")
                return self._result(after.collapsed, index, before, push, sim + after.sim_seconds, start,
                                    rules_collapsed, after.reason if after.collapsed else push.abandoned, None,
                                    max(drift, after.max_drift_mm), abandoned=True)
            placed_levels, placed = place_on_top(removed)
            self._place(index, placed, placed_levels)
            after = self._settle(PLACE_SECONDS, None, on_frame, fps)
            self.tower = Tower(tuple(placed_levels), self.tower.stability, after.collapsed,
                               f"pybullet: {after.reason}" if after.collapsed else None)
            return self._result(after.collapsed, index, before, push, sim + after.sim_seconds, start,
                                rules_collapsed, after.reason, placed, max(drift, after.max_drift_mm))

    def _result(self, collapsed: bool, index: int, before: tuple[np.ndarray, np.ndarray], push: "_PushOutcome",
                sim: float, start: float, rules_collapsed: bool, reason: str | None, placed: Move | None,
                drift: float, abandoned: bool = False) -> ExtractResult:
        moved, displaced = self._moved_since(before, index)
        return ExtractResult(collapsed, moved, float(push.peak_force_n), sim,
                             time.perf_counter() - start, rules_collapsed, reason, placed, drift,
                             abandoned, push.pushed_m * 1e3, displaced)

    def _moved_since(self, before: tuple[np.ndarray, np.ndarray], index: int) -> tuple[tuple[int, ...], float]:
        """The bodies other than ``index`` that moved or turned since the poses ``before``, and the largest move (mm)."""
        pos, orn = self._positions_orns()
        others = np.arange(len(self._bodies)) != index
        dist = np.linalg.norm(pos - before[0], axis=1)
        dot = np.minimum(1.0, np.abs((orn * before[1]).sum(axis=1)))
        angle = np.degrees(2 * np.arccos(dot))
        moved = np.flatnonzero(others & ((dist > MOVED_M) | (angle > MOVED_DEG)))
        displaced = float(dist[others].max() * 1e3) if others.any() else 0.0
        return tuple(int(i) for i in moved), displaced

    def _feel(self, move: Move, on_frame: FrameCallback | None, fps: float,
              on_push: PushCallback | None) -> ExtractResult:
        """``mode="feel"``: a careful push; when the tower answers, the block is put back in its
        slot (as after any careful push that stops) and tapped out from there. The result
        covers both: the larger force, the time and distance of both, and what moved since
        before the push. (Tapping from where the push stopped, without putting it back, was
        measured and dropped: 5.9 mm of displacement against 2.7 mm, docs/physics.md.)"""
        index = self._slots.index((int(move[0]), int(move[1])))
        before = self._rest[0].copy(), self._rest[1].copy()
        felt = self.extract(move, "push", on_frame, fps, careful=True, on_push=on_push)
        if not felt.abandoned or felt.collapsed:
            return felt
        tapped = self.extract(move, "tap", on_frame, fps, on_push=on_push)
        moved, displaced = self._moved_since(before, index)
        return dataclasses.replace(
            tapped, moved_blocks=moved, max_displacement_mm=displaced, tapped=True,
            peak_force_n=max(felt.peak_force_n, tapped.peak_force_n),
            sim_seconds=felt.sim_seconds + tapped.sim_seconds, wall_seconds=felt.wall_seconds + tapped.wall_seconds,
            max_drift_mm=max(felt.max_drift_mm, tapped.max_drift_mm), pushed_mm=felt.pushed_mm + tapped.pushed_mm)

    # moving blocks ----------------------------------------------------------------
    def _place(self, index: int, target: Move, placed_levels: tuple[int, ...]) -> None:
        """Drop body ``index`` into ``target`` on top of the tower, where the tower actually is.

        The tower creeps and leans a little (a millimetre or two after many moves), so the
        block is laid over the real centre of the level below, beside its real neighbour,
        rather than at the nominal position (which could land it overlapping a neighbour).
        """
        c = self._client
        b = self._bodies[index]
        level, slot = target
        pos, orns = self._positions_orns()
        below = [i for i, (lv, _) in enumerate(self._slots) if lv == level - 1 and i != index]
        beside = {s: i for i, (lv, s) in enumerate(self._slots) if lv == level and i != index}
        base = max((pos[i, 2] + self._dims[i, 2] / 2 for i in below), default=0.0)
        width = self._dims[index, 1]
        across = 0 if level % 2 == 0 else 1  # the horizontal axis the slots of this level run along
        # Centre of the tower under the new block: each block below, less its nominal offset
        # ("local"), or the tower's axis, where it was built ("axis").
        centre = np.zeros(2)
        if below and self._recipe.placement == "local":
            for i in below:
                nominal, _ = self._slot_pose(level - 1, self._slots[i][1], 0.0, self._dims[i, 1])
                centre += pos[i, :2] - np.array(nominal[:2])
            centre /= len(below)
        xyz, orn = self._slot_pose(level, slot, base + DROP_GAP + self._dims[index, 2] / 2, width)
        xyz = [xyz[0] + centre[0], xyz[1] + centre[1], xyz[2]]
        for side, sign in ((slot - 1, 1.0), (slot + 1, -1.0)):  # next to a neighbour, if there is one
            n = beside.get(side)
            if n is not None:
                xyz[across] = pos[n, across] + sign * (self._half_width(n, level, orns[n]) + width / 2 + SIDE_GAP)
                break
        xyz = tuple(float(v) for v in xyz)
        p.resetBasePositionAndOrientation(b, [v * self._scale for v in xyz], orn, physicsClientId=c)
        p.resetBaseVelocity(b, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        p.changeDynamics(b, -1, mass=self._masses[index], physicsClientId=c)
        p.setCollisionFilterGroupMask(b, -1, 1, -1, physicsClientId=c)
        self._slots[index] = target
        # the placed block's rest pose is where it was released
        rest_pos, rest_orn = self._rest
        rest_pos[index] = xyz
        rest_orn[index] = orn

    def _half_width(self, body: int, level: int, orn: np.ndarray) -> float:
        """Half the width body ``body`` (of ``level``) really takes across its level, turned as it is.

        A block turned by an angle d about the vertical reaches ``w/2 cos d + L/2 sin d``
        across the level: a neighbour turned 2 degrees by earlier pushes sticks out 1.3 mm
        at its ends, and a block laid 0.5 mm beside its nominal side would land in it and
        be shot sideways.
        """
        _, nominal = self._slot_pose(level, 0, 0.0, self._dims[body, 1])
        qx, qy, qz, qw = (float(v) for v in orn)
        nx, ny, nz, nw = nominal
        dot = min(1.0, abs(qx * nx + qy * ny + qz * nz + qw * nw))
        turn = 2.0 * math.acos(dot)
        turn = min(turn, math.pi - turn)  # a box turned half a turn is the same box
        length, width = float(self._dims[body, 0]), float(self._dims[body, 1])
        return width / 2 * math.cos(turn) + length / 2 * math.sin(turn)

    def _push(self, index: int, on_frame: FrameCallback | None, fps: float, careful: bool = False,
              on_push: PushCallback | None = None, back_by: float | None = None,
              speed: float = PUSH_SPEED) -> "_PushOutcome":
        """Push body ``index`` out along its long axis at ``speed`` m/s (see :meth:`extract`) and retract the pusher.

        ``back_by``: instead push it back into its slot by that many metres, from its other
        end (after an abandoned careful push; never taken by the hand). The caller makes that
        careful too: a careful player stops putting a block back when the tower answers.
        """
        c = self._client
        b = self._bodies[index]
        pos, orn = self._positions_orns()
        start = pos[index].copy()
        level = self._slots[index][0]
        axis = np.array([0.0, 1.0, 0.0]) if level % 2 == 0 else np.array([1.0, 0.0, 0.0])
        if back_by is not None:
            axis = -axis
        length = self._dims[index, 0]
        pusher, cid = self._make_pusher()
        p.setCollisionFilterPair(pusher, b, -1, -1, 1, physicsClientId=c)
        yaw = 0.0 if level % 2 == 0 else math.pi / 2
        porn = p.getQuaternionFromEuler((0, 0, yaw))
        begin = start - axis * (length / 2 + PUSHER_SIZE[1] / 2 + 0.0002)
        p.resetBasePositionAndOrientation(pusher, begin * self._scale, porn, physicsClientId=c)
        p.resetBaseVelocity(pusher, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        distance = self._hand_takes_at(index, pos, orn, axis) if back_by is None else back_by
        r = self._recipe
        per_step = speed * r.real_dt
        total_steps = int(math.ceil((distance + 0.002) / per_step))  # the pusher lags its target a little
        grace = r.steps(0.1)
        window = r.steps(FORCE_SECONDS)
        frame_every = r.steps_per_second / fps
        others = np.arange(len(self._bodies)) != index
        forces: list[float] = []
        state = {"peak": 0.0, "moved": 0.0, "abandoned": None, "next_frame": 0.0, "force": 0.0}

        def drive(step: int) -> bool:
            target = begin + axis * per_step * min(step, total_steps)
            p.changeConstraint(cid, jointChildPivot=(target * self._scale).tolist(), jointChildFrameOrientation=porn,
                               maxForce=PUSH_MAX_FORCE, physicsClientId=c)
            forces.append(sum(cp[9] for cp in p.getContactPoints(pusher, b, physicsClientId=c)))
            state["force"] = force = sum(forces[-window:]) / len(forces[-window:])
            if len(forces) >= window:
                state["peak"] = max(state["peak"], force)
            x, _ = p.getBasePositionAndOrientation(b, physicsClientId=c)
            state["moved"] = moved = float(np.dot(np.array(x) / self._scale - start, axis))
            if on_push is not None and step >= state["next_frame"]:
                at, q = p.getBasePositionAndOrientation(pusher, physicsClientId=c)
                on_push(np.array(at) / self._scale, np.array([q[3], q[0], q[1], q[2]]), force)
                state["next_frame"] += frame_every
            if careful and step % self._check_every == 0:
                why = self._tower_answers(others, pos, orn, force if len(forces) >= window else 0.0)
                if why is not None:
                    state["abandoned"] = f"stopped after {max(moved, 0.0) * 1e3:.0f} mm at {force:.1f} N: {why}"
                    return True
            # Out far enough (or back in place), or the pusher reached its end and the block
            # lags (jammed or turned): either way the push ends now.
            return moved >= distance or step >= total_steps + grace

        drive(0)
        result, _ = self._run((total_steps + grace + 1) * r.real_dt, index, on_frame, fps, per_step=drive,
                              early_stop=False)
        if on_push is not None:  # where the push ended: a tap is over before its second frame
            at, q = p.getBasePositionAndOrientation(pusher, physicsClientId=c)
            on_push(np.array(at) / self._scale, np.array([q[3], q[0], q[1], q[2]]), state["force"])
        # The pusher goes back out of the way (a careful player's finger comes off the block).
        p.setCollisionFilterPair(pusher, b, -1, -1, 0, physicsClientId=c)
        p.resetBasePositionAndOrientation(pusher, (0, 0, -10 * self._scale), porn, physicsClientId=c)
        p.changeConstraint(cid, jointChildPivot=(0, 0, -10 * self._scale), maxForce=PUSH_MAX_FORCE, physicsClientId=c)
        return _PushOutcome(result, state["peak"], max(state["moved"], 0.0), state["abandoned"])

    def _hand_takes_at(self, index: int, pos: np.ndarray, orn: np.ndarray, axis: np.ndarray) -> float:
        """How far body ``index`` is pushed along ``axis`` before the hand takes it.

        A pushed block tips once its centre passes the far edge of what it stands on: past
        the tower's side over a full level, but after only half a block's width over a
        centre-only one. A player takes the block from the other side before that, so the
        hand takes it :data:`HAND_MARGIN` short of that edge (and never later than
        :data:`PUSH_BEYOND` past the tower's side; on the table, there).
        """
        level = self._slots[index][0]
        beyond_side = float(self._dims[index, 0]) / 2 + PUSH_BEYOND
        below = [i for i, (lv, _) in enumerate(self._slots) if lv == level - 1 and i != index]
        if not below:
            return beyond_side
        centre = float(pos[index] @ axis)
        edge = max(float(pos[i] @ axis) + self._half_width(i, level - 1, orn[i]) for i in below)
        return min(beyond_side, max(edge - centre - HAND_MARGIN, 0.0))

    def _tower_answers(self, others: np.ndarray, pos0: np.ndarray, orn0: np.ndarray, force: float) -> str | None:
        """Why a careful push stops now (another block moved or turned, or the force climbed), or None."""
        if force > CAREFUL_FORCE_N:
            return f"the force passed {CAREFUL_FORCE_N:.1f} N"
        pos, orn = self._positions_orns()
        dist = np.linalg.norm(pos - pos0, axis=1)
        dot = np.minimum(1.0, np.abs((orn * orn0).sum(axis=1)))
        turn = np.degrees(2 * np.arccos(dot))
        moved = np.flatnonzero(others & (dist > CAREFUL_MOVED_M))
        if len(moved):
            i = int(moved[np.argmax(dist[moved])])
            return f"{self._name(i)} moved {dist[i] * 1e3:.1f} mm"
        turned = np.flatnonzero(others & (turn > CAREFUL_TURN_DEG))
        if len(turned):
            i = int(turned[np.argmax(turn[turned])])
            return f"{self._name(i)} turned {turn[i]:.1f} degrees"
        return None

    def _make_pusher(self) -> tuple[int, int]:
        """The fingertip body and the constraint that drives it (made on the first push)."""
        c = self._client
        if self._pusher is None:
            half = [v / 2 * self._scale for v in PUSHER_SIZE]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
            # A one-body multibody: pybullet cannot pin a maximal-coordinate body to the world.
            self._pusher = p.createMultiBody(0.1, col, basePosition=(0, 0, -10 * self._scale), physicsClientId=c)
            p.setCollisionFilterGroupMask(self._pusher, -1, 0, 0, physicsClientId=c)
            # A fingertip pushes, it does not drag.
            p.changeDynamics(self._pusher, -1, lateralFriction=0.0, physicsClientId=c)
            self._pusher_constraint = p.createConstraint(self._pusher, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0),
                                                         (0, 0, 0), (0, 0, -10 * self._scale), physicsClientId=c)
        return self._pusher, self._pusher_constraint

    # preview ----------------------------------------------------------------------
    def preview(self, moves: list[Move] | None = None, mode: ExtractMode = "teleport",
                careful: bool = False, workers: int | None = None,
                on_result: Callable[[Move, MovePreview], None] | None = None,
                cancelled: Callable[[], bool] | None = None, nice: int = 0) -> dict[Move, MovePreview]:
        """What each move would do, played from the current state in a copy of the world.

        ``moves=None`` previews every legal move (the toppling ones included). Each move is
        played exactly as :meth:`extract` would play it, in a forked copy of this process,
        so the verdict is the one the move will get; this tower is never stepped, and its
        poses and every later result stay bit-identical to a twin that never previewed.
        ``workers`` processes (default: one per core) share the moves; ``on_result(move,
        preview)`` is called as each arrives; when ``cancelled()`` (asked after each) says True,
        the previews so far are returned (the rest are dropped). ``nice`` (0-19) lowers the workers'
        priority by that much. An illegal move, or a collapsed or closed tower, raises ``ValueError``
        and changes nothing. See :mod:`jenga_viz.physics_preview`.
        """
        check_extract_mode(mode, careful)
        with self._lock:
            self._check_open()
            if self.tower.collapsed:
                raise ValueError("the tower has collapsed: there is nothing to preview")
            _check_callbacks(on_result=on_result)
            if moves is None:
                moves = self.tower.legal_moves()
            elif not isinstance(moves, (list, tuple)):
                raise ValueError(f"moves must be a list of (level, slot) pairs or None, got {type(moves).__name__}")
            else:
                for m in moves:
                    why = self.tower.forbidden_reason(m)
                    if why is not None:
                        raise ValueError(f"illegal move {m!r}: {why}")
                moves = [(int(m[0]), int(m[1])) for m in moves]
            return preview_moves(self, list(dict.fromkeys(moves)), mode, careful, workers, on_result, cancelled, nice)

    # lifetime -------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("this PhysicsTower is closed: build a new one")

    def close(self) -> None:
        """Disconnect the pybullet client; the tower is unusable afterwards."""
        with self._lock:
            if getattr(self, "_closed", False):
                return
            self._closed = True
            try:
                p.disconnect(physicsClientId=self._client)
            except p.error:
                pass

    def __enter__(self) -> "PhysicsTower":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


def _check_fps(fps: float, **callbacks: object) -> None:
    """``fps`` is a positive number and each named callback is None or callable (checked before
    anything moves, so a bad argument leaves the tower as it was)."""
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number of frames per second, got {fps!r}")
    _check_callbacks(**callbacks)


def _check_callbacks(**callbacks: object) -> None:
    """Each named callback is None or callable."""
    for name, fn in callbacks.items():
        if fn is not None and not callable(fn):
            raise ValueError(f"{name} must be a function or None, got {type(fn).__name__}")
