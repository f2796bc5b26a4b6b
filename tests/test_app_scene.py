"""The scene's geometry: block meshes, resting poses, and the two backends agreeing on them."""

from __future__ import annotations

import numpy as np
import pytest

from jenga_viz.app import geometry as geo
from jenga_viz.app.backends import RulesBackend, placement
from jenga_viz.app.scene import block_mesh
from jenga_viz.tower import Tower


def test_block_mesh_is_a_closed_bevelled_box_of_the_given_size():
    dims = np.array([0.075, 0.025, 0.015])
    m = block_mesh(dims)
    assert m.is_watertight and m.is_winding_consistent
    assert np.allclose(m.bounds[1] - m.bounds[0], dims)
    assert 0.95 * dims.prod() < m.volume < dims.prod()  # chamfered, so a little less than the box


def long_axis_world(dims: np.ndarray, quat: np.ndarray) -> np.ndarray:
    local = np.zeros(3)
    local[int(np.argmax(dims))] = 1.0
    return np.abs(geo.quat_rotate(quat, local))


def test_rules_poses_follow_the_tower_convention():
    b = RulesBackend(Tower.initial(3))
    pos, quat = b.poses()
    dims = b.block_dimensions()
    for i, (level, slot) in enumerate(b.block_slots()):
        axis = long_axis_world(dims[i], quat[i])
        across = 0 if level % 2 == 0 else 1   # slots spread across x on even levels
        assert np.isclose(axis[1 - across], 1.0), "even levels run along y, odd along x"
        assert np.isclose(pos[i][across], (slot - 1) * geo.BLOCK_WIDTH)
        assert np.isclose(pos[i][2], (level + 0.5) * geo.BLOCK_HEIGHT)


def test_rules_move_puts_the_same_body_on_top_and_streams_frames():
    b = RulesBackend(Tower.initial(4))
    before = b.tower
    frames = []
    out = b.play((1, 0), lambda p, q: frames.append(p[b.block_slots().index((1, 0))].copy()), fps=30)
    assert not out.collapsed and out.frames == len(frames) == 30
    dest = placement(before)
    assert dest == (4, 0) and b.block_slots().count(dest) == 1
    body = b.block_slots().index(dest)
    pos, quat = b.poses()
    want_p, want_q = geo.slot_pose(*dest)
    assert np.allclose(pos[body], want_p) and np.allclose(np.abs(quat[body] @ want_q), 1.0)
    with pytest.raises(ValueError, match="top level"):
        b.play((4, 0), lambda p, q: None, fps=30)


def test_a_toppling_move_in_the_rules_view_animates_a_fall():
    b = RulesBackend(Tower.from_layout("111 111 111 111 011"))  # bottom level holds slots 0 and 1
    above = [i for i, (k, _) in enumerate(b.block_slots()) if k > 0]
    _, start_q = b.poses()
    frames = []
    out = b.play((0, 1), lambda p, q: frames.append(1), fps=30)
    assert out.collapsed and "not a simulation" in out.note
    assert len(frames) > 30  # the pull, then about a second of falling
    end_p, end_q = b.poses()
    turned = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(end_q[above] * start_q[above], axis=1)), 0, 1)))
    assert (turned > 60).all(), "the levels above did not tip over"
    height = 5 * geo.BLOCK_HEIGHT
    assert end_p[above, 2].max() < height, "the fallen part stands taller than the tower did"


def test_physics_bodies_match_the_rules_view_at_rest():
    from jenga_viz.app.backends import PhysicsBackend

    phys = PhysicsBackend(Tower.initial(3))
    rules = RulesBackend(Tower.initial(3))
    try:
        assert phys.block_slots() == rules.block_slots()
        pp, pq = phys.poses()
        rp, rq = rules.poses()
        assert np.abs(pp - rp).max() < 0.003  # within 3 mm (the simulation's blocks vary in size)
        pd = phys.block_dimensions()
        for i in range(len(pp)):
            # The mesh built from block_dimensions() in the body frame lies the same way.
            assert np.allclose(long_axis_world(pd[i], pq[i]), long_axis_world(rules.block_dimensions()[i], rq[i]),
                               atol=0.01)
    finally:
        phys.close()
