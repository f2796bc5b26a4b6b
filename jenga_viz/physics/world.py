"""The pybullet world of one tower: the build, the poses, and the step loop that judges collapse and rest.

A :class:`World` owns one ``p.DIRECT`` client: the table, one body per block (body ``i``
keeps its identity for the tower's life) and each block's rules slot. Its step loop
(:meth:`World.run`) is the one place a verdict is reached: collapse (a block tilted,
dropped or on the table) or rest (every block slow for a while). It knows nothing of
moves; :mod:`.hand` pushes and places blocks in it, :mod:`.moves` plays the rules' moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pybullet as p

from ..tower import Move
from .recipe import (ABSURD_M, BLOCK_MEAN, BLOCK_SIGMA, BUILD_GAP, CHECK_SECONDS, DROP_M, FRICTION_TABLE,
                     FRICTION_WOOD, MASS_MEAN, MASS_SIGMA, MOVED_DEG, MOVED_M, REST_BALL_SECONDS, REST_SPEED,
                     REST_SPIN, SIDE_GAP, TILT_DEG, PhysicsRecipe, SettleRule)

FrameCallback = Callable[[np.ndarray, np.ndarray], None]


class PhysicsError(RuntimeError):
    """The simulation produced a NaN, infinite or absurd pose; rebuild from the rules state."""


@dataclass(frozen=True)
class SettleResult:
    """``collapsed``; ``max_drift_mm``, the largest displacement of a block from its rest pose."""

    collapsed: bool
    max_drift_mm: float
    sim_seconds: float = 0.0
    at_rest: bool = False
    reason: str | None = None


@dataclass(frozen=True)
class _Poses:
    """Every body's world pose (world units, xyzw quaternions) at a step of a run."""

    pos: np.ndarray
    orn: np.ndarray
    step: int


@dataclass(frozen=True)
class _Check:
    """One check of a run: collapse reason or None, at rest, largest drift (real metres), the poses read."""

    reason: str | None
    at_rest: bool
    drift: float
    pos: np.ndarray
    orn: np.ndarray


def _tilt_deg(quat_xyzw: tuple[float, float, float, float]) -> float:
    """Angle between a block's up axis and the world's up axis (either way up)."""
    x, y, _, _ = quat_xyzw
    cos = 1.0 - 2.0 * (x * x + y * y)  # z-z element of the rotation matrix
    return math.degrees(math.acos(min(1.0, abs(cos))))


def moved_or_turned(pos0: np.ndarray, orn0: np.ndarray, pos: np.ndarray,
                    orn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per block from poses ``0`` to now (metres, xyzw): how far it moved (m), how far it turned
    (degrees), and whether it moved more than :data:`MOVED_M` / turned more than :data:`MOVED_DEG`."""
    dist = np.linalg.norm(pos - pos0, axis=1)
    dot = np.minimum(1.0, np.abs((orn * orn0).sum(axis=1)))
    turn = np.degrees(2 * np.arccos(dot))
    return dist, turn, dist > MOVED_M, turn > MOVED_DEG


class World:
    """The bodies of one tower in their own pybullet client, built from rules levels (see the module docstring)."""

    def __init__(self, levels: tuple[int, ...], rng: np.random.Generator, variation: bool,
                 recipe: PhysicsRecipe) -> None:
        self.recipe = recipe
        self.scale = recipe.scale  # world metres per real metre
        self.check_every = max(1, int(round(CHECK_SECONDS * recipe.steps_per_second)))
        self.client = p.connect(p.DIRECT)
        self.closed = False
        try:
            self._build(levels, rng, variation)
        except BaseException:
            self.close()
            raise

    def _build(self, levels: tuple[int, ...], rng: np.random.Generator, variation: bool) -> None:
        c = self.client
        r, SCALE = self.recipe, self.scale
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=1.0 / r.step_hz, numSolverIterations=r.solver_iterations,
                                    warmStartingFactor=r.warm_start, deterministicOverlappingPairs=1,
                                    physicsClientId=c)
        if r.solver_residual_threshold is not None:
            p.setPhysicsEngineParameter(solverResidualThreshold=r.solver_residual_threshold, physicsClientId=c)
        if r.contact_breaking_threshold is not None:
            p.setPhysicsEngineParameter(contactBreakingThreshold=r.contact_breaking_threshold, physicsClientId=c)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        self.table = p.createMultiBody(0, plane, useMaximalCoordinates=True, physicsClientId=c)
        wood = math.sqrt(FRICTION_WOOD)
        p.changeDynamics(self.table, -1, lateralFriction=FRICTION_TABLE / wood, physicsClientId=c)
        dims, masses, slots, bodies = [], [], [], []
        z = 0.0
        for level, pattern in enumerate(levels):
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
                pos, orn = self.slot_pose(level, slot, z + d[2] / 2, d[1])
                half = (d[1] / 2, d[0] / 2, d[2] / 2)  # long axis along y before rotation
                col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[v * SCALE for v in half],
                                             physicsClientId=c)
                body = p.createMultiBody(float(level_mass[slot]), col,
                                         basePosition=[v * SCALE for v in pos], baseOrientation=orn,
                                         useMaximalCoordinates=True, physicsClientId=c)
                p.changeDynamics(body, -1, lateralFriction=wood, frictionAnchor=int(r.friction_anchor),
                                 activationState=self._activation(), physicsClientId=c)
                if r.sleeping:  # asleep only when slower than "at rest" (real 10 mm/s, in world units)
                    p.changeDynamics(body, -1, sleepThreshold=REST_SPEED * r.time_scale, physicsClientId=c)
                self._cost_levers(body)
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
        self.bodies: list[int] = bodies
        self.index = {b: i for i, b in enumerate(bodies)}  # pybullet id -> body index
        self.dims = np.array(dims, dtype=float)
        self.masses: list[float] = masses
        self.slots: list[Move] = slots
        self.rest = self.positions_orns()

    def _cost_levers(self, body: int) -> None:
        """The recipe's per-body cost levers, set before the body's first contact (a contact keeps
        the processing threshold its bodies had when it was made)."""
        r, c = self.recipe, self.client
        if r.contact_processing_threshold is not None:
            p.changeDynamics(body, -1, contactProcessingThreshold=r.contact_processing_threshold * self.scale,
                             physicsClientId=c)
        if r.collision_margin is not None:
            p.changeDynamics(body, -1, collisionMargin=r.collision_margin * self.scale, physicsClientId=c)

    def _activation(self) -> int:
        """The activation state a block starts with: may Bullet put it to sleep?"""
        if self.recipe.sleeping:
            return p.ACTIVATION_STATE_ENABLE_SLEEPING
        return p.ACTIVATION_STATE_DISABLE_SLEEPING

    def sleep(self) -> None:
        """A tower found at rest goes to sleep (sleeping recipes only): its leftover jitter is dropped."""
        if self.recipe.sleeping:
            c = self.client
            for b in self.bodies:
                p.resetBaseVelocity(b, (0, 0, 0), (0, 0, 0), physicsClientId=c)
                p.changeDynamics(b, -1, activationState=p.ACTIVATION_STATE_SLEEP, physicsClientId=c)

    def wake(self) -> None:
        """Wake every block before a move or a settle (sleeping recipes only)."""
        if self.recipe.sleeping:
            for b in self.bodies:
                p.changeDynamics(b, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=self.client)

    @staticmethod
    def slot_pose(level: int, slot: int, z: float, width: float) -> tuple[tuple[float, float, float], tuple]:
        """Nominal pose of a block of ``width`` in ``(level, slot)`` with its centre at height ``z``."""
        offset = (slot - 1) * (BLOCK_MEAN[1] / 2 + width / 2 + SIDE_GAP)
        if level % 2 == 0:  # even levels: long axis along y, slots across x
            return (offset, 0.0, z), (0.0, 0.0, 0.0, 1.0)
        return (0.0, offset, z), p.getQuaternionFromEuler((0.0, 0.0, math.pi / 2))

    def positions_orns(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(N, 3)`` in real metres and xyzw orientations; raises :class:`PhysicsError` on a blow-up."""
        c = self.client
        pos = np.empty((len(self.bodies), 3))
        orn = np.empty((len(self.bodies), 4))
        for i, b in enumerate(self.bodies):
            x, q = p.getBasePositionAndOrientation(b, physicsClientId=c)
            pos[i] = x
            orn[i] = q
        pos /= self.scale
        if not (np.isfinite(pos).all() and np.isfinite(orn).all()) or np.abs(pos).max() > ABSURD_M:
            raise PhysicsError("the physics blew up (a block pose is not finite or absurdly far): "
                               "rebuild the PhysicsTower from its rules state")
        return pos, orn

    def frame(self) -> tuple[np.ndarray, np.ndarray]:
        """What ``on_frame`` receives: positions and wxyz orientations."""
        pos, orn = self.positions_orns()
        return pos, orn[:, [3, 0, 1, 2]]

    def name(self, i: int) -> str:
        level, slot = self.slots[i]
        return f"block {i} (level {level}, slot {slot})"

    # the verdict: collapse and rest ---------------------------------------------------
    def check(self, hand: int | None, rest_pos: np.ndarray, last: "_Poses", step: int,
              rest_by: str = "speed") -> "_Check":
        """Collapse reason or None, every block at rest by ``rest_by``, the largest drift (metres), and the poses.

        ``last``: the poses at the previous check (or where the run began) and ``step`` this
        check's step, for the ``rest_by="motion"`` rule; for ``"window"``, the poses where the rest
        window began.
        """
        c = self.client
        n = len(self.bodies)
        pos = np.empty((n, 3))
        orn = np.empty((n, 4))
        tilt = np.zeros(n)
        by_speed = rest_by == "speed"
        at_rest = True
        fast = (REST_SPEED * self.recipe.time_scale) ** 2  # real -> scaled: speeds times sqrt(scale)
        spin = (REST_SPIN / self.recipe.time_scale) ** 2  # spins divided by it
        for i, b in enumerate(self.bodies):
            x, q = p.getBasePositionAndOrientation(b, physicsClientId=c)
            pos[i] = x
            orn[i] = q
            if i == hand:
                continue
            tilt[i] = _tilt_deg(q)
            if at_rest and by_speed:
                v, w = p.getBaseVelocity(b, physicsClientId=c)
                if v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > fast or w[0] * w[0] + w[1] * w[1] + w[2] * w[2] > spin:
                    at_rest = False
        if not np.isfinite(pos).all() or np.abs(pos).max() > ABSURD_M * self.scale:
            i = int(np.flatnonzero(~np.isfinite(pos).all(axis=1) | (np.abs(pos) > ABSURD_M * self.scale).any(axis=1))[0])
            raise PhysicsError(f"the physics blew up (block {i} at {tuple(pos[i])}): rebuild the PhysicsTower "
                               "from its rules state")
        delta = pos / self.scale - rest_pos
        mine = np.ones(n, dtype=bool)
        if hand is not None:
            mine[hand] = False
        drift = float(np.sqrt((delta[mine] ** 2).sum(axis=1)).max()) if mine.any() else 0.0
        drop = -delta[:, 2]
        if self.recipe.drop_from == "support":
            drop = drop - self._support_drop(drop, mine)
        if not by_speed:
            at_rest = self._still(_Poses(pos, orn, step), last, mine, rest_by)
        return _Check(self._collapse_reason(tilt, drop, mine, hand), at_rest, drift, pos, orn)

    def _still(self, now: "_Poses", last: "_Poses", mine: np.ndarray, rest_by: str) -> bool:
        """The motion rules, for the blocks in ``mine`` (real units). ``"motion"``: since ``last`` (the
        previous check) each moved less than REST_SPEED and turned less than REST_SPIN allow in that
        time. ``"window"``: since ``last`` (where the rest window began) none left the ball those
        speeds allow in :data:`REST_BALL_SECONDS`: its mean speed, whatever it jittered."""
        if rest_by == "window":
            seconds = REST_BALL_SECONDS
        else:
            seconds = max(now.step - last.step, 1) * self.recipe.real_dt
        moved = np.linalg.norm(now.pos - last.pos, axis=1) / self.scale
        dot = np.minimum(1.0, np.abs((now.orn * last.orn).sum(axis=1)))
        turned = 2 * np.arccos(dot)
        return bool((moved[mine] <= REST_SPEED * seconds).all() and (turned[mine] <= REST_SPIN * seconds).all())

    def _collapse_reason(self, tilt: np.ndarray, drop: np.ndarray, mine: np.ndarray, hand: int | None) -> str | None:
        """The first block (other than ``hand``) that tilted or dropped too far, or lies on the table off level 0."""
        for i in np.flatnonzero(mine):
            if tilt[i] > TILT_DEG:
                return f"{self.name(i)} tilted {tilt[i]:.0f} degrees"
            if drop[i] > DROP_M:
                return f"{self.name(i)} dropped {drop[i] * 1e3:.1f} mm"
        for contact in p.getContactPoints(bodyA=self.table, physicsClientId=self.client):
            i = self.index.get(contact[2])
            if i is not None and i != hand and self.slots[i][0] != 0:
                return f"{self.name(i)} touched the table"
        return None

    def _support_drop(self, drop: np.ndarray, mine: np.ndarray) -> np.ndarray:
        """Per block, how far the level it stands on sank (its blocks' mean drop; 0 on the table)."""
        levels = np.array([lv for lv, _ in self.slots])
        sunk = np.zeros(levels.max() + 2)
        for lv in range(levels.max() + 1):
            here = mine & (levels == lv)
            if here.any():
                sunk[lv + 1] = drop[here].mean()
        return sunk[levels]

    # stepping -------------------------------------------------------------------------
    def run(self, max_seconds: float, hand: int | None, on_frame: FrameCallback | None, fps: float,
            per_step: Callable[[int], bool] | None = None, early_stop: bool = True,
            rule: SettleRule | None = None) -> tuple[SettleResult, int]:
        """Step until rest (if ``early_stop``, by ``rule``: default the recipe's), collapse, ``per_step``
        returns True, or ``max_seconds``.

        Without ``early_stop`` (and with no frames or ``per_step`` to serve), a world found
        asleep (every block's velocity exactly zero and its pose unchanged since the last
        check: Bullet no longer moves it) is not stepped further: more steps would change
        nothing, so the result is the one the whole span would give.
        """
        c = self.client
        r = self.recipe
        rule = rule or r.settle_rule
        self.wake()
        rest_pos = self.rest[0]
        max_steps = r.steps(max_seconds)
        min_steps = int(round(rule.min_settle * r.steps_per_second))
        window = int(round(rule.rest_window * r.steps_per_second))
        frame_every = r.steps_per_second / fps if on_frame is not None else math.inf
        can_skip = not early_stop and on_frame is None and per_step is None and r.sleeping
        next_frame = 0.0
        rest_since: int | None = None
        reason, at_rest, drift = None, False, 0.0
        last = anchor = self._poses(0)
        step = 0
        stop = False
        if on_frame is not None:
            on_frame(*self.frame())
            next_frame = frame_every
        while step < max_steps:
            p.stepSimulation(physicsClientId=c)
            step += 1
            if per_step is not None and per_step(step):
                stop = True
            if on_frame is not None and step >= next_frame:
                on_frame(*self.frame())
                next_frame += frame_every
            if step % self.check_every == 0 or stop or step == max_steps:
                now = self.check(hand, rest_pos, anchor if rule.rest_by == "window" else last, step, rule.rest_by)
                reason, at_rest, drift = now.reason, now.at_rest, max(drift, now.drift)
                if reason is not None:
                    break
                if can_skip and self._asleep(last, now):
                    step = max_steps
                    break
                last = _Poses(now.pos, now.orn, step)
                if at_rest:
                    rest_since = step if rest_since is None else rest_since
                else:
                    rest_since, anchor = None, last
                if early_stop and rest_since is not None and step >= min_steps and step - rest_since >= window:
                    break
            if stop:
                break
        collapsed = reason is not None
        return SettleResult(collapsed, drift * 1e3, step * r.real_dt, bool(at_rest and not collapsed), reason), step

    def _poses(self, step: int) -> "_Poses":
        """The bodies' world poses now (world units, xyzw), as a check records them."""
        c = self.client
        pos = np.empty((len(self.bodies), 3))
        orn = np.empty((len(self.bodies), 4))
        for i, b in enumerate(self.bodies):
            pos[i], orn[i] = p.getBasePositionAndOrientation(b, physicsClientId=c)
        return _Poses(pos, orn, step)

    def _asleep(self, last: "_Poses", now: "_Check") -> bool:
        """Bullet has put every block to sleep: none moved since the last check, bit for bit, and every
        velocity is exactly zero (Bullet zeroes a sleeping body's velocities and no longer moves it)."""
        if not (np.array_equal(last.pos, now.pos) and np.array_equal(last.orn, now.orn)):
            return False
        c = self.client
        for b in self.bodies:
            v, w = p.getBaseVelocity(b, physicsClientId=c)
            if any(v) or any(w):
                return False
        return True

    def settle(self, max_seconds: float, hand: int | None, on_frame: FrameCallback | None = None,
               fps: float = 30.0, early_stop: bool = True, rule: SettleRule | None = None) -> SettleResult:
        """:meth:`run`; a tower that stood takes its poses as the new rest poses, and sleeps if it came to rest."""
        result, _ = self.run(max_seconds, hand, on_frame, fps, early_stop=early_stop, rule=rule)
        if not result.collapsed:
            self.rest = self.positions_orns()
            if result.at_rest:
                self.sleep()
        return result

    def fall(self, seconds: float, on_frame: FrameCallback | None, fps: float) -> int:
        """Step ``seconds`` with no checks (a fall played out for the eye); returns the frames sent."""
        self.wake()
        steps = self.recipe.steps(seconds)
        frame_every = self.recipe.steps_per_second / fps
        next_frame = frame_every
        frames = 0
        for step in range(1, steps + 1):
            p.stepSimulation(physicsClientId=self.client)
            if on_frame is not None and step >= next_frame:
                on_frame(*self.frame())
                frames += 1
                next_frame += frame_every
        self.positions_orns()  # the explosion guard
        return frames

    def moved_since(self, before: tuple[np.ndarray, np.ndarray], index: int) -> tuple[tuple[int, ...], float]:
        """The bodies other than ``index`` that moved or turned since the poses ``before``, and the largest move (mm)."""
        pos, orn = self.positions_orns()
        others = np.arange(len(self.bodies)) != index
        dist, _, moved, turned = moved_or_turned(before[0], before[1], pos, orn)
        displaced = float(dist[others].max() * 1e3) if others.any() else 0.0
        return tuple(int(i) for i in np.flatnonzero(others & (moved | turned))), displaced

    def close(self) -> None:
        """Disconnect the client (once)."""
        if self.closed:
            return
        self.closed = True
        try:
            p.disconnect(physicsClientId=self.client)
        except p.error:
            pass
