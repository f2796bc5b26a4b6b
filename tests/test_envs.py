"""The Gymnasium and PettingZoo environments, tested as played games (pgx style).

Flat action index = (H_max - 1 - level) * 3 + slot. For a 3-level tower H_max = 7, so
(0, 0) -> 18, (0, 1) -> 19, (0, 2) -> 20, (1, 0) -> 15, (1, 1) -> 16, (1, 2) -> 17.
"""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import jenga_viz
from jenga_viz.envs import JengaEnv, versus_env
from jenga_viz.tower import Tower, action_index, direction_channel


def rows(*layout_top_first: str) -> np.ndarray:
    """An expected 3-level board (H_max = 7) from level groups, top first, padded with empty rows."""
    body = [[int(c) for c in g] for g in layout_top_first]
    return np.array([[0, 0, 0]] * (7 - len(body)) + body, dtype=np.uint8)


def legal(info: dict) -> list[int]:
    return [int(a) for a in np.flatnonzero(info["action_mask"])]


# --- registration and the checker ----------------------------------------------------

def test_make_after_import_and_entry_point() -> None:
    env = gymnasium.make("jenga_viz/Jenga-v0", levels=4)
    obs, info = env.reset(seed=1)
    assert obs.shape == (1, 10, 3) and obs.dtype == np.uint8
    assert env.action_space.n == 30
    assert isinstance(env.unwrapped, JengaEnv)
    assert env.unwrapped.action_masks().dtype == bool
    # The entry point pyproject names is the same function (idempotent).
    jenga_viz.envs.register_envs()
    assert "jenga_viz/Jenga-v0" in gymnasium.registry


@pytest.mark.parametrize("observation", ["occupancy", "direction"])
@pytest.mark.parametrize("stability", ["zwick", "com"])
def test_check_env_every_variant(observation: str, stability: str) -> None:
    # Built through make so the checker can also try the other render modes from the spec.
    env = gymnasium.make("jenga_viz/Jenga-v0", levels=4, stability=stability, observation=observation,
                         render_mode="ansi").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a checker warning is a failure
        check_env(env, skip_render_check=False)


def test_bad_arguments_are_refused() -> None:
    for kwargs, word in [({"levels": 1}, "levels"), ({"stability": "wobbly"}, "stability"),
                         ({"physics": "mujoco"}, "physics"), ({"reward": "big"}, "reward"),
                         ({"observation": "rgb"}, "observation"), ({"render_mode": "human"}, "render_mode")]:
        with pytest.raises(ValueError, match=word):
            JengaEnv(**kwargs)


# --- single-player games ----------------------------------------------------------

def test_game_to_goal_zwick() -> None:
    env = JengaEnv(levels=3, render_mode="ansi")
    obs, info = env.reset(seed=0)
    assert (obs[0] == rows("111", "111", "111")).all()
    assert legal(info) == [15, 16, 17, 18, 19, 20]  # levels 0 and 1; level 2 is the top
    assert (env.action_masks() == env.tower.action_mask(7)).all()

    # Move 1: pull the centre of the bottom level; it goes to a new level 3, slot 0.
    obs, r, term, trunc, info = env.step(19)
    assert (obs[0] == rows("100", "111", "111", "101")).all()
    assert env.tower.layout() == "100 111 111 101"
    assert legal(info) == [15, 16, 17, 18, 20]  # level 2 is now under the unfinished top
    assert r == 1 + 2 * (0 - 1)  # one move, one [1,0,1] level
    assert not term and not trunc and not info["fell"] and not info["goal"]

    # Move 2: the centre of level 1; now every legal move leaves a lone side block.
    obs, r, term, trunc, info = env.step(16)
    assert (obs[0] == rows("110", "111", "101", "101")).all()
    assert legal(info) == []  # the episode is over
    assert term and not trunc and info["goal"] and not info["fell"]
    assert r == 10.0  # the goal reward, local preset


def test_game_to_goal_ros_rewards() -> None:
    env = JengaEnv(levels=3, reward="ros")
    env.reset()
    assert env.step(19)[1] == -1.0
    assert env.step(16)[1:3] == (100.0, True)


def test_game_that_topples_zwick() -> None:
    env = JengaEnv(levels=3)
    env.reset()
    obs, r, term, _, info = env.step(18)  # (0, 0): bottom left
    assert (obs[0] == rows("100", "111", "111", "011")).all()
    assert r == 1.0 and not term
    assert legal(info) == [15, 16, 17, 19, 20]
    obs, r, term, _, info = env.step(19)  # (0, 1): leaves a lone side block at level 0
    assert term and info["fell"] and not info["illegal"]
    assert r == -10.0
    assert "level 0" in info["reason"]
    assert env.tower.collapsed
    assert obs[0][6].tolist() == [0, 0, 1]
    assert legal(info) == [] and not env.action_masks().any()


def test_game_that_topples_com() -> None:
    env = JengaEnv(levels=3, stability="com")
    env.reset()
    obs, r, term, _, info = env.step(19)  # sides only: the centre of mass stays over the hull
    assert not term and r == -1.0
    assert (obs[0] == rows("100", "111", "111", "101")).all()
    obs, r, term, _, info = env.step(18)  # only the right block left: everything above tips
    assert term and info["fell"] and r == -10.0
    assert "centre of mass" in info["reason"]


@pytest.mark.parametrize("action, reason", [(0, "out of range"), (12, "top level"), (3 * 7, "not a whole number in 0..20"),
                                            (-1, "not a whole number"), (2.5, "not a whole number")])
def test_illegal_action_ends_with_fall_penalty(action: object, reason: str) -> None:
    env = JengaEnv(levels=3)
    obs0, _ = env.reset()
    obs, r, term, trunc, info = env.step(action)
    assert term and not trunc
    assert r == -10.0
    assert info["illegal"] and info["fell"] and reason in info["reason"]
    assert (obs == obs0).all() and env.tower == Tower.initial(3)  # nothing moved
    # Stepping again after the end neither raises nor changes anything.
    obs, r, term, _, info = env.step(19)
    assert term and r == -10.0 and "reset" in info["reason"] and (obs == obs0).all()


def test_illegal_action_on_a_missing_block() -> None:
    env = JengaEnv(levels=3)
    env.reset()
    env.step(19)
    _, r, term, _, info = env.step(19)  # (0, 1) again: that block is gone
    assert term and r == -10.0 and info["illegal"] and "no block at level 0, slot 1" in info["reason"]


def test_direction_channel_is_constant() -> None:
    env = JengaEnv(levels=3, observation="direction")
    obs, _ = env.reset()
    expected = np.array([[1, 1, 1], [0, 0, 0]] * 3 + [[1, 1, 1]], dtype=np.uint8)  # rows 0..6 = levels 6..0
    assert obs.shape == (2, 7, 3) and (obs[1] == expected).all()
    obs, *_ = env.step(19)
    assert (obs[1] == expected).all() and obs[0][3].tolist() == [1, 0, 0]


def test_observation_is_a_copy() -> None:
    env = JengaEnv(levels=3)
    obs, info = env.reset()
    obs[:] = 0
    info["action_mask"][:] = 0
    obs2, _, _, _, info2 = env.step(19)
    assert obs2[0].sum() == 9 and len(legal(info2)) == 5


def test_copies_play_on_independently() -> None:
    import copy
    import pickle
    env = JengaEnv(levels=3, observation="direction")
    env.reset()
    env.step(19)
    for twin in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        obs, r, term, _, info = twin.step(16)  # the twin reaches the goal ...
        assert term and info["goal"] and (obs[0] == rows("110", "111", "101", "101")).all()
        assert (obs[1] == direction_channel(7)).all()
    assert env.tower.layout() == "100 111 111 101"  # ... the original has not moved
    obs, r, term, _, _ = env.step(18)  # and its own board still updates
    assert (obs[0] == rows("100", "111", "111", "001")).all() and term and r == -10.0


@pytest.mark.parametrize("stability", ["zwick", "com"])
def test_board_and_mask_follow_tower_over_random_games(stability: str) -> None:
    env = JengaEnv(levels=6, stability=stability)
    rng = np.random.default_rng(7)
    for episode in range(60):
        obs, info = env.reset(seed=episode)
        tower = Tower.initial(6, stability)
        moves = 0
        while True:
            assert (obs[0] == tower.board(16)).all()
            assert (info["action_mask"].astype(bool) == tower.action_mask(16)).all()
            action = int(rng.choice(np.flatnonzero(info["action_mask"])))
            obs, r, term, _, info = env.step(action)
            tower = tower.play(_move(action, 16))
            moves += 1
            assert env.tower == tower and info["moves"] == moves
            if tower.collapsed:
                assert term and r == -10.0
                break
            if not tower.has_safe_move():
                assert term and r == 10.0 and info["goal"]
                break
            centre, sides = tower.level_counts()
            assert not term and r == moves + 2 * (centre - sides)


def _move(action: int, h_max: int) -> tuple[int, int]:
    row, slot = divmod(action, 3)
    return h_max - 1 - row, slot


# --- starting positions -----------------------------------------------------------

def test_reset_with_layout_and_moves() -> None:
    env = JengaEnv(levels=5)
    obs, info = env.reset(options={"layout": "001 111 011 010 101", "moves": 4})
    assert env.tower.layout() == "001 111 011 010 101"
    board = obs[0]
    assert board[:8].sum() == 0
    assert board[8:].tolist() == [[0, 0, 1], [1, 1, 1], [0, 1, 1], [0, 1, 0], [1, 0, 1]]
    # Takeable: levels 0..2 (level 3 is under the unfinished top).
    expect = [action_index(m, 13) for m in [(2, 1), (2, 2), (1, 1), (0, 0), (0, 2)]]
    assert legal(info) == sorted(expect)
    # The figure's only safe move leaves 010 at level 2, and the placed block makes the top
    # 101 (slot 0 was its lowest free slot): every level below level 3 is then 101 or 010.
    _, r, term, _, info = env.step(action_index((2, 2), 13))
    assert env.tower.layout() == "101 111 010 010 101"
    assert term and info["goal"] and r == 10.0 and info["moves"] == 5


@pytest.mark.parametrize("layout, words", [
    ("111 121", "digit '2'"), ("11 111", "3"), ("111 000 111", "could not stand"),
    ("111 111 111 111 111 111 111", "at most 15"), ("110 111 101 101", "already over"),
])
def test_reset_with_bad_layout_changes_nothing(layout: str, words: str) -> None:
    env = JengaEnv(levels=5)
    env.reset()
    env.step(action_index((0, 1), 13))
    before = env.tower
    with pytest.raises(ValueError, match=words):
        env.reset(options={"layout": layout})
    assert env.tower == before


def test_reset_ignores_unknown_options_and_rejects_bad_moves() -> None:
    env = JengaEnv(levels=3)
    env.reset(options={"something": 1})
    with pytest.raises(ValueError, match="moves"):
        env.reset(options={"moves": -1})
    before = env.tower
    for bad in ([1, 2], "layout", 5):  # used to be an AttributeError
        with pytest.raises(ValueError, match="options must be a dict"):
            env.reset(options=bad)
        with pytest.raises(ValueError, match="options must be a dict"):
            versus_env(levels=3).reset(options=bad)
    assert env.tower == before


# --- rendering ---------------------------------------------------------------------

def test_ansi_render() -> None:
    env = JengaEnv(levels=3, render_mode="ansi")
    env.reset()
    text = env.render()
    lines = text.splitlines()
    assert "3 levels" in lines[0] and "0 moves" in lines[0]
    assert lines[1].split()[0] == "2" and "top" in lines[1]
    assert lines[3].startswith("   0 ") and lines[3].count("[=====]") == 3  # even level
    assert lines[2].count("[|||||]") == 3  # odd level, rotated
    env.step(19)
    env.step(18)
    text = env.render()
    assert "COLLAPSED" in text and "level 0" in text
    assert "   0 [     ][     ][=====] 001" in text
    assert JengaEnv(levels=3).render() is None


# --- two players ------------------------------------------------------------------

def test_versus_api_test() -> None:
    from pettingzoo.test import api_test
    api_test(versus_env(levels=4), num_cycles=300)
    api_test(versus_env(levels=3, stability="com", observation="direction"), num_cycles=300)


def _finish(env) -> None:
    """Step the finished agents out, as an AEC loop does."""
    while env.agents:
        env.step(None)


def test_versus_game_left_without_safe_move_loses() -> None:
    env = versus_env(levels=3)
    env.reset()
    assert env.agent_selection == "player_0"
    obs, r, term, trunc, info = env.last()
    assert legal(obs) == [15, 16, 17, 18, 19, 20] and r == 0 and not term
    env.step(19)  # player_0: (0, 1)
    assert env.agent_selection == "player_1"
    obs, r, term, _, _ = env.last()
    assert legal(obs) == [15, 16, 17, 18, 20] and not term
    assert not env.observe("player_0")["action_mask"].any()  # not their turn
    env.step(16)  # player_1: (1, 1): player_0 has only toppling moves left
    assert all(env.terminations.values())
    assert env.rewards == {"player_0": -1, "player_1": 1}
    assert env.winner == "player_1"
    assert env.infos["player_0"]["reason"] == "the opponent is left with only toppling moves"
    obs, r, term, _, _ = env.last()
    assert term and r == -1  # player_0 is told they lost
    assert (obs["observation"][0] == rows("110", "111", "101", "101")).all()
    assert env.render() is None
    _finish(env)
    env = versus_env(levels=3, render_mode="ansi")
    assert env.render().endswith("player_0 to move\n")
    env.step(19)
    env.step(16)
    assert env.render().endswith("player_1 wins, player_0 loses\n")


def test_versus_game_toppling_player_loses() -> None:
    env = versus_env(levels=3)
    env.reset()
    env.step(18)  # player_0: (0, 0)
    env.step(19)  # player_1: (0, 1) topples
    assert env.rewards == {"player_0": 1, "player_1": -1} and env.winner == "player_0"
    assert "level 0" in env.infos["player_1"]["reason"]
    assert env.tower.collapsed
    _finish(env)
    assert env._cumulative_rewards == {}


def test_versus_illegal_action_loses() -> None:
    env = versus_env(levels=3)
    env.reset()
    env.step(19)
    env.step(0)  # player_1: level 6 does not exist
    assert env.rewards == {"player_0": 1, "player_1": -1}
    assert env.infos["player_1"]["illegal"] and "out of range" in env.infos["player_1"]["reason"]
    assert env.tower.layout() == "100 111 111 101"  # unchanged by the illegal action


def test_versus_random_games_are_zero_sum() -> None:
    env = versus_env(levels=5)
    rng = np.random.default_rng(3)
    for game in range(30):
        env.reset(seed=game)
        totals = {a: 0 for a in env.possible_agents}
        for agent in env.agent_iter():
            obs, r, term, trunc, _ = env.last()
            totals[agent] += r
            env.step(None if term or trunc else int(rng.choice(np.flatnonzero(obs["action_mask"]))))
        assert sorted(totals.values()) == [-1, 1]


def test_versus_reset_with_layout() -> None:
    env = versus_env(levels=5)
    env.reset(options={"layout": "001 111 011 010 101"})
    obs = env.observe("player_0")
    assert obs["action_mask"].dtype == np.int8 and obs["action_mask"].sum() == 5


# --- the solver as an oracle (OpenSpiel style) ---------------------------------------

@pytest.mark.parametrize("levels", range(2, 9))
def test_versus_perfect_play_winner_is_the_solvers(levels: int) -> None:
    from jenga_viz.solver import analyse, mover_wins
    env = versus_env(levels=levels)
    env.reset()
    first_wins = mover_wins(env.tower)
    while not any(env.terminations.values()):
        a = analyse(env.tower)
        move = (a.winning_moves or a.safe_moves)[0]  # the losing side stalls with a safe move
        env.step(action_index(move, env.h_max))
    assert env.winner == ("player_0" if first_wins else "player_1")


@pytest.mark.parametrize("levels", [3, 5, 8])
def test_longest_play_reaches_the_goal_after_the_solvers_optimum(levels: int) -> None:
    from jenga_viz.solver import analyse
    env = JengaEnv(levels=levels)
    env.reset()
    best = analyse(env.tower).max_moves
    for made in range(1, best + 1):
        _, r, term, _, info = env.step(action_index(analyse(env.tower).longest_moves[0], env.h_max))
        assert term == (made == best) and not info["fell"]
    assert info["goal"] and r == 10.0 and info["moves"] == best


# --- physics ---------------------------------------------------------------------------

def test_pybullet_env_matches_rules_encodings() -> None:
    env = JengaEnv(levels=3, physics="pybullet")
    try:
        obs, info = env.reset(seed=0)
        assert (obs[0] == rows("111", "111", "111")).all()
        obs, r, term, _, info = env.step(19)  # the centre of the bottom: a real tower stands
        assert not term and not info["fell"] and r == -1.0
        assert (obs[0] == rows("100", "111", "111", "101")).all()
        assert (env.action_masks() == env.tower.action_mask(7)).all()
        _, r, term, _, info = env.step(0)  # illegal: still the rules' verdict, no raise
        assert term and info["illegal"] and r == -10.0
    finally:
        env.close()


def test_pybullet_env_passes_the_checker_and_plays_out() -> None:
    env = gymnasium.make("jenga_viz/Jenga-v0", levels=3, physics="pybullet").unwrapped
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(env, skip_render_check=True)
        rng = np.random.default_rng(0)
        obs, info = env.reset(seed=0)
        for _ in range(30):  # a 3-level game is over long before this
            obs, r, term, _, info = env.step(int(rng.choice(np.flatnonzero(info["action_mask"]))))
            # Whatever the simulation decided, the encodings are the rules state's.
            assert (obs[0] == env.tower.board(7)).all()
            assert env.tower.collapsed == info["fell"]
            if term:
                break
        assert term and (r == -10.0) == info["fell"] and (r == 10.0) == info["goal"]
    finally:
        env.close()

@pytest.mark.parametrize("extract", ["tap", "feel"])
def test_pybullet_env_taps_blocks_out_and_refuses_a_bad_extract_mode(extract: str) -> None:
    from jenga_viz.agent.api import Agent, default_checkpoint

    with pytest.raises(ValueError, match="unknown extract mode 'flick'"):
        JengaEnv(levels=3, physics="pybullet", extract="flick")
    with pytest.raises(ValueError, match="is for physics='pybullet'"):
        JengaEnv(levels=3, extract="tap")
    agent = Agent.load(default_checkpoint(5), levels=5)
    env = gymnasium.make("jenga_viz/Jenga-v0", levels=5, physics="pybullet", extract=extract).unwrapped
    try:
        _, info = env.reset(seed=0)
        # The shipped agent, every block tapped out (felt: the tight ones): the optimum (20), then the goal.
        for _ in range(25):
            _, r, term, _, info = env.step(action_index(agent.best_move(env.tower), env.h_max))
            if term:
                break
        assert term and info["goal"] and not info["fell"] and info["moves"] == 20 and r == 10.0
    finally:
        env.close()

