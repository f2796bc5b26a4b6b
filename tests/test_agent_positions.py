"""Games off the fresh tower's line: random reachable positions, the mirror, and eval --start random."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from jenga_viz import solver
from jenga_viz.agent.api import Agent
from jenga_viz.agent.evaluate import evaluate_random_starts
from jenga_viz.agent.network import NetConfig, QNetwork
from jenga_viz.agent.play import RulesGames
from jenga_viz.positions import max_prefix, random_starts
from jenga_viz.agent.replay import mirror_actions, mirror_masks, mirror_patterns
from jenga_viz.cli import main
from jenga_viz.tower import Tower, action_index, move_from_action



@pytest.mark.parametrize("levels", [3, 10, 18])
def test_random_positions_are_reached_by_moves_that_stand_and_repeat_from_their_seed(levels):
    starts = random_starts(levels, 60, seed=3)
    assert starts == random_starts(levels, 60, seed=3)
    assert [s.tower for s in starts] != [s.tower for s in random_starts(levels, 60, seed=4)]
    for start in starts:
        tower = Tower.initial(levels)
        for move in start.moves:
            assert tower.is_legal(move)
            tower = tower.play(move)
            assert not tower.collapsed
        assert tower == start.tower and tower.has_safe_move()
        assert 1 <= start.prefix <= max_prefix(levels) or start.prefix == 0
    # The positions spread over the game, not only its first moves.
    prefixes = [s.prefix for s in starts]
    assert max(prefixes) > max_prefix(levels) // 2


def test_the_trainers_random_starts_are_reachable_and_count_the_moves_that_led_there():
    games = RulesGames(16, [6], 16, p_random_start=1.0, seed=5)
    for _ in range(40):  # finish and restart some games too
        games.step(games.random_actions())
    checked = 0
    for i, start in enumerate(games.starts):
        assert start is not None
        tower = Tower.initial(6)
        for move in start.moves:
            tower = tower.play(move)
            assert not tower.collapsed
        assert tower == start.tower
        if games.towers.moves[i] == start.prefix:  # not moved since it started
            assert games.towers.tower(i) == tower
            checked += 1
    assert checked > 0
    assert any(s.prefix > 0 for s in games.starts)


def test_mirror_maps_every_legal_move_to_one_with_the_same_rules_outcome():
    rng_positions = [s.tower for n in (3, 6, 10) for s in random_starts(n, 40, seed=9)]
    h = 28
    for tower in rng_positions:
        pats = np.zeros((1, h), np.uint8)
        pats[0, : tower.height] = tower.levels
        mirrored = Tower(tuple(int(p) for p in mirror_patterns(pats)[0, : tower.height]), tower.stability)
        assert mirror_masks(tower.action_mask(h)[None])[0].tolist() == mirrored.action_mask(h).tolist()
        for move in tower.legal_moves():
            twin = move_from_action(int(mirror_actions(np.array([action_index(move, h)]))[0]), h)
            assert twin == (move[0], 2 - move[1]) and mirrored.is_legal(twin)
            after, after_twin = tower.play(move), mirrored.play(twin)
            assert after_twin.collapsed == after.collapsed
            a = np.zeros((1, h), np.uint8)
            a[0, : after.height] = after.levels
            assert after_twin.levels == tuple(int(p) for p in mirror_patterns(a)[0, : after.height])
            if not after.collapsed:
                assert solver.max_moves(after_twin) == solver.max_moves(after)


def _centre_first_agent(levels: int) -> Agent:
    """A network that rates every centre block above every side block, whatever the position: it
    spends full levels a move too soon and pulls centres that topple."""
    torch.manual_seed(0)
    net = QNetwork(NetConfig.for_levels(levels, dueling=False))
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        bias = torch.zeros(net.cfg.n_actions)
        bias[1::3] = 1.0
        net.advantage.bias.copy_(bias)
    return Agent(net, {"kind": "solo"})


def test_eval_random_starts_reports_the_shortfall_the_solver_gives():
    agent = _centre_first_agent(6)
    res = evaluate_random_starts(agent, 6, positions=60, seed=2)
    expected = []
    for start in random_starts(6, 60, seed=2):
        tower, made = start.tower, 0
        while tower.has_safe_move():
            tower = tower.play(agent.best_move(tower))
            if tower.collapsed:
                break
            made += 1
        expected.append(solver.max_moves(start.tower) - made)
    assert res["shortfalls"] == expected
    assert res["optimal_share"] < 1 and res["worst_shortfall"] == max(expected) > 0
    assert len(set(expected)) > 2  # shortfalls of several sizes, each as the solver gives it
    assert res["mean_shortfall"] == pytest.approx(np.mean(expected))
    assert res["optimal_share"] == pytest.approx(np.mean(np.array(expected) == 0))


def test_cli_eval_start_random_json_and_its_bad_input(capsys, tmp_path):
    assert main(["eval", "--levels", "4-5", "--start", "random", "--positions", "30", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["levels"] for r in rows] == [4, 5]
    assert all(r["positions"] == 30 and 0 <= r["optimal_share"] <= 1 for r in rows)
    for argv, words in ((["--positions", "0"], "--positions must be from 1"),
                        (["--positions", "-2"], "--positions must be from 1"),
                        (["--physics", "pybullet"], "not for --start random")):
        assert main(["eval", "--levels", "5", "--start", "random", *argv]) == 2
        assert words in capsys.readouterr().err
    assert main(["eval", "--levels", "2", "--start", "random"]) == 2
    assert "no shipped agent for 2 levels" in capsys.readouterr().err
    assert main(["eval", "--levels", "5", "--start", "winning"]) == 2
    assert "versus notion" in capsys.readouterr().err
