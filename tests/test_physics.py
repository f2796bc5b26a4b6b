"""The pybullet tower: it stands when it should, falls when it should, and says so.

Every test asserts the physics verdict a user would see (the tower standing or falling in
the web app), not just that code ran.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

import pybullet

from jenga_viz.physics import BLOCK_MEAN, PhysicsError, PhysicsTower
from jenga_viz.tower import Tower

FULL18 = Tower.initial(18)


@pytest.fixture(scope="module")
def fresh18() -> PhysicsTower:
    """An untouched 18-level tower, shared read-only by tests that do not move blocks."""
    pt = PhysicsTower.from_tower(FULL18, seed=0)
    yield pt
    pt.close()


def test_untouched_tower_stands_and_stays_put_long() -> None:
    # The issue asks for 60 s; 60 simulated seconds cost about a minute here, so the
    # default suite checks 12 s and test_untouched_tower_stands_60_seconds (slow) the rest.
    with PhysicsTower.from_tower(FULL18, seed=0) as pt:
        start, _ = pt.poses()
        result = pt.settle(12.0, early_stop=False)
        end, _ = pt.poses()
        assert not result.collapsed
        assert result.max_drift_mm < 1.0
        assert np.abs(end - start).max() < 0.001
        assert not pt.tower.collapsed


@pytest.mark.slow
def test_untouched_tower_stands_60_seconds() -> None:
    with PhysicsTower.from_tower(FULL18, seed=0) as pt:
        start, _ = pt.poses()
        result = pt.settle(60.0, early_stop=False)
        end, _ = pt.poses()
        assert not result.collapsed
        assert result.max_drift_mm < 1.0
        assert np.linalg.norm(end - start, axis=1).max() < 0.001


def test_every_centre_pulled_from_levels_0_to_15_stands() -> None:
    with PhysicsTower.from_tower(FULL18, seed=0) as pt:
        for level in range(16):
            result = pt.extract((level, 1))
            assert not result.collapsed, f"pulling the centre of level {level} toppled it: {result.reason}"
        assert pt.tower.levels[:16] == (0b101,) * 16
        stand = pt.settle(10.0, early_stop=False)
        assert not stand.collapsed, stand.reason
        assert not pt.tower.collapsed


def test_twelve_centre_only_levels_under_six_full_levels_stand() -> None:
    with PhysicsTower.from_layout(" ".join(["111"] * 6 + ["010"] * 12), seed=0) as pt:
        result = pt.settle(10.0, early_stop=False)
        assert not result.collapsed, result.reason
        assert not pt.tower.collapsed


# --- tall towers (issue 11): com-stable layouts of 30-45 levels stand like wood ------------

@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
@pytest.mark.parametrize("name", [
    "8 x 010 under 28 full",
    pytest.param("18 x 010 under 22 full", marks=pytest.mark.slow),
    pytest.param("18 x 101 under 22 full", marks=pytest.mark.slow),
    pytest.param("12 x 011 under 25 full", marks=pytest.mark.slow),
    pytest.param("011/110 x 15 under 20 full", marks=pytest.mark.slow),
])
def test_tall_com_stable_layout_stands_ten_seconds(name: str, seed: int) -> None:
    from jenga_viz.benchmarks.verdicts import TALL_LAYOUTS, stand

    result = stand(TALL_LAYOUTS[name], seed, seconds=10.0)
    assert result["stood"], f"{name}, seed {seed}: {result['reason']}"
    assert result["drift_mm"] < 15.0  # it may settle a few mm, but not lean over


@pytest.mark.slow
def test_deep_positions_from_safe_random_games_stand() -> None:
    from jenga_viz.benchmarks.verdicts import deep_positions_stand

    verdict = deep_positions_stand(40)
    assert verdict.passed, verdict.figure
    assert min(verdict.details["heights"]) >= 30


def test_deep_positions_are_what_the_issue_asks_for() -> None:
    from jenga_viz.benchmarks.verdicts import deep_positions

    layouts = deep_positions(6)
    for layout in layouts:
        tower = Tower.from_layout(layout)
        assert not tower.collapsed
        assert len(tower.levels) >= 18 + 60 // 3  # 60-85 moves from 18 levels add at least 20 levels
    assert len(set(layouts)) == len(layouts)
    assert deep_positions(6) == layouts  # seeded: the same positions every run


# Level 0 (the most load above it) in the default suite; 15 and 30 with the slow checks.
@pytest.mark.parametrize("level", [0, pytest.param(15, marks=pytest.mark.slow), pytest.param(30, marks=pytest.mark.slow)])
def test_lone_side_block_of_a_40_level_tower_topples_within_a_second(level: int) -> None:
    from jenga_viz.benchmarks.verdicts import lone_side_block_falls

    result = lone_side_block_falls(40, level, within=1.0)
    assert result["fell"], f"level {level} on one side block: {result}"


def test_pulling_the_centre_of_a_centre_only_level_topples() -> None:
    from jenga_viz.benchmarks.verdicts import emptied_level_falls

    verdict = emptied_level_falls()
    assert verdict.passed, verdict.figure


def test_tall_tower_sleeps_at_rest_and_wakes_for_a_move() -> None:
    """At rest the tower is asleep (pybullet reports zero velocity); a move wakes it and it falls when it must."""
    with PhysicsTower.from_tower(Tower.initial(12), seed=0) as pt:
        pt.settle(1.0)
        speeds = [np.abs(pybullet.getBaseVelocity(b, physicsClientId=pt._client)[0]).max() for b in pt._bodies]
        assert max(speeds) == 0.0
        assert not pt.extract((2, 1)).collapsed
        assert pt.extract((2, 2)).collapsed  # level 2 on one side block: the sleeping tower woke up and fell


def test_lone_side_block_at_level_3_collapses_within_a_fifth_of_a_second() -> None:
    with PhysicsTower.from_tower(FULL18, seed=0) as pt:
        first = pt.extract((3, 1))
        assert not first.collapsed  # a side pair still holds everything
        second = pt.extract((3, 2))  # level 3 is now [1,0,0]
        assert second.rules_collapsed
        assert second.collapsed, "the physics kept a tower on a lone side block standing"
        assert second.sim_seconds <= 0.2  # a lone side block topples at once
        assert pt.tower.collapsed
        assert len(second.moved_blocks) > 20  # the top of the tower came down
        assert pt.settle(3.0).collapsed  # and settle says so: blocks are far from their rest poses


def test_same_seed_same_verdicts_and_poses_bit_for_bit() -> None:
    from jenga_viz.benchmarks.verdicts import same_seed_same_poses

    verdict = same_seed_same_poses()  # teleport and push moves, twice with seed 5, once with seed 6
    assert verdict.passed, verdict.figure


def test_push_needs_more_force_low_in_the_tower() -> None:
    # Mean blocks (variation off): with variation, which block is tight is chance, exactly
    # as with a real tower; here only the load above differs.
    forces = {}
    for level in (1, 15):
        with PhysicsTower.from_tower(FULL18, seed=0, variation=False) as pt:
            result = pt.extract((level, 0), mode="push")
            assert not result.collapsed, result.reason
            assert result.placed == (18, 0)
            forces[level] = result.peak_force_n
    assert forces[1] > 2 * forces[15] > 0


def test_teleport_moves_the_same_body_to_the_top() -> None:
    with PhysicsTower.from_tower(FULL18, seed=1) as pt:
        index = pt.block_slots().index((2, 0))
        result = pt.extract((2, 0))
        assert not result.collapsed
        assert result.placed == (18, 0)
        assert pt.block_slots()[index] == (18, 0)
        pos, quat = pt.poses()
        top = BLOCK_MEAN[2] * 18
        assert pos[index, 2] > top  # it sits on the old top
        assert pt.tower.levels[2] == 0b110 and pt.tower.levels[-1] == 0b001
        assert np.allclose(np.linalg.norm(quat, axis=1), 1.0)


def test_a_block_is_laid_beside_a_turned_neighbour_without_shoving_it() -> None:
    # Earlier pushes can leave a block on top turned by a few degrees; its ends then stick
    # out past its nominal side, and a block laid at the nominal spot landed in it and shot
    # both apart (a push game's tower fell on the next placement).
    with PhysicsTower.from_layout("111 111 111 111 111 111", seed=0) as pt:
        neighbour = pt.block_slots().index((1, 0))
        assert pt.extract((1, 0)).placed == (6, 0)
        pos, wxyz = pt.poses()
        turned = pybullet.getQuaternionFromEuler((0.0, 0.0, np.radians(3.0)))
        pybullet.resetBasePositionAndOrientation(pt._bodies[neighbour], (pos[neighbour] * pt._scale).tolist(),
                                                 turned, physicsClientId=pt._client)
        assert not pt.settle(1.0).collapsed
        before, _ = pt.poses()
        result = pt.extract((1, 2))
        after, _ = pt.poses()
        assert not result.collapsed and result.placed == (6, 1)
        assert neighbour not in result.moved_blocks
        assert np.linalg.norm(after[neighbour] - before[neighbour]) < 0.5e-3


def test_poses_are_real_metres_and_wxyz(fresh18: PhysicsTower) -> None:
    pos, quat = fresh18.poses()
    assert pos.shape == (54, 3) and quat.shape == (54, 4)
    dims = fresh18.block_dimensions()
    assert dims.shape == (54, 3)
    assert np.allclose(dims.mean(axis=0), BLOCK_MEAN, atol=2e-4)
    height = pos[:, 2].max() + dims[:, 2].max() / 2
    assert 0.25 < height < 0.28  # 18 levels of 14.6 mm
    assert np.abs(quat[:, 0]).min() > 0.7  # w first: blocks are upright, yawed 0 or 90 degrees
    levels = [lv for lv, _ in fresh18.block_slots()]
    assert levels == sorted(levels) and levels[0] == 0 and levels[-1] == 17


def test_frames_come_at_the_chosen_rate() -> None:
    frames: list[tuple[np.ndarray, np.ndarray]] = []
    with PhysicsTower.from_tower(Tower.initial(6), seed=0) as pt:
        result = pt.settle(1.0, early_stop=False, on_frame=lambda a, b: frames.append((a, b)), fps=30.0)
    assert abs(len(frames) - (1 + 30 * result.sim_seconds)) <= 1
    assert frames[0][0].shape == (18, 3) and frames[0][1].shape == (18, 4)


def test_variation_off_gives_identical_blocks() -> None:
    with PhysicsTower.from_tower(Tower.initial(3), variation=False) as pt:
        assert np.allclose(pt.block_dimensions(), BLOCK_MEAN)
        assert np.allclose(pt.block_masses(), 0.0129)
    with PhysicsTower.from_tower(Tower.initial(3), seed=0) as pt:
        assert not np.allclose(pt.block_dimensions(), BLOCK_MEAN)


# --- bad input -------------------------------------------------------------------------

@pytest.mark.parametrize("move, words", [((17, 0), "top level"), ((20, 0), "out of range"),
                                         ((2, 3), "slot 3"), ("a", "pair")])
def test_forbidden_move_is_refused_and_changes_nothing(fresh18: PhysicsTower, move, words: str) -> None:
    before_pos, before_quat = fresh18.poses()
    before_tower = fresh18.tower
    with pytest.raises(ValueError, match=words):
        fresh18.extract(move)
    after_pos, after_quat = fresh18.poses()
    assert fresh18.tower == before_tower
    assert np.array_equal(before_pos, after_pos) and np.array_equal(before_quat, after_quat)


def test_empty_slot_is_refused_and_changes_nothing() -> None:
    with PhysicsTower.from_layout("111 111 111 101 111", seed=0) as pt:
        before = pt.poses()
        tower = pt.tower
        with pytest.raises(ValueError, match="no block at level 1, slot 1"):
            pt.extract((1, 1))
        assert pt.tower == tower
        assert np.array_equal(before[0], pt.poses()[0])


def test_layout_that_cannot_stand_is_refused_like_tower_from_layout() -> None:
    with pytest.raises(ValueError) as rules:
        Tower.from_layout("111 001 111")
    with pytest.raises(ValueError) as physics:
        PhysicsTower.from_layout("111 001 111")
    assert str(physics.value) == str(rules.value)
    with pytest.raises(ValueError, match="digit"):
        PhysicsTower.from_layout("111 1x1")


def test_bad_mode_fps_and_seconds_are_refused(fresh18: PhysicsTower) -> None:
    tower = fresh18.tower
    with pytest.raises(ValueError, match="mode"):
        fresh18.extract((0, 0), mode="yank")
    with pytest.raises(ValueError, match="fps"):
        fresh18.extract((0, 0), fps=0)
    with pytest.raises(ValueError, match="max_seconds"):
        fresh18.settle(-1)
    assert fresh18.tower == tower


def test_callbacks_that_are_not_functions_are_refused_before_anything_moves(fresh18: PhysicsTower) -> None:
    before, tower = fresh18.poses(), fresh18.tower
    with pytest.raises(ValueError, match="on_frame must be a function"):
        fresh18.extract((0, 0), on_frame=5)
    with pytest.raises(ValueError, match="on_push must be a function"):
        fresh18.extract((0, 0), mode="push", on_push="x")
    with pytest.raises(ValueError, match="on_frame must be a function"):
        fresh18.settle(0.1, on_frame=[])
    with pytest.raises(ValueError, match="on_result must be a function"):
        fresh18.preview([(0, 0)], on_result=1)
    with pytest.raises(ValueError, match="moves must be a list"):
        fresh18.preview(5)
    assert fresh18.tower == tower
    assert np.array_equal(before[0], fresh18.poses()[0]) and np.array_equal(before[1], fresh18.poses()[1])


@pytest.mark.parametrize("tower, seed, words", [
    (Tower(()), 0, "1 to 150 levels"), (Tower((9,)), 0, "levels of 1 to 3 blocks"),
    (Tower.initial(151), 0, "1 to 150 levels"), (Tower.initial(3), -1, "seed must be"),
    (Tower.initial(3), 1.7, "seed must be"), (Tower.initial(3), None, "seed must be")])
def test_towers_and_seeds_a_world_cannot_be_built_from_are_refused(tower, seed, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        PhysicsTower(tower, seed=seed)


def test_collapsed_tower_refuses_further_moves() -> None:
    with PhysicsTower.from_tower(FULL18, seed=0) as pt:
        pt.extract((3, 1))
        assert pt.extract((3, 2)).collapsed
        with pytest.raises(ValueError, match="collapsed"):
            pt.extract((0, 0))


def test_closed_tower_refuses_calls() -> None:
    pt = PhysicsTower.from_tower(Tower.initial(3))
    pt.close()
    with pytest.raises(ValueError, match="closed"):
        pt.poses()


def test_second_thread_waits_for_the_first() -> None:
    """Two threads calling at once never interleave: the second waits for the lock."""
    with PhysicsTower.from_tower(Tower.initial(9), seed=0) as pt:
        inside = threading.Event()
        release = threading.Event()
        order: list[str] = []

        def slow_frame(pos: np.ndarray, quat: np.ndarray) -> None:
            if not inside.is_set():
                inside.set()
                assert release.wait(120), "the main thread never released the first frame"

        def first() -> None:
            pt.settle(0.2, early_stop=False, on_frame=slow_frame)
            order.append("settle")

        t = threading.Thread(target=first)
        t.start()
        assert inside.wait(120), "the settle never sent its first frame"
        got: list[str] = []
        t2 = threading.Thread(target=lambda: (pt.poses(), got.append("poses")))
        t2.start()
        t2.join(0.3)
        assert got == []  # still waiting: the settle holds the tower
        release.set()
        t.join(120)
        t2.join(120)
        assert order == ["settle"] and got == ["poses"]


def test_exploded_pose_raises_physics_error() -> None:
    with PhysicsTower.from_tower(Tower.initial(3), seed=0) as pt:
        # What a blown-up solver leaves behind: a block kilometres away.
        pybullet.resetBasePositionAndOrientation(pt._bodies[0], (1e4, 0, 0), (0, 0, 0, 1),
                                                 physicsClientId=pt._client)
        with pytest.raises(PhysicsError, match="rebuild"):
            pt.poses()
        with pytest.raises(PhysicsError):
            pt.settle(0.1)


def test_agreement_study_counts_add_up() -> None:
    from jenga_viz.benchmarks.physics import agreement_study

    study = agreement_study(games=2, levels=6, seed=0)
    rows = study["per_pattern_left"].values()
    assert sum(r["moves"] for r in rows) == study["moves"] > 0
    assert 0.0 <= study["zwick_agreement"] <= 1.0 and 0.0 <= study["com_agreement"] <= 1.0
    assert sum(study["confusion"]["zwick"].values()) == study["moves"]
    # a level left empty or on one side block is where the games end: pybullet says fallen
    for key in ("000", "100", "001"):
        if key in study["per_pattern_left"]:
            assert study["per_pattern_left"][key]["physics_collapse_rate"] > 0.5
    deep = agreement_study(games=1, levels=6, seed=0, policy="safe")
    assert deep["moves"] >= study["moves"] / 2 and deep["policy"] == "safe"


def test_fall_plays_the_collapse_out_after_the_verdict() -> None:
    with PhysicsTower.from_tower(FULL18, seed=0) as pt:
        pt.extract((3, 1))
        result = pt.extract((3, 2))
        assert result.collapsed
        top_before = pt.poses()[0][:, 2].max()
        frames = []
        count = pt.fall(1.0, on_frame=lambda a, b: frames.append(a[:, 2].max()), fps=30.0)
        assert count == len(frames) == 30
        assert pt.poses()[0][:, 2].max() < top_before - 0.05  # the top came down
        assert pt.tower.collapsed


def test_a_fixed_span_settle_stops_stepping_a_sleeping_world_and_gives_the_whole_span_result(monkeypatch) -> None:
    """Once Bullet has put every block to sleep, more steps change nothing: the settle stops stepping,
    and its result and the poses are those of stepping the whole span (the twin does)."""
    from jenga_viz.physics import world

    steps = {"count": 0}
    step = pybullet.stepSimulation

    def counted(*args, **kwargs):
        steps["count"] += 1
        return step(*args, **kwargs)

    monkeypatch.setattr(world.p, "stepSimulation", counted)
    runs = []
    for skip in (True, False):
        if not skip:
            monkeypatch.setattr(world.World, "_asleep", lambda self, last, now: False)
        with PhysicsTower.from_tower(FULL18, seed=0) as pt:
            steps["count"] = 0
            result = pt.settle(3.0, early_stop=False)
            runs.append((result, pt.poses(), steps["count"]))
    (skipped, poses, stepped), (whole, whole_poses, all_steps) = runs
    assert all_steps == pt.recipe.steps(3.0) and stepped < all_steps / 2  # it slept, and was not stepped on
    assert skipped == whole and skipped.sim_seconds == pytest.approx(3.0, abs=1e-3)
    assert np.array_equal(poses[0], whole_poses[0]) and np.array_equal(poses[1], whole_poses[1])


def test_the_teleport_settle_ends_no_sooner_than_a_lone_side_block_shows_it_tips() -> None:
    """The cliff below the chosen rule: a settle that ends at its second check (the "2-check" rule)
    finds level 0 of a 30-level tower, left on one side block, at rest before it has visibly begun to
    tip, and the tower is put to sleep standing; with the chosen rule (a third check) it falls."""
    from jenga_viz.benchmarks.recipes import CANDIDATES
    from jenga_viz.benchmarks.verdicts import lone_side_block_falls
    from jenga_viz.physics import RECIPE

    two_checks = next(r for r, _ in CANDIDATES if r.name == "wood + 2-check teleport settle")
    chosen = lone_side_block_falls(30, 0, within=1.5, recipe=RECIPE, keep=0, seed=1)
    early = lone_side_block_falls(30, 0, within=1.5, recipe=two_checks, keep=0, seed=1)
    assert chosen["fell"], chosen
    assert not early["fell"] and early["seconds"] < 0.04, early


@pytest.mark.slow
def test_every_lone_side_block_of_the_probe_falls_with_the_chosen_recipe() -> None:
    """The lone-block probe verdict's 48 towers (18, 30, 45 levels; four levels each; either side;
    two seeds): each level left on one side block falls, as with wood."""
    from jenga_viz.benchmarks.verdicts import lone_block_probe

    verdict = lone_block_probe()
    assert verdict.passed and verdict.figure == "48/48 fell", verdict.figure


def test_a_teleport_settles_sooner_than_woods_with_the_same_verdicts_and_a_tap_keeps_woods_rule() -> None:
    """The chosen recipe ends a teleport's settle once no block has left its 0.5 mm ball for 15 ms
    (from 0.03 s on): sooner than wood's velocity read, the same verdicts (a move that stands, one that topples).
    A tap still settles by wood's rule (a tower rings after a flick), so it is wood's tap to the bit."""
    from jenga_viz.physics import RECIPE, WOOD_RECIPE, MovePreview

    assert RECIPE.teleport_settle is not None and RECIPE.settle_rule == WOOD_RECIPE.settle_rule
    opening = [(0, 1), (4, 0), (7, 2), (2, 1)]
    runs = {}
    for recipe in (RECIPE, WOOD_RECIPE):
        with PhysicsTower.from_tower(Tower.initial(12), seed=3, recipe=recipe) as pt:
            stands = [pt.extract(m) for m in opening]
            topples = pt.extract((2, 0))  # level 2 left on one side block
            runs[recipe.name] = stands, topples, pt.tower.collapsed
        with PhysicsTower.from_tower(Tower.initial(12), seed=0, recipe=recipe) as pt:
            runs[recipe.name] += (MovePreview.of(pt.extract((6, 0), mode="tap")),)
    (quick, quick_top, quick_fell, quick_tap), (wood, wood_top, wood_fell, wood_tap) = runs[RECIPE.name], runs[WOOD_RECIPE.name]
    assert [r.collapsed for r in quick] == [r.collapsed for r in wood] == [False] * 4
    assert all(q.sim_seconds < w.sim_seconds for q, w in zip(quick, wood)), \
        ([q.sim_seconds for q in quick], [w.sim_seconds for w in wood])
    assert quick_top.collapsed and wood_top.collapsed and quick_fell and wood_fell
    assert quick_tap == wood_tap
