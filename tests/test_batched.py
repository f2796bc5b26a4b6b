"""BatchedTowers plays exactly the game Tower defines: property tests over random games,
plus hand-played games asserting patterns, masks and outcomes after each move."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jenga_viz.batched import BatchedTowers, _com_safe_slots, _com_stands
from jenga_viz.tower import (
    Tower,
    action_index,
    h_max_for,
    move_from_action,
    solo_outcome,
    stability_failure,
    versus_outcome,
)


def expected_safe_mask(tower: Tower, h_max: int) -> np.ndarray:
    mask = np.zeros(3 * h_max, dtype=bool)
    for move in tower.safe_moves():
        mask[action_index(move, h_max)] = True
    return mask


def assert_matches(bt: BatchedTowers, towers: list[Tower], moves: list[int]) -> None:
    """Every view of every batched tower equals what Tower says."""
    h = bt.h_max
    boards, masks, safe = bt.boards(), bt.action_masks(), bt.safe_action_masks()
    has_safe = bt.has_safe_move()
    for i, t in enumerate(towers):
        assert bt.tower(i) == t, f"tower {i}: batched {bt.tower(i)} vs Tower {t}"
        assert bt.heights[i] == t.height
        assert bt.collapsed[i] == t.collapsed
        assert bt.moves[i] == moves[i]
        row = np.zeros(h, dtype=np.uint8)
        row[: t.height] = t.levels
        np.testing.assert_array_equal(bt.patterns[i], row)
        np.testing.assert_array_equal(boards[i], t.board(h))
        np.testing.assert_array_equal(masks[i], t.action_mask(h))
        np.testing.assert_array_equal(safe[i], expected_safe_mask(t, h))
        assert has_safe[i] == t.has_safe_move()


@st.composite
def start_towers(draw: st.DrawFn, levels: int, stability: str) -> Tower:
    """A fresh tower, or one drawn from layout notation that stands and fits ``levels``."""
    if draw(st.booleans()):
        return Tower.initial(levels, stability)
    patterns = draw(st.lists(st.integers(1, 7), min_size=1, max_size=levels + 3))
    try:
        tower = Tower.from_layout(" ".join(format(p, "03b")[::-1] for p in reversed(patterns)), stability)
    except ValueError:
        return Tower.initial(levels, stability)
    return tower


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), stability=st.sampled_from(["zwick", "com"]), levels=st.integers(1, 5),
       pad=st.sampled_from([0, 0, 3]), n=st.integers(1, 5), n_steps=st.integers(1, 40))
def test_random_games_match_tower(data: st.DataObject, stability: str, levels: int, pad: int,
                                  n: int, n_steps: int) -> None:
    starts = [data.draw(start_towers(levels, stability)) for _ in range(n)]
    h = max([h_max_for(levels)] + [t.max_levels for t in starts]) + pad
    bt = BatchedTowers(n, levels, stability, h_max=h)
    towers = [Tower.initial(levels, stability)] * n
    moves = [0] * n
    assert_matches(bt, towers, moves)
    for i, t in enumerate(starts):
        bt.set_tower(i, t)
        towers[i] = t
    assert_matches(bt, towers, moves)
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    for _ in range(n_steps):
        actions = bt.sample_actions(rng)
        safe = bt.safe_action_masks()
        # Mostly safe moves (long games that reach the goal), some toppling, a few illegal.
        kinds = data.draw(st.lists(st.sampled_from(["safe", "safe", "safe", "safe", "legal", "any"]), min_size=n, max_size=n))
        for i, kind in enumerate(kinds):
            if kind == "safe" and safe[i].any():
                actions[i] = data.draw(st.sampled_from(np.flatnonzero(safe[i]).tolist()))
            elif actions[i] < 0 or kind == "any":
                actions[i] = data.draw(st.integers(0, 3 * h - 1))
            else:
                assert towers[i].is_legal(move_from_action(int(actions[i]), h)), "sampled an illegal move"
        result = bt.step(actions)
        for i, t in enumerate(towers):
            move = move_from_action(int(actions[i]), h)
            if t.collapsed:
                assert not (result.collapsed[i] or result.illegal[i] or result.goal[i])
                continue
            if t.is_legal(move):
                after = t.play(move)
                moves[i] += 1
                assert not result.illegal[i]
            else:
                after = Tower(t.levels, stability, collapsed=True)
                assert result.illegal[i]
            assert result.collapsed[i] == after.collapsed
            assert result.goal[i] == solo_outcome(after).goal
            if not result.illegal[i]:
                # The two-player verdict, vectorised: collapsed = the mover lost, goal = the opponent lost.
                verdict = versus_outcome(after)
                assert verdict.over == (result.collapsed[i] or result.goal[i])
                assert verdict.mover_lost == result.collapsed[i]
            towers[i] = after
        assert_matches(bt, towers, moves)
        if data.draw(st.booleans()):
            done = result.collapsed | result.goal
            bt.reset(done)
            for i in np.flatnonzero(done):
                towers[i], moves[i] = Tower.initial(levels, stability), 0
            assert_matches(bt, towers, moves)


@pytest.mark.parametrize("stability", ["zwick", "com"])
def test_long_safe_games_match_tower(stability: str) -> None:
    """Deep games: 6-level towers played with random safe moves to the goal (then reset)."""
    n, levels = 24, 6
    bt = BatchedTowers(n, levels, stability)
    towers, moves = [Tower.initial(levels, stability)] * n, [0] * n
    rng = np.random.default_rng(3)
    goals = 0
    for _ in range(60):
        safe = bt.safe_action_masks()
        actions = bt.sample_actions(rng)
        for i in range(n):
            if safe[i].any() and rng.random() < 0.95:
                actions[i] = rng.choice(np.flatnonzero(safe[i]))
        result = bt.step(actions)
        for i in range(n):
            towers[i] = towers[i].play(move_from_action(int(actions[i]), bt.h_max))
            moves[i] += 1
            assert result.goal[i] == solo_outcome(towers[i]).goal
        assert_matches(bt, towers, moves)
        goals += int(result.goal.sum())
        done = result.collapsed | result.goal
        bt.reset(done)
        for i in np.flatnonzero(done):
            towers[i], moves[i] = Tower.initial(levels, stability), 0
    assert goals >= n // 2


@settings(max_examples=200, deadline=None)
@given(levels=st.lists(st.integers(0, 7), min_size=2, max_size=10).filter(lambda lv: lv[-1] != 0))
def test_com_safe_moves_agree_with_tower_play(levels: list[int]) -> None:
    """The all-moves-at-once com analysis marks exactly the legal moves Tower.play survives,
    even on towers that could not stand (built directly, not from a layout)."""
    tower = Tower(tuple(levels), "com")
    h = len(levels) + 3
    patterns = np.zeros((1, h), dtype=np.uint8)
    patterns[0, : len(levels)] = levels
    got = _com_safe_slots(patterns, np.array([len(levels)]))[0]
    expected = np.zeros(h, dtype=np.uint8)
    for k, s in tower.legal_moves():
        if not tower.play((k, s)).collapsed:
            expected[k] |= 1 << s
    np.testing.assert_array_equal(got, expected)


def test_hand_played_zwick_game() -> None:
    """Three levels, zwick: pull the centre of level 0, then a side of level 1, then topple."""
    bt = BatchedTowers(1, 3)
    h = bt.h_max
    assert h == 7
    assert bt.action_masks()[0].nonzero()[0].tolist() == sorted(action_index((k, s), h) for k in (0, 1) for s in range(3))
    r = bt.step(np.array([action_index((0, 1), h)]))
    assert not (r.collapsed[0] or r.illegal[0] or r.goal[0])
    assert bt.tower(0).layout() == "100 111 111 101"
    assert bt.heights[0] == 4 and bt.moves[0] == 1
    # The top level (3) is unfinished, so level 2 is not takeable yet.
    assert not bt.action_masks()[0][action_index((2, 0), h)]
    r = bt.step(np.array([action_index((1, 0), h)]))
    assert bt.tower(0).layout() == "110 111 011 101"
    assert not r.collapsed[0]
    # Level 0 (101) has no safe removal; level 1 (011) one: slot 2, leaving the centre.
    assert bt.safe_action_masks()[0].nonzero()[0].tolist() == [action_index((1, 2), h)]
    r = bt.step(np.array([action_index((0, 0), h)]))
    assert r.collapsed[0] and not r.illegal[0] and not r.goal[0]
    assert bt.tower(0).layout() == "110 111 011 001"  # the block stays out
    assert bt.collapsed[0] and bt.moves[0] == 3
    assert not bt.action_masks()[0].any()


def test_goal_is_reported_when_no_safe_move_is_left() -> None:
    # Takeable: level 0 (010, no safe removal) and level 1 (011: slot 2 is safe). After
    # pulling it both hold the centre only, and the top (100 -> 110) stays unfinished.
    tower = Tower.from_layout("100 111 011 010")
    bt = BatchedTowers(1, 3)
    bt.set_tower(0, tower)
    assert bt.has_safe_move()[0]
    r = bt.step(np.array([action_index((1, 2), bt.h_max)]))
    assert bt.tower(0).layout() == "110 111 010 010"
    assert r.goal[0] and not r.collapsed[0]
    assert bt.tower(0) == tower.play((1, 2))
    assert not bt.has_safe_move()[0] and bt.action_masks()[0].any()


def test_com_game_reaches_goal() -> None:
    """Two levels, com: pulling the centre of level 0 leaves 101 under a full level, and
    pulling either side of it then tips the tower, so that is the goal."""
    bt = BatchedTowers(2, 2, "com")
    h = bt.h_max
    r = bt.step(np.full(2, action_index((0, 1), h)))
    assert bt.tower(0).layout() == "100 111 101"
    assert r.goal.tolist() == [True, True] and not r.collapsed.any()
    assert bt.has_safe_move().tolist() == [False, False]
    assert bt.action_masks()[0].sum() == 2 and not bt.safe_action_masks().any()
    r = bt.step(np.array([action_index((0, 0), h), action_index((2, 0), h)]))
    assert r.collapsed.tolist() == [True, True] and r.illegal.tolist() == [False, True]
    assert bt.tower(0).layout() == "100 111 001"  # fell with the block in hand: not placed
    assert bt.tower(1).layout() == "100 111 101"


def test_illegal_action_collapses_that_tower_only_and_keeps_its_blocks() -> None:
    bt = BatchedTowers(3, 4)
    h = bt.h_max
    before = bt.patterns.copy()
    top = action_index((3, 0), h)          # the top level is never takeable
    fine = action_index((0, 1), h)
    empty = action_index((5, 0), h)        # no block there
    r = bt.step(np.array([top, fine, empty]))
    assert r.illegal.tolist() == [True, False, True]
    assert r.collapsed.tolist() == [True, False, True]
    np.testing.assert_array_equal(bt.patterns[[0, 2]], before[[0, 2]])
    assert bt.moves.tolist() == [0, 1, 0]
    # Collapsed towers ignore further actions and report nothing.
    snapshot = bt.patterns.copy()
    r = bt.step(np.array([fine, action_index((1, 1), h), fine]))
    assert r.collapsed.tolist() == [False, False, False] and r.illegal.tolist() == [False, False, False]
    np.testing.assert_array_equal(bt.patterns[[0, 2]], snapshot[[0, 2]])
    # ... whatever number they are sent (sample_actions gives them -1).
    assert bt.sample_actions(np.random.default_rng(0))[[0, 2]].tolist() == [-1, -1]
    r = bt.step(np.array([-1, action_index((2, 1), h), 3 * h + 5]))
    assert r.collapsed.tolist() == [False, False, False]
    np.testing.assert_array_equal(bt.patterns[[0, 2]], snapshot[[0, 2]])
    with pytest.raises(ValueError, match="standing"):
        bt.step(np.array([0, -1, 0]))


@settings(max_examples=300, deadline=None)
@given(levels=st.lists(st.integers(0, 7), min_size=1, max_size=12))
def test_com_check_agrees_with_tower(levels: list[int]) -> None:
    """The vectorised centre-of-mass check says 'stands' exactly when Tower's does (empty levels included)."""
    h = len(levels) + 2
    patterns = np.zeros((2, h), dtype=np.uint8)
    patterns[0, : len(levels)] = levels
    patterns[1, : len(levels)] = levels[::-1]
    heights = np.array([len(levels), len(levels)])
    got = _com_stands(patterns, heights).tolist()
    assert got == [stability_failure(tuple(levels), "com") is None,
                   stability_failure(tuple(levels[::-1]), "com") is None]


def test_bad_input_raises_and_changes_nothing() -> None:
    bt = BatchedTowers(2, 3)
    before = bt.copy()
    for bad in ([0], [0, 3 * bt.h_max], [-1, 0], np.array([0.0, 1.0])):
        with pytest.raises(ValueError):
            bt.step(np.asarray(bad))
        np.testing.assert_array_equal(bt.patterns, before.patterns)
        assert not bt.collapsed.any() and not bt.moves.any()
    with pytest.raises(ValueError, match="h_max"):
        BatchedTowers(2, 3, h_max=5)
    with pytest.raises(ValueError, match="stability"):
        BatchedTowers(2, 3, "wobbly")
    with pytest.raises(ValueError, match="com model"):
        bt.set_tower(0, Tower.initial(3, "com"))
    with pytest.raises(ValueError, match="h_max"):
        bt.set_tower(0, Tower.initial(4))
    with pytest.raises(ValueError, match="out of range"):
        bt.set_tower(2, Tower.initial(3))
    np.testing.assert_array_equal(bt.patterns, before.patterns)


def test_reset_which_and_copy_are_independent() -> None:
    bt = BatchedTowers(3, 3)
    bt.step(np.full(3, action_index((0, 1), bt.h_max)))
    twin = bt.copy()
    bt.reset(np.array([True, False, True]))
    assert bt.moves.tolist() == [0, 1, 0]
    assert bt.tower(0) == Tower.initial(3) and bt.tower(1) != Tower.initial(3)
    assert twin.moves.tolist() == [1, 1, 1] and twin.tower(0) != Tower.initial(3)
    bt.reset([1])
    assert all(bt.tower(i) == Tower.initial(3) for i in range(3))
    # Stepping the copy changes the copy's boards and masks only.
    twin.step(np.full(3, action_index((1, 1), twin.h_max)))
    towers = [Tower.initial(3).play((0, 1)).play((1, 1))] * 3
    assert_matches(twin, towers, [2, 2, 2])
    assert_matches(bt, [Tower.initial(3)] * 3, [0, 0, 0])


def test_boards_into_float_buffer() -> None:
    bt = BatchedTowers(4, 5)
    rng = np.random.default_rng(1)
    for _ in range(5):
        bt.step(bt.sample_actions(rng))
    out = np.full((4, bt.h_max, 3), 9.0, dtype=np.float32)
    assert bt.boards(out=out) is out
    np.testing.assert_array_equal(out, bt.boards().astype(np.float32))
    with pytest.raises(ValueError, match="shape"):
        bt.boards(out=np.zeros((4, bt.h_max, 2), dtype=np.float32))


@pytest.mark.parametrize("rounds", [0, 3])
def test_sample_actions_is_uniform_over_legal_moves(rounds: int) -> None:
    tower = Tower.from_layout("110 111 011 101")  # legal: (0,0), (0,2), (1,1), (1,2)
    n = 8000
    bt = BatchedTowers(n, 3)
    for i in range(n):
        bt.set_tower(i, tower)
    actions = bt.sample_actions(np.random.default_rng(7), rounds=rounds)
    legal = sorted(action_index(m, bt.h_max) for m in tower.legal_moves())
    values, counts = np.unique(actions, return_counts=True)
    assert values.tolist() == legal
    # Each of the 4 moves expects 2000 draws (sd ~39); 5 sd either side.
    assert np.all(np.abs(counts - n / 4) < 200), counts
    bt.collapsed[0] = True
    assert bt.sample_actions(np.random.default_rng(0), rounds=rounds)[0] == -1


def test_bench_rules_prints_its_figures_as_json(capsys: pytest.CaptureFixture[str]) -> None:
    """The benchmark command runs end to end (a smoke run: no speed is asserted here)."""
    import json

    from jenga_viz.cli import main

    assert main(["bench", "rules", "--json", "--levels", "4", "--seconds", "0.05", "--repeats", "1",
                 "--batch", "8", "32"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["batch_size"] == 32 and set(figures["batched_by_size"]) == {"8", "32"}
    assert figures["single_env_steps_per_s"] > 0 and figures["batched_moves_per_s"] > 0
    assert figures["machine"]["nproc"] >= 1 and figures["levels"] == 4
    assert main(["bench", "rules", "--seconds", "0"]) == 2
