"""Previews and careful pushes (issue 12): see the physics before you pull, feel it when you push.

What a user would see go wrong: the Risk overlay says a block is safe and pulling it
topples the tower; asking for a preview nudges the tower; a careful push drags the tower
anyway, or gives up on a block that would have come out.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal

import numpy as np
import pytest

from jenga_viz import physics_preview
from jenga_viz.physics import MovePreview, PhysicsTower
from jenga_viz.tower import Tower

OPENING = [(0, 1), (4, 0), (7, 2)]


def _tower(seed: int = 3, levels: int = 12) -> PhysicsTower:
    pt = PhysicsTower.from_tower(Tower.initial(levels), seed=seed)
    for move in OPENING:
        assert not pt.extract(move).collapsed
    return pt


def test_preview_verdicts_equal_what_the_moves_then_do_on_twin_towers() -> None:
    moves = [(1, 1), (3, 2), (5, 0), (9, 1), (4, 2)]  # (4, 2) leaves level 4 on its centre alone: still stands
    with _tower() as pt:
        previews = pt.preview(moves)
    assert list(previews) == moves
    for move in moves:
        with _tower() as twin:
            result = twin.extract(move)
        got = previews[move]
        assert got.error is None
        assert (got.collapsed, got.reason, got.max_drift_mm, got.peak_force_n) == \
            (result.collapsed, result.reason, result.max_drift_mm, result.peak_force_n), move


def test_a_preview_leaves_the_tower_bit_identical_to_a_twin_that_never_previewed() -> None:
    with _tower() as pt, _tower() as twin:
        before = pt.poses()
        pt.preview()  # every legal move
        after = pt.poses()
        assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
        assert pt.tower == twin.tower
        mine, theirs = pt.extract((2, 0)), twin.extract((2, 0))
        assert (mine.collapsed, mine.sim_seconds, mine.max_drift_mm) == \
            (theirs.collapsed, theirs.sim_seconds, theirs.max_drift_mm)
        assert np.array_equal(pt.poses()[0], twin.poses()[0]) and np.array_equal(pt.poses()[1], twin.poses()[1])


def test_a_toppling_move_is_predicted_as_toppling() -> None:
    with _tower() as pt:
        assert not pt.extract((2, 1)).collapsed  # level 2 is now 101
        previews = pt.preview()
        assert previews[(2, 0)].collapsed and previews[(2, 2)].collapsed  # a lone side block
        assert "level" in previews[(2, 0)].reason
        toppling = {m for m, v in previews.items() if v.collapsed}
        assert toppling == {m for m in pt.tower.legal_moves() if pt.tower.play(m).collapsed}  # as the rules say
        assert pt.extract((2, 0)).collapsed  # and so it does


def test_preview_runs_every_legal_move_by_default_and_reports_each_as_it_arrives() -> None:
    seen: list[tuple[int, int]] = []
    with PhysicsTower.from_tower(Tower.initial(6), seed=0) as pt:
        previews = pt.preview(on_result=lambda move, preview: seen.append(move), workers=2)
        assert sorted(previews) == sorted(pt.tower.legal_moves())
        assert sorted(seen) == sorted(previews)
        assert all(isinstance(v, MovePreview) and v.error is None for v in previews.values())


def test_previews_at_lower_priority_run_their_workers_niced_and_answer_the_same() -> None:
    """The page previews at +5 niceness (clicks first on a busy machine); the verdicts do not change."""
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    seen: list[int] = []
    others = {w.pid for w in multiprocessing.active_children()}  # anything an earlier test left running

    def niceness(move: tuple[int, int], preview: MovePreview) -> None:
        seen.extend(os.getpriority(os.PRIO_PROCESS, w.pid) for w in multiprocessing.active_children()
                    if w.pid not in others)

    moves = [(1, 1), (3, 2), (2, 0)]
    with _tower(levels=9) as pt:
        niced = pt.preview(moves, on_result=niceness, workers=2, nice=5)
        plain = pt.preview(moves, workers=2)
        with pytest.raises(ValueError, match="nice must be a whole number from 0 to 19"):
            pt.preview(moves, nice=-1)
    assert seen and set(seen) == {min(19, mine + 5)}
    assert niced == plain


def test_a_dead_preview_worker_is_reported_and_its_moves_previewed_again() -> None:
    killed: list[int] = []
    others = {w.pid for w in multiprocessing.active_children()}  # anything an earlier test left running

    def kill_a_worker(move: tuple[int, int], preview: MovePreview) -> None:
        if not killed:
            workers = [p for p in multiprocessing.active_children() if p.is_alive() and p.pid not in others]
            os.kill(workers[0].pid, signal.SIGKILL)
            killed.append(workers[0].pid)

    rebuilt = physics_preview.FAILURES["pools_rebuilt"]
    with _tower(levels=9) as pt:
        previews = pt.preview(on_result=kill_a_worker, workers=2)
        assert killed
        assert physics_preview.FAILURES["pools_rebuilt"] == rebuilt + 1
        assert sorted(previews) == sorted(pt.tower.legal_moves())
        assert all(v.error is None for v in previews.values())
        with _tower(levels=9) as twin:  # and the answers are still the real ones
            result = twin.extract((1, 1))
        assert previews[(1, 1)].max_drift_mm == result.max_drift_mm


@pytest.mark.parametrize("bad, words", [((12, 0), "top level"), ((0, 1), "no block"), ((0, 5), "slot 5"),
                                        ("x", "pair")])
def test_preview_of_an_illegal_move_is_refused_and_changes_nothing(bad, words: str) -> None:
    with _tower() as pt:
        before, tower = pt.poses(), pt.tower
        with pytest.raises(ValueError, match=words):
            pt.preview([(1, 1), bad])
        assert pt.tower == tower and np.array_equal(before[0], pt.poses()[0])
        with pytest.raises(ValueError, match="careful"):
            pt.preview(mode="teleport", careful=True)
        with pytest.raises(ValueError, match="workers"):
            pt.preview([(1, 1)], workers=0)


def test_preview_of_a_collapsed_or_closed_tower_is_refused() -> None:
    with PhysicsTower.from_tower(Tower.initial(6), seed=0) as pt:
        pt.extract((1, 1))
        assert pt.extract((1, 0)).collapsed
        with pytest.raises(ValueError, match="collapsed"):
            pt.preview()
    with pytest.raises(ValueError, match="closed"):
        pt.preview()


# --- careful pushes ------------------------------------------------------------------------

def test_a_careful_push_of_a_tight_block_is_abandoned_before_the_tower_moves() -> None:
    # Seed 0, 12 levels: block (6, 0) is a tight one; a plain push drags the tower 33 mm.
    with PhysicsTower.from_tower(Tower.initial(12), seed=0) as pt:
        before_pos, _ = pt.poses()
        tower = pt.tower
        index = pt.block_slots().index((6, 0))
        result = pt.extract((6, 0), mode="push", careful=True)
        after_pos, _ = pt.poses()
        assert result.abandoned and not result.collapsed and result.placed is None
        assert pt.tower == tower  # the rules state is unchanged: the block is still in its slot
        assert pt.block_slots()[index] == (6, 0)
        others = np.arange(len(before_pos)) != index
        assert np.linalg.norm(after_pos - before_pos, axis=1)[others].max() < 0.002
        assert 0.0 < result.pushed_mm < 10.0 and result.peak_force_n > 0.0
        assert "stopped after" in result.reason
        # ... and, as the official rules ask, the tried block is pushed back into its slot.
        assert np.linalg.norm(after_pos[index] - before_pos[index]) < 0.7e-3 < result.pushed_mm * 1e-3
    with PhysicsTower.from_tower(Tower.initial(12), seed=0) as plain:
        dragged = plain.extract((6, 0), mode="push")
        assert dragged.max_displacement_mm > 10.0  # what careful pushing spared the tower


def test_a_careful_push_of_a_loose_block_runs_through() -> None:
    with PhysicsTower.from_tower(Tower.initial(12), seed=2) as pt:
        result = pt.extract((6, 0), mode="push", careful=True)
        assert not result.abandoned and not result.collapsed
        assert result.placed == (12, 0) and pt.tower.levels[6] == 0b110
        assert result.max_displacement_mm < 1.0


@pytest.mark.parametrize("slot", [0, 1, 2])
def test_a_block_over_a_centre_only_level_is_taken_before_it_tips(slot: int) -> None:
    # Level 3 holds only its centre: a level-4 block pushed 12.5 mm (half a block's width)
    # along its axis would have its centre past that support's edge. The hand takes it
    # before then (seed 1: pushed 41 mm as before, (4, 1) tipped and the tower fell).
    with PhysicsTower.from_layout("111 111 111 111 111 111 010 111 111 111", seed=1) as pt:
        result = pt.extract((4, slot), mode="push")
        assert not result.collapsed, result.reason
        assert result.placed == (10, 0)
        assert 5.0 < result.pushed_mm < 12.5


def test_after_an_abandoned_push_another_block_can_be_played() -> None:
    with PhysicsTower.from_tower(Tower.initial(12), seed=0) as pt:
        assert pt.extract((6, 0), mode="push", careful=True).abandoned
        result = pt.extract((6, 1), mode="push", careful=True)
        # Seed 0: the centre is loose (it carries nothing once the tight side stopped): it runs through.
        assert not result.collapsed and not result.abandoned and result.placed == (12, 0)


def test_push_reports_the_pusher_and_the_force_as_it_moves() -> None:
    seen: list[tuple[np.ndarray, np.ndarray, float]] = []
    with PhysicsTower.from_tower(Tower.initial(12), seed=2) as pt:
        start = pt.poses()[0][pt.block_slots().index((6, 0))]
        result = pt.extract((6, 0), mode="push", careful=True, on_push=lambda a, q, f: seen.append((a, q, f)))
    assert len(seen) > 10
    travel = [float(np.dot(a - start, (0.0, 1.0, 0.0))) for a, _, _ in seen]  # level 6 is pushed along +y
    assert travel == sorted(travel) and travel[-1] - travel[0] > 0.03
    assert max(f for _, _, f in seen) <= result.peak_force_n * 1.5 and max(f for _, _, f in seen) > 0.0


def test_careful_is_only_for_pushes() -> None:
    with PhysicsTower.from_tower(Tower.initial(6), seed=0) as pt:
        before = pt.poses()[0]
        with pytest.raises(ValueError, match="careful"):
            pt.extract((1, 1), mode="teleport", careful=True)
        with pytest.raises(ValueError, match="a tap is over before the tower answers"):
            pt.extract((1, 1), mode="tap", careful=True)
        with pytest.raises(ValueError, match="a feel move is careful already"):
            pt.extract((1, 1), mode="feel", careful=True)
        with pytest.raises(ValueError, match="'teleport', 'push', 'tap'"):
            pt.extract((1, 1), mode="flick")
        with pytest.raises(ValueError, match="careful"):
            pt.preview([(1, 1)], mode="tap", careful=True)
        assert pt.tower == Tower.initial(6) and np.array_equal(pt.poses()[0], before)


# --- taps ------------------------------------------------------------------------------------

def test_a_tap_gets_out_the_tight_block_a_careful_push_stopped_at() -> None:
    # Seed 0, 12 levels: (6, 0) carries the level above (a plain push drags the tower 33 mm,
    # a careful one stops). Flicked out at 2 m/s, friction has ~20 ms to drag that level along.
    with PhysicsTower.from_tower(Tower.initial(12), seed=0) as pt:
        assert pt.extract((6, 0), mode="push", careful=True).abandoned
        tapped = pt.extract((6, 0), mode="tap")
        assert not tapped.collapsed and not tapped.abandoned, tapped.reason
        assert tapped.placed == (12, 0) and pt.tower.levels[6] == 0b110
        assert tapped.max_displacement_mm < 2.0
        assert tapped.peak_force_n > 0.0 and tapped.pushed_mm > 30.0


def test_a_feel_move_is_a_careful_push_and_a_tap_when_it_stops() -> None:
    # Seed 0, 12 levels: (6, 0) is tight (above). Felt, it is the careful push that stops
    # and then the tap, bit for bit as on a twin that plays the two itself.
    twins = [PhysicsTower.from_tower(Tower.initial(12), seed=0) for _ in range(2)]
    with twins[0] as pt, twins[1] as twin:
        felt = pt.extract((6, 0), mode="feel")
        pushed = twin.extract((6, 0), mode="push", careful=True)
        tapped = twin.extract((6, 0), mode="tap")
        assert pushed.abandoned and felt.tapped and not felt.abandoned and not felt.collapsed, felt.reason
        assert felt.placed == tapped.placed == (12, 0) and pt.tower == twin.tower
        assert np.array_equal(pt.poses()[0], twin.poses()[0]) and np.array_equal(pt.poses()[1], twin.poses()[1])
        assert felt.peak_force_n == max(pushed.peak_force_n, tapped.peak_force_n)
        assert felt.sim_seconds == pytest.approx(pushed.sim_seconds + tapped.sim_seconds)
        assert felt.pushed_mm == pytest.approx(pushed.pushed_mm + tapped.pushed_mm)
        # Measured from before the push: the nudge of the stopped push counts too (2.7 mm).
        assert tapped.max_displacement_mm <= felt.max_displacement_mm < 4.0
    # Seed 2: (6, 0) is loose, the careful push runs through, and nothing is tapped.
    twins = [PhysicsTower.from_tower(Tower.initial(12), seed=2) for _ in range(2)]
    with twins[0] as pt, twins[1] as twin:
        felt = pt.extract((6, 0), mode="feel")
        pushed = twin.extract((6, 0), mode="push", careful=True)
        assert not felt.tapped and felt.placed == (12, 0)
        assert dataclasses.replace(felt, wall_seconds=0.0) == dataclasses.replace(pushed, wall_seconds=0.0)
        assert np.array_equal(pt.poses()[0], twin.poses()[0])


def test_taps_leave_a_fresh_tower_where_slow_pushes_drag_it() -> None:
    # Every legal block of a fresh 6-level tower, each from the untouched tower (seed 0):
    # plain pushes at 50 mm/s topple it or drag another block 5 mm or more (7 of 15, the
    # tight blocks); taps topple nothing and leave every other block within 2.5 mm.
    with PhysicsTower.from_tower(Tower.initial(6), seed=0) as pt:
        pushes = pt.preview(mode="push")
        taps = pt.preview(mode="tap")
    assert set(pushes) == set(taps) == set(Tower.initial(6).legal_moves())
    assert not any(p.collapsed for p in taps.values())
    assert max(p.max_displacement_mm for p in taps.values()) < 2.5
    dragged = [m for m, p in pushes.items() if p.collapsed or p.max_displacement_mm > 5.0]
    assert len(dragged) >= len(pushes) // 3, dragged


def test_the_checked_move_does_not_depend_on_how_many_are_previewed_at_once():
    # 12 levels, seed 4, careful pushes: the shipped agent's first four choices are tight blocks
    # (their pushes stop), so one preview at a time takes five rounds and four at a time two.
    from jenga_viz.agent.api import Agent, default_checkpoint
    from jenga_viz.agent.checked import TowerPreviews, checked_move

    agent = Agent.load(default_checkpoint(12), levels=12)
    first = agent.best_move(Tower.initial(12))
    with PhysicsTower.from_tower(Tower.initial(12), seed=4) as pt:
        game = TowerPreviews(pt, mode="push", careful=True)
        one_at_a_time = checked_move(agent, game, top=1)
        four_at_a_time = checked_move(agent, game, top=4)
    assert one_at_a_time.overruled and one_at_a_time.first_choice == first
    assert one_at_a_time.previews[first].abandoned and one_at_a_time.rank >= 2, one_at_a_time.rank
    assert (one_at_a_time.move, one_at_a_time.rank) == (four_at_a_time.move, four_at_a_time.rank)
    assert "overruled the network" in one_at_a_time.status()


# --- a preview is its move, bit for bit -----------------------------------------------------

@pytest.mark.parametrize("case", ["stands", "topples", "careful push stops", "tap"])
def test_a_preview_equals_its_move_bit_for_bit(case: str) -> None:
    """Every figure of the preview (the settle's end included: ``sim_seconds``) is the move's, to the bit."""
    levels, seed, before, move, mode, careful = {
        "stands": (12, 3, OPENING, (5, 0), "teleport", False),
        "topples": (12, 3, OPENING + [(2, 1)], (2, 0), "teleport", False),  # level 2 left on one side block
        "careful push stops": (12, 0, [], (6, 0), "push", True),  # (6, 0) carries the level above
        "tap": (12, 0, [], (6, 0), "tap", False),
    }[case]
    with PhysicsTower.from_tower(Tower.initial(levels), seed=seed) as pt:
        for m in before:
            assert not pt.extract(m).collapsed
        preview = pt.preview([move], mode=mode, careful=careful)[move]
        result = pt.extract(move, mode=mode, careful=careful)
    assert preview.error is None
    assert preview == MovePreview.of(result)
    assert {"stands": not result.collapsed and not result.abandoned, "topples": result.collapsed,
            "careful push stops": result.abandoned and not result.collapsed,
            "tap": not result.collapsed and result.placed is not None}[case]
    assert 0.0 < preview.sim_seconds < 2.0
