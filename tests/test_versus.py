"""The versus (two-player, self-play) agent: targets, masking, evaluator counting, checkpoints."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from jenga_viz import solver
from jenga_viz.agent.versus import (
    VersusAgent,
    VersusCheckpointError,
    VersusTrainConfig,
    evaluate_versus,
    train_versus,
    value_kept_on_random_positions,
    versus_targets,
    episode_backups,
)
from jenga_viz.agent.versus_checkpoint import load_checkpoint, save_checkpoint
from jenga_viz.agent.versus_net import (
    MASK_VALUE,
    VersusNetConfig,
    VersusQNet,
    encode,
    towers_to_arrays,
)
from jenga_viz.tower import Tower

H = 52


def _random_towers(count: int, seed: int = 0) -> list[Tower]:
    """Standing positions from games of random legal moves at heights 6..18."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        t = Tower.initial(int(rng.integers(6, 19)))
        for _ in range(int(rng.integers(0, 60))):
            legal = t.legal_moves()
            nxt = t.play(legal[rng.integers(len(legal))])
            if nxt.collapsed or not nxt.has_safe_move():
                break
            t = nxt
        out.append(t)
    return out


# --- targets ----------------------------------------------------------------------------

def test_targets_flip_the_sign_and_score_terminals():
    # Four transitions: toppled (mover lost), opponent left without a safe move (mover won),
    # and two that go on, where the target is minus the opponent's best legal Q-value.
    rewards = torch.tensor([-1.0, 1.0, 0.0, 0.0])
    dones = torch.tensor([True, True, False, False])
    next_q = torch.tensor([
        [0.9, 0.9, 0.9, 0.9],      # ignored: game over
        [0.9, 0.9, 0.9, 0.9],      # ignored: game over
        [0.7, -0.2, 0.95, 0.1],    # 0.95 is illegal, so the opponent's best is 0.7
        [-0.4, -0.6, 5.0, -0.9],   # all the opponent's legal moves lose: best -0.4
    ])
    next_mask = torch.tensor([
        [False] * 4,
        [False] * 4,
        [True, True, False, True],
        [True, True, False, True],
    ])
    y = versus_targets(rewards, dones, next_q, next_mask)
    assert y.tolist() == pytest.approx([-1.0, 1.0, -0.7, 0.4])


def test_double_dqn_target_picks_with_online_and_values_with_target():
    rewards = torch.zeros(1)
    dones = torch.zeros(1, dtype=torch.bool)
    q_target = torch.tensor([[0.2, 0.8, 0.5]])
    q_online = torch.tensor([[0.9, 0.1, 0.3]])      # online net prefers action 0
    mask = torch.tensor([[True, True, True]])
    assert versus_targets(rewards, dones, q_target, mask, q_online).item() == pytest.approx(-0.2)
    assert versus_targets(rewards, dones, q_target, mask).item() == pytest.approx(-0.8)


def test_target_with_an_all_false_mask_stays_finite():
    y = versus_targets(torch.zeros(2), torch.tensor([True, False]), torch.full((2, 3), MASK_VALUE),
                       torch.zeros((2, 3), dtype=torch.bool))
    assert torch.isfinite(y).all()


def test_multi_step_backups_follow_greedy_replies_and_cut_at_exploration():
    # Five moves; the game ends with move 4 leaving the opponent no safe move (+1 for its mover).
    rewards = [0, 0, 0, 0, 1]
    dones = [False, False, False, False, True]
    greedy = [True, True, False, True, True]   # move 2 was exploratory
    b = episode_backups(rewards, dones, greedy, n_step=16)
    assert b[4] == (1.0, 0.0, 4)      # terminal
    assert b[3] == (-1.0, 0.0, 4)     # the greedy reply won: the mover of move 3 lost
    assert b[2] == (1.0, 0.0, 4)      # two plies back: sign flips again
    assert b[1] == (0.0, -1.0, 2)     # reply 2 was exploratory: bootstrap at position 2
    assert b[0] == (0.0, 1.0, 2)      # reply 1 greedy: follow it, the sign flips
    one = episode_backups(rewards, dones, greedy, n_step=1)
    assert one == [(0.0, -1.0, 1), (0.0, -1.0, 2), (0.0, -1.0, 3), (0.0, -1.0, 4), (1.0, 0.0, 4)]
    disc = episode_backups(rewards, dones, greedy, n_step=16, gamma=0.9)
    assert disc[3] == pytest.approx((-0.9, 0.0, 4)) and disc[2] == pytest.approx((0.81, 0.0, 4))
    assert disc[1] == pytest.approx((0.0, -0.9, 2)) and disc[0] == pytest.approx((0.0, 0.81, 2))
    two = episode_backups(rewards, dones, [True] * 5, n_step=2)
    assert two[3] == (-1.0, 0.0, 4)    # two plies to the end
    assert two[2] == (0.0, -1.0, 3)    # three would be too many: one step, bootstrap at 3


def test_multi_step_target_uses_the_sign_of_the_bootstrap_position():
    q = torch.tensor([[0.3, 0.6]])
    mask = torch.tensor([[True, True]])
    y_own = versus_targets(torch.zeros(1), torch.zeros(1, dtype=torch.bool), q, mask, signs=torch.tensor([1.0]))
    y_opp = versus_targets(torch.zeros(1), torch.zeros(1, dtype=torch.bool), q, mask, signs=torch.tensor([-1.0]))
    assert (y_own.item(), y_opp.item()) == pytest.approx((0.6, -0.6))


# --- masking and encoding ------------------------------------------------------------------

def test_network_mask_matches_the_rules_engine():
    towers = _random_towers(60, seed=1)
    patterns, heights = towers_to_arrays(towers, H)
    enc = encode(patterns, heights, VersusNetConfig())
    for i, t in enumerate(towers):
        assert np.array_equal(enc.mask[i], t.action_mask(H)), t.layout()


def test_count_features_count_full_and_side_gap_takeable_levels():
    # top first: unfinished top "100", then 111 (not yet takeable), 110, 011, 101, 111
    t = Tower.from_layout("100 111 110 011 101 111")
    enc = encode(*towers_to_arrays([t], H), VersusNetConfig())
    counts = enc.counts[0]
    assert counts[: H + 1].argmax() == 1            # one takeable full level (level 0)
    assert counts[H + 1: 2 * H + 2].argmax() == 2   # two side-gap levels (110, 011)


def test_removal_table_says_what_each_removal_does():
    from jenga_viz.agent.versus_net import removal_table

    d_full, d_gap, topples = removal_table()
    full, gap_01, sides, centre = 0b111, 0b011, 0b101, 0b010
    # 111: a side removal leaves a side gap, the centre removal leaves the dead 101.
    assert (d_full[full, 0], d_gap[full, 0], topples[full, 0]) == (-1, 1, False)
    assert (d_full[full, 1], d_gap[full, 1], topples[full, 1]) == (-1, 0, False)
    # layout "110" (slots 0 and 1): taking slot 0 leaves 010 (stands, dead); slot 1 topples.
    assert (d_gap[gap_01, 0], topples[gap_01, 0]) == (-1, False)
    assert topples[gap_01, 1]
    assert topples[sides, 0] and topples[sides, 2] and topples[centre, 1]


def test_untrained_agent_never_picks_an_illegal_move():
    torch.manual_seed(0)
    agent = VersusAgent(VersusQNet(VersusNetConfig()))
    towers = _random_towers(80, seed=2)
    for t, move in zip(towers, agent.best_moves(towers)):
        assert t.is_legal(move), (t.layout(), move)
    qv = agent.q_values(towers[0])
    assert set(qv) == set(towers[0].legal_moves())


def test_masked_actions_lose_even_when_the_network_rates_them_highest():
    torch.manual_seed(0)
    net = VersusQNet(VersusNetConfig())
    with torch.no_grad():
        net.out.bias.fill_(1000.0)   # every action scores huge, illegal ones included
    agent = VersusAgent(net)
    t = Tower.from_layout("111 010 110")
    assert agent.best_move(t) in t.legal_moves()


# --- the evaluator's counting ----------------------------------------------------------------

class _Scripted(VersusAgent):
    """A stand-in agent that plays a fixed rule, so the evaluator's counts are known."""

    def __init__(self, rule):
        super().__init__(VersusQNet(VersusNetConfig()))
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


def test_evaluator_alternates_first_player_from_fresh_towers():
    first_safe = _Scripted(lambda t: (t.safe_moves() or t.legal_moves())[0])
    res = evaluate_versus([6, 7], "random_safe", games=6, agent=first_safe, seed=3)
    assert res["games"] == 6 and res["first_player_games"] == 3
    assert res["wins"] + res["losses"] == 6
    assert set(res["per_height"]) == {"6", "7"}


def test_evaluator_refuses_bad_input():
    agent = _Scripted(lambda t: t.legal_moves()[0])
    with pytest.raises(ValueError, match="opponent"):
        evaluate_versus(6, "alphago", games=1, agent=agent)
    with pytest.raises(ValueError, match="games"):
        evaluate_versus(6, "random", games=0, agent=agent)
    with pytest.raises(ValueError, match="levels"):
        evaluate_versus(40, "random", games=1, agent=agent)


# --- checkpoints and training ------------------------------------------------------------------

def _tiny_config() -> VersusTrainConfig:
    return VersusTrainConfig(n_envs=8, batch_size=16, buffer_size=2000, start_learning=5, target_update=5,
                             snapshot_every=10, eval_every=10, eps_decay_steps=100, checkpoint_every=10, val_per_height=2,
                             net=VersusNetConfig(conv_channels=2, hidden=16, row_hidden=8))


def test_train_writes_checkpoint_and_metrics_and_resume_continues(tmp_path):
    out = tmp_path / "v.safetensors"
    meta = train_versus([6, 7], steps=20, seed=1, out=out, config=_tiny_config(), progress=False)
    assert meta["step"] == 20
    rows = list(csv.DictReader(open(tmp_path / "v.csv")))
    assert [int(r["step"]) for r in rows] == [10, 20]
    meta2 = train_versus([6, 7], steps=30, seed=1, out=out, resume=True, config=_tiny_config(), progress=False)
    assert meta2["step"] == 30 and meta2["games"] >= meta["games"]
    rows = list(csv.DictReader(open(tmp_path / "v.csv")))
    assert [int(r["step"]) for r in rows] == [10, 20, 30]
    # epsilon continues its schedule rather than restarting at 1
    eps = [float(r["epsilon"]) for r in rows]
    assert eps[2] < eps[1] < eps[0] < 1.0
    agent = VersusAgent.load(out)
    t = Tower.initial(7)
    assert agent.best_move(t) in t.legal_moves()
    assert agent.metadata["mode"] == "versus" and agent.metadata["levels"] == [6, 7]


def test_checkpoint_round_trip_and_refusals(tmp_path):
    torch.manual_seed(0)
    net = VersusQNet(VersusNetConfig(conv_channels=2, hidden=16, row_hidden=8))
    path = tmp_path / "v.safetensors"
    save_checkpoint(path, {f"net.{k}": v for k, v in net.state_dict().items()},
                    {"network": net.cfg.to_json(), "step": 3})
    agent = VersusAgent.load(path)
    t = Tower.initial(9)
    q_ref = VersusAgent(net).q_values(t)
    assert agent.q_values(t) == pytest.approx(q_ref)

    data = path.read_bytes()
    (tmp_path / "short.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(VersusCheckpointError, match="truncated|damaged"):
        VersusAgent.load(tmp_path / "short.safetensors")
    tampered = bytearray(data)
    tampered[-5] ^= 0xFF
    (tmp_path / "bad.safetensors").write_bytes(bytes(tampered))
    with pytest.raises(VersusCheckpointError, match="digest"):
        VersusAgent.load(tmp_path / "bad.safetensors")
    with pytest.raises(VersusCheckpointError, match="does not exist"):
        VersusAgent.load(tmp_path / "missing.safetensors")
    save_checkpoint(tmp_path / "single.safetensors", {"w": torch.zeros(1)}, {"kind": "single"})
    with pytest.raises(VersusCheckpointError, match="not a versus"):
        load_checkpoint(tmp_path / "single.safetensors")
    other = VersusQNet(VersusNetConfig(conv_channels=3, hidden=16, row_hidden=8))
    save_checkpoint(tmp_path / "mismatch.safetensors", {f"net.{k}": v for k, v in other.state_dict().items()},
                    {"network": net.cfg.to_json()})
    with pytest.raises(VersusCheckpointError, match="does not fit"):
        VersusAgent.load(tmp_path / "mismatch.safetensors")


# --- the shipped checkpoint -----------------------------------------------------------------

def test_shipped_versus_checkpoint_loads_small_and_plays_legal_moves():
    from jenga_viz.agent.versus import default_versus_checkpoint

    path = default_versus_checkpoint()
    assert path.stat().st_size < 5 * 1024 * 1024
    agent = VersusAgent.load()
    assert agent.metadata["mode"] == "versus" and agent.metadata["levels"] == list(range(6, 19))
    assert agent.metadata["step"] > 0
    for t in _random_towers(30, seed=5):
        assert t.is_legal(agent.best_move(t))


@pytest.mark.slow
def test_shipped_versus_checkpoint_meets_the_issue_figures():
    agent = VersusAgent.load()
    kept = value_kept_on_random_positions(range(6, 19), positions=60, agent=agent, seed=11)
    assert kept["value_kept_rate"] >= 0.99, kept
    vs_random = evaluate_versus(list(range(6, 19)), "random", games=130, agent=agent, seed=11)
    assert vs_random["wins"] >= 0.95 * vs_random["games"], vs_random
    vs_solver = evaluate_versus(list(range(6, 19)), "solver", games=130, agent=agent, seed=11)
    assert vs_solver["wins"] >= 0.95 * vs_solver["games"], vs_solver


def test_physics_game_is_lost_by_the_player_whose_move_pybullet_topples():
    pytest.importorskip("pybullet")
    from jenga_viz.agent.versus_physics import play_physics_game

    t = Tower.from_layout(KNOWN)   # (0, 1) leaves one side block on level 0: it falls
    rng = np.random.default_rng(0)
    out = play_physics_game(_Scripted(lambda _: (0, 1)), t, "random", agent_first=True, rng=rng)
    assert out == {"agent_won": False, "moves": 1, "physics_vs_rules": 0, "physics_fell_rules_stood": 0}


# --- the command line -------------------------------------------------------------------------

def test_cli_eval_versus_prints_the_issue_keys(capsys):
    import json

    from jenga_viz.cli import main

    assert main(["eval", "--mode", "versus", "--levels", "6-7", "--opponent", "solver", "--games", "4",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert {"games", "wins", "losses", "first_player_games", "value_kept_rate"} <= set(res)
    assert res["games"] == 4 and res["wins"] + res["losses"] == 4 and res["first_player_games"] == 4


def test_cli_versus_refuses_pybullet_in_one_line(capsys):
    from jenga_viz.cli import main

    assert main(["eval", "--mode", "versus", "--levels", "6", "--physics", "pybullet"]) == 2
    err = capsys.readouterr().err
    assert "rules engine only" in err and "Traceback" not in err
