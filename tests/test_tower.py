"""The rules engine, tested as played games (pgx style) plus encodings and bad input."""

from __future__ import annotations

import random

import numpy as np
import pytest

from jenga_viz.tower import (
    REWARD_PRESETS,
    SOLO_GOES_ON,
    VERSUS_GOES_ON,
    RewardConfig,
    Tower,
    action_index,
    direction_channel,
    format_layout,
    move_from_action,
    parse_layout,
    reward,
    solo_outcome,
    versus_illegal,
    versus_outcome,
)


def play_all(tower: Tower, moves: list[tuple[int, int]]) -> Tower:
    for m in moves:
        tower = tower.play(m)
    return tower


# --- played games -----------------------------------------------------------------

def test_three_level_game_board_mask_and_reward_after_each_move() -> None:
    t = Tower.initial(3)
    assert t.layout() == "111 111 111"
    assert t.h_max == 7
    # Top full: levels 0 and 1 are takeable, level 2 (top) is not.
    assert t.legal_moves() == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    mask = t.action_mask()
    assert mask.sum() == 6 and mask[action_index((1, 2), 7)] and not mask[action_index((2, 0), 7)]

    # Move 1: side block of level 0 goes to slot 0 of a new level 3.
    t = t.play((0, 0))
    assert t.layout() == "100 111 111 011" and not t.collapsed
    # Top unfinished: levels 0 and 1 only (level 2 is under the unfinished top).
    assert t.legal_moves() == [(0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    assert reward(t, 1, goal_reached=False) == 1.0
    board = t.board()
    assert board.shape == (7, 3)
    assert board[7 - 1 - 3].tolist() == [1, 0, 0]  # row 3 is level 3
    assert board[6].tolist() == [0, 1, 1]  # bottom row is level 0

    # Move 2: the other side of level 0 -> [0,1,0], a centre-only level.
    t = t.play((0, 2))
    assert t.layout() == "110 111 111 010"
    assert reward(t, 2, goal_reached=False) == 2 + 2 * 1
    assert t.legal_moves() == [(0, 1), (1, 0), (1, 1), (1, 2)]
    assert t.safe_moves() == [(1, 0), (1, 1), (1, 2)]  # level 0's lone centre would topple

    # Move 3: pulling that centre empties level 0: the tower falls with the block in hand.
    fell = t.play((0, 1))
    assert fell.collapsed and fell.legal_moves() == [] and "level 0" in (fell.failure or "")
    assert fell.layout() == "110 111 111 000"  # the block never reached the top
    assert reward(fell, 3, goal_reached=False) == -10.0
    assert reward(fell, 3, goal_reached=False, preset="ros") == -50.0


def test_top_fills_in_slot_order_then_unlocks_the_level_below() -> None:
    t = play_all(Tower.initial(3), [(0, 0), (1, 0), (0, 2)])
    assert t.layout() == "111 111 011 010"
    # The top (level 3) is complete: levels 0..2 are takeable, the top is not.
    assert {m[0] for m in t.legal_moves()} == {0, 1, 2}
    t = t.play((2, 0))
    assert t.layout() == "100 111 011 011 010"
    # A new top was started: level 3 is under the unfinished top, still levels 0..2.
    assert {m[0] for m in t.legal_moves()} == {0, 1, 2}
    t = t.play((2, 1))
    assert t.collapsed  # level 2 left with one side block ([0,0,1])
    assert t.layout() == "100 111 001 011 010"  # the block was in hand: not placed


def test_completing_the_top_unlocks_the_level_under_it() -> None:
    t = play_all(Tower.initial(3), [(0, 0), (1, 0), (0, 2), (2, 0), (2, 2), (1, 2)])
    assert not t.collapsed
    assert t.layout() == "111 111 010 010 010"
    assert {m[0] for m in t.legal_moves()} == {0, 1, 2, 3}
    assert t.safe_moves() == [(3, 0), (3, 1), (3, 2)]


def test_side_block_alone_topples_and_sides_pattern_is_dead() -> None:
    t = Tower.initial(4).play((1, 1))  # level 1 -> [1,0,1]
    assert not t.collapsed
    assert t.level_counts() == (0, 1)
    assert reward(t, 1, goal_reached=False) == 1 - 2
    fell = t.play((1, 0))
    assert fell.collapsed and "one side block" in (fell.failure or "")
    assert (1, 0) not in t.safe_moves() and (1, 2) not in t.safe_moves()


def test_goal_reward_when_no_safe_move_is_left() -> None:
    t = Tower.from_layout("111 010 010")
    assert not t.has_safe_move() and t.safe_moves() == []
    assert reward(t, 7, goal_reached=True) == 10.0
    assert reward(t, 7, goal_reached=True, preset="ros") == 100.0
    custom = RewardConfig(fell=-1.0, goal=1.0, pattern_weight=0.5)
    assert reward(t, 7, goal_reached=False, preset=custom) == 7 + 0.5 * 2


def test_seed_figure_one_layout() -> None:
    t = Tower.from_layout("001 111 011 010 101")
    assert t.levels == (0b101, 0b010, 0b110, 0b111, 0b100)
    assert t.layout() == "001 111 011 010 101"
    assert t.block_count == 9 and t.h_max == 7
    # The top holds only slot 2: the next block goes into slot 0, then slot 1.
    t2 = t.play((2, 1))
    assert t2.collapsed  # level 2 left holding one side block, with the block in hand
    assert t2.layout() == "001 111 001 010 101"
    t3 = t.play((0, 0))
    assert t3.collapsed  # level 0 left holding one side block


def test_random_games_keep_block_count_and_end() -> None:
    rng = random.Random(3)
    for levels in (3, 5, 10, 18):
        for stability in ("zwick", "com"):
            t = Tower.initial(levels, stability)
            for _ in range(400):
                moves = t.legal_moves()
                if not moves:
                    break
                t = t.play(rng.choice(moves))
                assert t.block_count in (3 * levels, 3 * levels - 1)
                assert t.height <= t.h_max
                if t.collapsed:
                    break
            assert t.collapsed or not t.legal_moves()


def test_two_player_outcome_of_a_played_game() -> None:
    # Top first: a full top, a dead 010, and 110 at the bottom. The only safe move, (0, 0),
    # leaves two dead levels: the opponent has only toppling moves, so the mover wins.
    t = Tower.from_layout("111 010 110")
    assert versus_outcome(t) == VERSUS_GOES_ON
    won = versus_outcome(t.play((0, 0)))
    assert won.over and not won.mover_lost and "only toppling moves" in won.reason
    lost = versus_outcome(t.play((0, 1)))  # leaves one side block on level 0
    assert lost.over and lost.mover_lost and "toppled" in lost.reason and "level 0" in lost.reason
    # The physics may overrule the fall, never the rest.
    assert versus_outcome(t.play((0, 0)), fell=True).mover_lost
    assert not versus_outcome(Tower.initial(4).play((0, 0)), fell=False).over


def test_the_rules_end_the_game_and_say_what_it_returns() -> None:
    """A played game, the end asked of the rules after each move (solo and two-player)."""
    t = Tower.from_layout("111 010 110")          # top first; the only safe move is (0, 0)
    assert not t.is_terminal() and solo_outcome(t) == SOLO_GOES_ON
    assert versus_outcome(t).returns == (0.0, 0.0)
    goal = t.play((0, 0))                         # stands, and every pull left topples
    assert goal.is_terminal() and not goal.collapsed
    assert solo_outcome(goal) == (True, False, True, None)
    won = versus_outcome(goal)
    assert won.returns == (1.0, -1.0) and won.loser_reason == "only toppling moves"
    fell = t.play((0, 1))                         # level 0 left on one side block
    assert fell.is_terminal()
    assert solo_outcome(fell) == (True, True, False, "level 0 holds one side block (100)")
    lost = versus_outcome(fell)
    assert lost.returns == (-1.0, 1.0) and lost.loser_reason == "level 0 holds one side block (100)"
    # The physics can overrule the fall (either way), never whether a safe move is left.
    assert solo_outcome(goal, fell=True) == (True, True, False, None)
    assert solo_outcome(Tower.initial(4).play((0, 0)), fell=False) == SOLO_GOES_ON
    assert solo_outcome(goal, fell=False).goal
    # Nothing legal at all: the loser's reason says so.
    done = Tower.from_layout("110 111")
    assert not done.legal_moves() and versus_outcome(done).loser_reason == "no legal move"
    assert versus_illegal("action 99 is out of range").returns == (-1.0, 1.0)


def test_max_levels_bounds_every_game() -> None:
    rng = random.Random(5)
    for levels in (3, 6, 9):
        for _ in range(30):
            t = Tower.initial(levels)
            bound = t.max_levels
            while t.safe_moves():
                t = t.play(rng.choice(t.safe_moves()))
                assert t.height <= bound and t.max_levels <= bound


# --- stability models ----------------------------------------------------------------

@pytest.mark.parametrize(
    "pattern, zwick, com",
    [
        ("111", True, True),
        ("011", True, True),
        ("110", True, True),
        ("101", True, True),
        ("010", True, True),
        ("100", False, False),
        ("001", False, False),
        ("000", False, False),
    ],
)
def test_level_pattern_table(pattern: str, zwick: bool, com: bool) -> None:
    layout = f"111 111 {pattern} 111"
    for stability, expected in (("zwick", zwick), ("com", com)):
        if expected:
            assert Tower.from_layout(layout, stability).layout() == layout
        else:
            with pytest.raises(ValueError, match="could not stand"):
                Tower.from_layout(layout, stability)


def test_com_is_stricter_than_zwick_when_the_load_is_off_centre() -> None:
    # Level 0 (even, across x) is centre-only: support x in (-0.5, 0.5) block widths.
    # Above: odd level 1 (x = 0 for all its blocks) and even level 2 holding slot 2 (x = +1).
    # Full level 1: centre of mass x = 1/4, inside: stands.
    assert not Tower.from_layout("001 111 010", "com").collapsed
    # One block on level 1: x = 1/2, exactly on the edge: com says it tips, zwick not.
    assert not Tower.from_layout("001 010 010", "zwick").collapsed
    with pytest.raises(ValueError, match="centre of mass above level 0"):
        Tower.from_layout("001 010 010", "com")


def test_zwick_and_com_agree_on_every_reachable_five_level_position_with_full_levels_above() -> None:
    # On full towers with one changed level, the models agree (the table above); they
    # diverge only on off-centre loads. This guards the com arithmetic's sign conventions.
    for pattern in ("011", "110", "101", "010"):
        for level in range(4):
            groups = ["111"] * 5
            groups[4 - level] = pattern
            text = " ".join(groups)
            assert Tower.from_layout(text, "com").layout() == text


def test_com_and_zwick_give_the_same_verdict_on_every_reachable_move() -> None:
    # Claimed in the README: from a full tower, the level under an unfinished top is always
    # full, so loads stay near the centre and the two models never disagree in play.
    rng = random.Random(7)
    moves = 0
    for _ in range(400):
        t = Tower.initial(rng.choice([3, 5, 10, 18]))
        while t.legal_moves():
            m = rng.choice(t.safe_moves() or t.legal_moves()) if rng.random() < 0.9 else rng.choice(t.legal_moves())
            by_zwick, by_com = t.play(m), Tower(t.levels, "com").play(m)
            assert by_zwick.collapsed == by_com.collapsed, (t.layout(), m)
            moves += 1
            if by_zwick.collapsed:
                break
            t = by_zwick
    assert moves > 5000


# --- encodings --------------------------------------------------------------------

def test_layout_round_trip() -> None:
    rng = random.Random(0)
    for _ in range(200):
        groups = ["".join(rng.choice("01") for _ in range(3)) for _ in range(rng.randint(1, 20))]
        text = " ".join(groups)
        assert format_layout(parse_layout(text)) == text


@pytest.mark.parametrize("board", [[[2, 2, 2], [1, 1, 1]], [[-1, 1, 1], [1, 1, 1]], [[0.5, 1, 1], [1, 1, 1]],
                                   [[float("nan"), 1, 1], [1, 1, 1]]])
def test_a_board_with_entries_other_than_0_and_1_is_refused(board) -> None:
    # [[2, 2, 2], [1, 1, 1]] used to come back as one level: the row of 2s read as empty.
    with pytest.raises(ValueError, match="board entries must be 0"):
        Tower.from_board(np.array(board))


@pytest.mark.parametrize("call, words", [
    (lambda t: t.ros_block((1.5, 0)), "pair of whole numbers"), (lambda t: t.ros_block("ab"), "pair"),
    (lambda t: t.ros_block(None), "pair"), (lambda t: t.move_from_ros_block("x"), "ROS block is a whole number"),
    (lambda t: t.move_from_ros_block(1.5), "ROS block is a whole number"),
    (lambda t: action_index((1.5, 0), 13), "pair of whole numbers"), (lambda t: action_index(None, 13), "pair"),
    (lambda t: move_from_action(1.7, 13), "action is a whole number"),
    (lambda t: move_from_action(None, 13), "action is a whole number")])
def test_move_and_action_conversions_refuse_what_is_not_a_whole_number(call, words: str) -> None:
    # Floats used to be truncated (or give 31.5), strings and None a TypeError.
    with pytest.raises(ValueError, match=words):
        call(Tower.initial(5))


def test_board_and_action_index_round_trip() -> None:
    t = play_all(Tower.initial(5), [(0, 0), (1, 1), (0, 2)])
    h = t.h_max
    assert h == 13
    assert Tower.from_board(t.board()) == t
    for level in range(h):
        for slot in range(3):
            a = action_index((level, slot), h)
            assert move_from_action(a, h) == (level, slot)
    # Row 0 is the highest possible level; the flat index counts rows from the top.
    assert action_index((h - 1, 0), h) == 0
    assert action_index((0, 2), h) == 3 * h - 1
    # The seed's Figure 2: a 3-level tower, block at index 17 and the top slot at index 9.
    assert move_from_action(17, 7) == (1, 2)
    assert move_from_action(9, 7) == (3, 0)
    mask = t.action_mask()
    assert {move_from_action(a, h) for a in np.flatnonzero(mask)} == set(t.legal_moves())


def test_padded_board() -> None:
    t = Tower.initial(3)
    padded = t.board(h_max=52)
    assert padded.shape == (52, 3) and padded.sum() == 9
    assert padded[-3:].sum() == 9
    with pytest.raises(ValueError, match="does not fit"):
        Tower.initial(18).board(h_max=10)


def test_ros_block_numbering_round_trip() -> None:
    t = Tower.from_layout("001 111 011 010 101")
    # Reading top to bottom, left to right: the first present block is block 0.
    assert t.ros_block((4, 2)) == 0
    assert t.ros_block((3, 0)) == 1
    assert t.ros_block((0, 2)) == 8
    for b in range(t.block_count):
        assert t.ros_block(t.move_from_ros_block(b)) == b
    with pytest.raises(ValueError):
        t.ros_block((2, 0))
    with pytest.raises(ValueError):
        t.move_from_ros_block(9)


def test_direction_channel_alternates_by_level() -> None:
    d = direction_channel(7)
    assert d[:, 0].tolist() == [1, 0, 1, 0, 1, 0, 1]  # row 6 = level 0 (even) -> 1
    d = direction_channel(4)
    assert d[:, 0].tolist() == [0, 1, 0, 1]


# --- bad input --------------------------------------------------------------------

@pytest.mark.parametrize(
    "text, message",
    [
        ("112 111", "digit '2' is not 0 or 1"),
        ("11 111", "2 digits, not 3"),
        ("1111 111", "4 digits, not 3"),
        ("", "empty"),
        ("111 100 111", "could not stand"),
        ("111 000 111", "could not stand"),
        ("000 111", "top level is empty"),
    ],
)
def test_bad_layouts_are_refused_with_a_reason(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Tower.from_layout(text)


@pytest.mark.parametrize(
    "move, message",
    [
        ((2, 0), "top level"),
        ((5, 0), "out of range"),
        ((-1, 0), "out of range"),
        ((0, 3), "slot 3 is out of range"),
        (("a", 0), "whole numbers"),
        ((0,), "pair"),
    ],
)
def test_bad_moves_are_refused_and_change_nothing(move, message: str) -> None:
    t = Tower.initial(3)
    with pytest.raises(ValueError, match=message):
        t.play(move)
    assert t == Tower.initial(3)


def test_level_under_unfinished_top_and_empty_slot_are_forbidden() -> None:
    t = Tower.initial(3).play((0, 1))
    with pytest.raises(ValueError, match="under the unfinished top"):
        t.play((2, 0))
    with pytest.raises(ValueError, match="no block at level 0, slot 1"):
        t.play((0, 1))


def test_unknown_stability_and_reward_preset() -> None:
    with pytest.raises(ValueError, match="unknown stability model"):
        Tower.initial(3, stability="gazebo")
    with pytest.raises(ValueError, match="unknown reward preset"):
        reward(Tower.initial(3), 0, False, preset="nope")
    assert set(REWARD_PRESETS) == {"local", "ros"}
    with pytest.raises(ValueError, match="whole number"):
        Tower.initial(0)
