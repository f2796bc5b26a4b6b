"""The versus (two-player, self-play) agent: the evaluator's counting, the shipped checkpoint,
games on pybullet, the command line. (Its network, targets and backups are the one agent
stack's: tests/test_agent.py; its training: tests/test_agent_train.py.)"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from jenga_viz import solver
from jenga_viz.agent.api import Agent, default_checkpoint
from jenga_viz.agent.matches import evaluate_versus, play_physics_game, value_kept_on_random_positions
from jenga_viz.agent.network import NetConfig, QNetwork
from jenga_viz.tower import Tower


# --- the evaluator's counting ----------------------------------------------------------------

class _Scripted(Agent):
    """A stand-in agent that plays a fixed rule, so the evaluator's counts are known."""

    def __init__(self, rule):
        super().__init__(QNetwork(NetConfig.for_versus(18)), {"kind": "versus"})
        self.rule = rule

    def best_moves(self, towers):
        return [self.rule(t) for t in towers]


# Top first: 111 full top, 010 (dead), 110 at the bottom. The only safe move is (0, 0),
# leaving the opponent two dead levels: the mover wins at once. (0, 1) topples.
KNOWN = "111 010 110"


def test_known_position_is_what_the_evaluator_assumes():
    t = Tower.from_layout(KNOWN)
    assert t.safe_moves() == [(0, 0)]
    assert not t.play((0, 0)).has_safe_move()
    assert t.play((0, 1)).collapsed
    assert solver.analyse(t).winning_moves == [(0, 0)]


@pytest.mark.parametrize("opponent", ["random", "solver"])
def test_evaluator_counts_a_won_and_a_thrown_position(opponent):
    t = Tower.from_layout(KNOWN)
    good = evaluate_versus(3, opponent, games=4, agent=_Scripted(lambda _: (0, 0)), positions=[t])
    assert (good["games"], good["wins"], good["losses"]) == (4, 4, 0)
    assert good["first_player_games"] == 4
    assert good["value_positions"] == 4 and good["value_kept_rate"] == 1.0
    bad = evaluate_versus(3, opponent, games=4, agent=_Scripted(lambda _: (0, 1)), positions=[t])
    assert (bad["wins"], bad["losses"]) == (0, 4)
    assert bad["value_positions"] == 4 and bad["value_kept_rate"] == 0.0


def test_evaluator_counts_only_winning_positions_for_value_kept():
    # Two side-gap levels under a dead one and a full top: each player takes one gap
    # block, then the mover faces only dead levels. Lost whatever it does: no position
    # counted, rate None.
    lost = Tower.from_layout("111 010 110 110")
    assert not solver.mover_wins(lost)
    first_safe = _Scripted(lambda t: (t.safe_moves() or t.legal_moves())[0])
    res = evaluate_versus(4, "solver", games=3, agent=first_safe, positions=[lost])
    assert res["wins"] == 0 and res["losses"] == 3
    assert res["value_positions"] == 0 and res["value_kept_rate"] is None


def _perfect(t: Tower):
    a = solver.analyse(t)
    return (a.winning_moves or a.longest_moves or a.safe_moves or t.legal_moves())[0]


def test_evaluator_alternates_first_player_and_credits_the_right_winner():
    # Perfect play against perfect play from fresh towers: by Zwick's result the first player
    # loses at n = 0 (mod 3) levels and wins at n = 7, 8. Games cycle the heights 6, 7, 8 with
    # the agent first, second, first: it loses at 6 (first) and 7 (second), wins at 8 (first).
    res = evaluate_versus([6, 7, 8], "solver", games=3, agent=_Scripted(_perfect), seed=3, start="initial")
    assert res["first_player_games"] == 2
    assert res["per_height"] == {"6": {"games": 1, "wins": 0}, "7": {"games": 1, "wins": 0},
                                 "8": {"games": 1, "wins": 1}}
    assert (res["wins"], res["losses"]) == (1, 2)
    assert res["value_positions"] > 0 and res["value_kept_rate"] == 1.0


def test_evaluator_refuses_bad_input():
    agent = _Scripted(lambda t: t.legal_moves()[0])
    with pytest.raises(ValueError, match="opponent"):
        evaluate_versus(6, "alphago", games=1, agent=agent)
    with pytest.raises(ValueError, match="games"):
        evaluate_versus(6, "random", games=0, agent=agent)
    with pytest.raises(ValueError, match="levels"):
        evaluate_versus(40, "random", games=1, agent=agent)


# --- the shipped checkpoint -----------------------------------------------------------------

def test_shipped_versus_checkpoint_loads_small_and_plays_legal_moves(random_positions):
    path = default_checkpoint(kind="versus")
    assert path.stat().st_size < 5 * 1024 * 1024
    agent = Agent.load(kind="versus")
    assert agent.kind == "versus" and agent.metadata["heights"] == list(range(6, 19))
    assert agent.metadata["step"] > 0 and agent.metadata["validation_score"] >= 0.99
    assert agent.net.cfg == NetConfig.for_versus(18)   # the one QNetwork, the versus head
    for t in random_positions(30, seed=5):
        assert t.is_legal(agent.best_move(t))


@pytest.mark.slow
def test_shipped_versus_checkpoint_meets_the_issue_figures():
    agent = Agent.load(kind="versus")
    kept = value_kept_on_random_positions(range(6, 19), positions=60, agent=agent, seed=11)
    assert kept["value_kept_rate"] >= 0.99, kept
    vs_random = evaluate_versus(list(range(6, 19)), "random", games=130, agent=agent, seed=11)
    assert vs_random["wins"] >= 0.95 * vs_random["games"], vs_random
    vs_solver = evaluate_versus(list(range(6, 19)), "solver", games=130, agent=agent, seed=11)
    assert vs_solver["wins"] >= 0.95 * vs_solver["games"], vs_solver


def test_physics_game_is_lost_by_the_player_whose_move_pybullet_topples():
    t = Tower.from_layout(KNOWN)   # (0, 1) leaves one side block on level 0: it falls
    rng = np.random.default_rng(0)
    out = play_physics_game(_Scripted(lambda _: (0, 1)), t, "random", agent_first=True, rng=rng)
    assert out == {"agent_won": False, "moves": 1, "physics_vs_rules": 0, "physics_fell_rules_stood": 0}
    # (0, 0) stands and leaves the opponent only toppling moves: by the one two-player rule the
    # game ends there, on pybullet as on the rules, and the agent wins.
    out = play_physics_game(_Scripted(lambda _: (0, 0)), t, "random", agent_first=True, rng=rng)
    assert out == {"agent_won": True, "moves": 1, "physics_vs_rules": 0, "physics_fell_rules_stood": 0}


# --- the command line -------------------------------------------------------------------------

def test_cli_eval_versus_prints_the_issue_keys(capsys):
    import json

    from jenga_viz.cli import main

    assert main(["eval", "--mode", "versus", "--levels", "6-7", "--opponent", "solver", "--games", "4",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert {"games", "wins", "losses", "first_player_games", "value_kept_rate"} <= set(res)
    # From positions the solver calls winning for it, the shipped agent beats perfect play.
    assert res["games"] == 4 and res["first_player_games"] == 4 and res["wins"] == 4
    assert res["value_kept_rate"] == 1.0 and res["value_positions"] >= 4


def test_cli_eval_versus_on_pybullet(capsys):
    import json

    from jenga_viz.cli import main

    assert main(["eval", "--mode", "versus", "--levels", "6", "--physics", "pybullet", "--games", "1",
                 "--opponent", "random", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    # Seed 0: the shipped versus agent beats the random player in 4 moves, the physics agreeing with the rules.
    assert res["games"] == 1 and res["wins"] == 1
    assert res["per_height"]["6"] == {"games": 1, "wins": 1, "moves": 4, "physics_vs_rules": 0,
                                      "physics_fell_rules_stood": 0}


def test_cli_versus_refuses_an_unknown_height_in_one_line(capsys):
    from jenga_viz.cli import main

    assert main(["eval", "--mode", "versus", "--levels", "19", "--games", "2"]) == 2
    err = capsys.readouterr().err
    assert "outside what the versus model covers" in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_the_evaluator_leaves_torchs_thread_count_as_it_found_it():
    saved = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        evaluate_versus(6, "random", games=2, agent=_Scripted(lambda t: t.legal_moves()[0]))
        value_kept_on_random_positions(6, 4, agent=_Scripted(lambda t: t.legal_moves()[0]))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(saved)
