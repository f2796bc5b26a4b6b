"""The hand: a fingertip that pushes a block out (or back), and the placement of a pulled block on top.

The fingertip is a frictionless box pinned to the world by a fixed constraint of at most
:data:`PUSH_MAX_FORCE`; it touches only the block it pushes. A push records the force it
needs and, when careful, stops as soon as the tower answers (another block moved or turned,
or the force climbed). Placement lays the block where the tower really is, beside its real
neighbour. Measurements and reasons: docs/physics.md (*Moves*).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pybullet as p

from ..tower import Move
from .recipe import DROP_GAP, SIDE_GAP
from .world import FrameCallback, SettleResult, World, moved_or_turned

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
#: A careful push stops when another block moves or turns (MOVED_M, MOVED_DEG) or the push
#: force passes this (see docs/physics.md for the limit).
CAREFUL_FORCE_N = 3.0
RETURN_MIN_M = 0.0005  #: an abandoned block pushed out farther than this is pushed back into its slot

#: ``on_push(position, wxyz, force_n)``: the pusher's pose (real metres) and the push force.
PushCallback = Callable[[np.ndarray, np.ndarray, float], None]


@dataclass(frozen=True)
class PushOutcome:
    """What the pusher did: the simulation while pushing, the peak force, how far, and why it stopped early."""

    result: SettleResult
    peak_force_n: float
    pushed_m: float
    abandoned: str | None


#: A move that did not push (a teleport): nothing simulated, no force.
NO_PUSH = PushOutcome(SettleResult(False, 0.0), 0.0, 0.0, None)


class Hand:
    """Pushes and places the blocks of one :class:`World` (the fingertip body is made on the first push)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self._pusher: int | None = None
        self._pusher_constraint: int | None = None

    # pushing --------------------------------------------------------------------------
    def push(self, index: int, on_frame: FrameCallback | None, fps: float, careful: bool = False,
             on_push: PushCallback | None = None, back_by: float | None = None,
             speed: float = PUSH_SPEED) -> PushOutcome:
        """Push body ``index`` out along its long axis at ``speed`` m/s and retract the pusher.

        ``careful``: stop as soon as the tower answers (:meth:`tower_answers`). ``back_by``:
        instead push it back into its slot by that many metres, from its other end (after
        an abandoned careful push; never taken by the hand). The caller makes that careful
        too: a careful player stops putting a block back when the tower answers.
        """
        w = self.world
        c, scale = w.client, w.scale
        b = w.bodies[index]
        pos, orn = w.positions_orns()
        start = pos[index].copy()
        level = w.slots[index][0]
        axis = np.array([0.0, 1.0, 0.0]) if level % 2 == 0 else np.array([1.0, 0.0, 0.0])
        if back_by is not None:
            axis = -axis
        pusher, cid = self._make_pusher()
        p.setCollisionFilterPair(pusher, b, -1, -1, 1, physicsClientId=c)
        porn = p.getQuaternionFromEuler((0, 0, 0.0 if level % 2 == 0 else math.pi / 2))
        begin = start - axis * (w.dims[index, 0] / 2 + PUSHER_SIZE[1] / 2 + 0.0002)
        p.resetBasePositionAndOrientation(pusher, begin * scale, porn, physicsClientId=c)
        p.resetBaseVelocity(pusher, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        distance = self.hand_takes_at(index, pos, orn, axis) if back_by is None else back_by
        r = w.recipe
        per_step = speed * r.real_dt
        total_steps = int(math.ceil((distance + 0.002) / per_step))  # the pusher lags its target a little
        grace = r.steps(0.1)
        window = r.steps(FORCE_SECONDS)
        frame_every = r.steps_per_second / fps
        others = np.arange(len(w.bodies)) != index
        forces: list[float] = []
        state = {"peak": 0.0, "moved": 0.0, "abandoned": None, "next_frame": 0.0, "force": 0.0}

        def drive(step: int) -> bool:
            target = begin + axis * per_step * min(step, total_steps)
            p.changeConstraint(cid, jointChildPivot=(target * scale).tolist(), jointChildFrameOrientation=porn,
                               maxForce=PUSH_MAX_FORCE, physicsClientId=c)
            forces.append(sum(cp[9] for cp in p.getContactPoints(pusher, b, physicsClientId=c)))
            state["force"] = force = sum(forces[-window:]) / len(forces[-window:])
            if len(forces) >= window:
                state["peak"] = max(state["peak"], force)
            x, _ = p.getBasePositionAndOrientation(b, physicsClientId=c)
            state["moved"] = moved = float(np.dot(np.array(x) / scale - start, axis))
            if on_push is not None and step >= state["next_frame"]:
                self._report(on_push, force)
                state["next_frame"] += frame_every
            if careful and step % w.check_every == 0:
                why = self.tower_answers(others, pos, orn, force if len(forces) >= window else 0.0)
                if why is not None:
                    state["abandoned"] = f"stopped after {max(moved, 0.0) * 1e3:.0f} mm at {force:.1f} N: {why}"
                    return True
            # Out far enough (or back in place), or the pusher reached its end and the block
            # lags (jammed or turned): either way the push ends now.
            return moved >= distance or step >= total_steps + grace

        drive(0)
        result, _ = w.run((total_steps + grace + 1) * r.real_dt, index, on_frame, fps, per_step=drive,
                          early_stop=False)
        if on_push is not None:  # where the push ended: a tap is over before its second frame
            self._report(on_push, state["force"])
        self._retract(b, porn)
        return PushOutcome(result, state["peak"], max(state["moved"], 0.0), state["abandoned"])

    def _report(self, on_push: PushCallback, force: float) -> None:
        """Hand ``on_push`` the pusher's pose (real metres, wxyz) and the push force."""
        at, q = p.getBasePositionAndOrientation(self._pusher, physicsClientId=self.world.client)
        on_push(np.array(at) / self.world.scale, np.array([q[3], q[0], q[1], q[2]]), force)

    def _retract(self, body: int, porn: tuple) -> None:
        """The pusher goes back out of the way (a careful player's finger comes off the block)."""
        c, scale = self.world.client, self.world.scale
        p.setCollisionFilterPair(self._pusher, body, -1, -1, 0, physicsClientId=c)
        p.resetBasePositionAndOrientation(self._pusher, (0, 0, -10 * scale), porn, physicsClientId=c)
        p.changeConstraint(self._pusher_constraint, jointChildPivot=(0, 0, -10 * scale), maxForce=PUSH_MAX_FORCE,
                           physicsClientId=c)

    def hand_takes_at(self, index: int, pos: np.ndarray, orn: np.ndarray, axis: np.ndarray) -> float:
        """How far body ``index`` is pushed along ``axis`` before the hand takes it.

        A pushed block tips once its centre passes the far edge of what it stands on: past
        the tower's side over a full level, but after only half a block's width over a
        centre-only one. A player takes the block from the other side before that, so the
        hand takes it :data:`HAND_MARGIN` short of that edge (and never later than
        :data:`PUSH_BEYOND` past the tower's side; on the table, there).
        """
        w = self.world
        level = w.slots[index][0]
        beyond_side = float(w.dims[index, 0]) / 2 + PUSH_BEYOND
        below = [i for i, (lv, _) in enumerate(w.slots) if lv == level - 1 and i != index]
        if not below:
            return beyond_side
        centre = float(pos[index] @ axis)
        edge = max(float(pos[i] @ axis) + self.half_width(i, level - 1, orn[i]) for i in below)
        return min(beyond_side, max(edge - centre - HAND_MARGIN, 0.0))

    def tower_answers(self, others: np.ndarray, pos0: np.ndarray, orn0: np.ndarray, force: float) -> str | None:
        """Why a careful push stops now (another block moved or turned, or the force climbed), or None."""
        if force > CAREFUL_FORCE_N:
            return f"the force passed {CAREFUL_FORCE_N:.1f} N"
        pos, orn = self.world.positions_orns()
        dist, turn, moved, turned = moved_or_turned(pos0, orn0, pos, orn)
        for which, size, words in ((moved, dist, "moved {:.1f} mm"), (turned, turn, "turned {:.1f} degrees")):
            hit = np.flatnonzero(others & which)
            if len(hit):
                i = int(hit[np.argmax(size[hit])])
                return f"{self.world.name(i)} " + words.format(size[i] * (1e3 if size is dist else 1.0))
        return None

    def _make_pusher(self) -> tuple[int, int]:
        """The fingertip body and the constraint that drives it (made on the first push)."""
        c, scale = self.world.client, self.world.scale
        if self._pusher is None:
            half = [v / 2 * scale for v in PUSHER_SIZE]
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
            # A one-body multibody: pybullet cannot pin a maximal-coordinate body to the world.
            self._pusher = p.createMultiBody(0.1, col, basePosition=(0, 0, -10 * scale), physicsClientId=c)
            p.setCollisionFilterGroupMask(self._pusher, -1, 0, 0, physicsClientId=c)
            # A fingertip pushes, it does not drag.
            p.changeDynamics(self._pusher, -1, lateralFriction=0.0, physicsClientId=c)
            self._pusher_constraint = p.createConstraint(self._pusher, -1, -1, -1, p.JOINT_FIXED, (0, 0, 0),
                                                         (0, 0, 0), (0, 0, -10 * scale), physicsClientId=c)
        return self._pusher, self._pusher_constraint

    # placing --------------------------------------------------------------------------
    def place(self, index: int, target: Move) -> None:
        """Drop body ``index`` into ``target`` on top of the tower, where the tower actually is.

        The tower creeps and leans a little (a millimetre or two after many moves), so the
        block is laid over the real centre of the level below, beside its real neighbour,
        rather than at the nominal position (which could land it overlapping a neighbour).
        """
        w = self.world
        c = w.client
        b = w.bodies[index]
        level, slot = target
        pos, orns = w.positions_orns()
        below = [i for i, (lv, _) in enumerate(w.slots) if lv == level - 1 and i != index]
        beside = {s: i for i, (lv, s) in enumerate(w.slots) if lv == level and i != index}
        base = max((pos[i, 2] + w.dims[i, 2] / 2 for i in below), default=0.0)
        width = w.dims[index, 1]
        across = 0 if level % 2 == 0 else 1  # the horizontal axis the slots of this level run along
        centre = self._centre_below(below, level, pos)
        xyz, orn = w.slot_pose(level, slot, base + DROP_GAP + w.dims[index, 2] / 2, width)
        xyz = [xyz[0] + centre[0], xyz[1] + centre[1], xyz[2]]
        for side, sign in ((slot - 1, 1.0), (slot + 1, -1.0)):  # next to a neighbour, if there is one
            n = beside.get(side)
            if n is not None:
                xyz[across] = pos[n, across] + sign * (self.half_width(n, level, orns[n]) + width / 2 + SIDE_GAP)
                break
        xyz = tuple(float(v) for v in xyz)
        p.resetBasePositionAndOrientation(b, [v * w.scale for v in xyz], orn, physicsClientId=c)
        p.resetBaseVelocity(b, (0, 0, 0), (0, 0, 0), physicsClientId=c)
        p.changeDynamics(b, -1, mass=w.masses[index], physicsClientId=c)
        p.setCollisionFilterGroupMask(b, -1, 1, -1, physicsClientId=c)
        w.slots[index] = target
        # the placed block's rest pose is where it was released
        rest_pos, rest_orn = w.rest
        rest_pos[index] = xyz
        rest_orn[index] = orn

    def _centre_below(self, below: list[int], level: int, pos: np.ndarray) -> np.ndarray:
        """Centre of the tower under a new block of ``level``: each block below, less its nominal
        offset (``"local"`` placement), or the tower's axis, where it was built (``"axis"``)."""
        w = self.world
        centre = np.zeros(2)
        if below and w.recipe.placement == "local":
            for i in below:
                nominal, _ = w.slot_pose(level - 1, w.slots[i][1], 0.0, w.dims[i, 1])
                centre += pos[i, :2] - np.array(nominal[:2])
            centre /= len(below)
        return centre

    def half_width(self, body: int, level: int, orn: np.ndarray) -> float:
        """Half the width body ``body`` (of ``level``) really takes across its level, turned as it is.

        A block turned by an angle d about the vertical reaches ``w/2 cos d + L/2 sin d``
        across the level: a neighbour turned 2 degrees by earlier pushes sticks out 1.3 mm
        at its ends, and a block laid 0.5 mm beside its nominal side would land in it and
        be shot sideways.
        """
        w = self.world
        _, nominal = w.slot_pose(level, 0, 0.0, w.dims[body, 1])
        qx, qy, qz, qw = (float(v) for v in orn)
        nx, ny, nz, nw = nominal
        dot = min(1.0, abs(qx * nx + qy * ny + qz * nz + qw * nw))
        turn = 2.0 * math.acos(dot)
        turn = min(turn, math.pi - turn)  # a box turned half a turn is the same box
        length, width = float(w.dims[body, 0]), float(w.dims[body, 1])
        return width / 2 * math.cos(turn) + length / 2 * math.sin(turn)
