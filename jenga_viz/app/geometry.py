"""Where blocks sit when the rules engine, not a simulation, places them.

Frame: metres, +z up, the table top at z = 0. A block's local frame has its long
axis along x. Level ``k`` (0 = bottom) has its centre at ``(k + 0.5) * height``;
its slots are spread across x on even levels (blocks long along y) and across y
on odd ones (blocks long along x), slot ``s`` at offset ``(s - 1) * width``
(the convention of ``jenga_viz.tower``).

Also the little quaternion algebra (w, x, y, z) the scene and the rules view need.
"""

from __future__ import annotations

import math

import numpy as np

from jenga_viz.tower import Tower

#: A classic block: 75 x 25 x 15 mm (length = 3 widths, so a level is square).
BLOCK_LENGTH = 0.075
BLOCK_WIDTH = 0.025
BLOCK_HEIGHT = 0.015
BLOCK_DIMENSIONS = np.array([BLOCK_LENGTH, BLOCK_WIDTH, BLOCK_HEIGHT])

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
#: Yaw of 90 degrees about z: a block long along y.
YAW_90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])


def quat_from_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Unit quaternion (wxyz) rotating by ``angle`` radians about ``axis``."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of wxyz quaternions (broadcasts over leading axes)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by the unit quaternion ``q`` (4,)."""
    w, u = q[0], np.asarray(q[1:], dtype=float)
    v = np.asarray(v, dtype=float)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions ``a`` and ``b``."""
    d = float(np.dot(a, b))
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + t * (b - a)
        return q / np.linalg.norm(q)
    theta = math.acos(d)
    return (math.sin((1 - t) * theta) * a + math.sin(t * theta) * b) / math.sin(theta)


def slot_pose(level: int, slot: int, dims: np.ndarray = BLOCK_DIMENSIONS) -> tuple[np.ndarray, np.ndarray]:
    """Resting pose (position, wxyz) of the block at ``(level, slot)``."""
    _, width, height = dims
    z = (level + 0.5) * height
    offset = (slot - 1) * width
    if level % 2 == 0:
        return np.array([offset, 0.0, z]), YAW_90.copy()
    return np.array([0.0, offset, z]), IDENTITY.copy()


def tower_slots(tower: Tower) -> list[tuple[int, int]]:
    """Every occupied ``(level, slot)``, bottom level first."""
    return [(k, s) for k, p in enumerate(tower.levels) for s in range(3) if p >> s & 1]


def poses_for_slots(slots: list[tuple[int, int]], dims: np.ndarray = BLOCK_DIMENSIONS) -> tuple[np.ndarray, np.ndarray]:
    """Resting poses of bodies at ``slots``: positions (N, 3), wxyz (N, 4)."""
    pos = np.zeros((len(slots), 3))
    quat = np.zeros((len(slots), 4))
    for i, (k, s) in enumerate(slots):
        pos[i], quat[i] = slot_pose(k, s, dims)
    return pos, quat


def smoothstep(t: float) -> float:
    """0 -> 0, 1 -> 1 with zero slope at both ends."""
    t = min(1.0, max(0.0, t))
    return t * t * (3 - 2 * t)
