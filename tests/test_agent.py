"""The DQN agent's pieces: network, encodings, masks, the TD target, n-step backups, replay, the API."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from jenga_viz.agent.api import Agent, AgentHolder
from jenga_viz.agent.checkpoint import save_checkpoint
from jenga_viz.agent.encoding import encode, heuristic_features, patterns_to_boards, removal_table, towers_to_arrays
from jenga_viz.agent.network import NetConfig, QNetwork, RowConv2d
from jenga_viz.agent.play import RulesGames, seed_rewards
from jenga_viz.agent.replay import NStepBackups, ReplayBuffer, Transitions
from jenga_viz.agent.targets import MASK_VALUE, greedy_actions, masked_max, td_targets
from jenga_viz.agent.train import make_config
from jenga_viz.batched import BatchedTowers
from jenga_viz.tower import Tower, direction_channel, h_max_for, reward


def _net(levels: int = 4, **kw) -> QNetwork:
    torch.manual_seed(0)
    return QNetwork(NetConfig.for_levels(levels, **kw))


# --- network --------------------------------------------------------------------------

def test_rowconv_equals_a_padded_2x3_convolution():
    conv = RowConv2d(2, 5)
    ref = torch.nn.Conv2d(2, 5, (2, 3), padding=(0, 1))
    ref.weight.data.copy_(conv.weight.data)
    ref.bias.data.copy_(conv.bias.data)
    x = torch.rand(4, 2, 7, 3)
    rows = x.permute(0, 2, 3, 1).reshape(4, 7, 6)
    got = conv(rows).reshape(4, 6, 3, 5).permute(0, 3, 1, 2)
    assert torch.allclose(got, ref(x), atol=1e-6)


@pytest.mark.parametrize("dir_,heu,dueling", [(True, True, True), (False, True, False), (True, False, True),
                                              (False, False, False)])
def test_network_output_covers_every_flat_action(dir_, heu, dueling):
    net = _net(5, dir=dir_, heu=heu, dueling=dueling)
    pats = np.zeros((3, 13), dtype=np.uint8)
    pats[:, :5] = 7
    q = net.q_patterns(pats)
    assert q.shape == (3, 39) and torch.isfinite(q).all()
    # the switches change the architecture (so a checkpoint of one is refused by the other)
    assert ("heu_fc.0.weight" in net.state_dict()) == heu
    assert net.state_dict()["conv.0.weight"].shape[1] == (2 if dir_ else 1)


def test_width_scales_with_height():
    small, big = NetConfig.for_levels(3), NetConfig.for_levels(18)
    assert big.hidden > small.hidden and big.channels > small.channels


def test_encodings_match_the_seed():
    t = Tower.from_layout("111 010 101 010 111")
    pats = np.zeros((1, t.h_max), dtype=np.uint8)
    pats[0, : t.height] = t.levels
    assert np.array_equal(patterns_to_boards(pats)[0], t.board())
    feats = heuristic_features(pats)[0] * t.h_max
    assert feats[0] == pytest.approx(2)  # two [0,1,0] levels
    assert feats[1] * t.h_max == pytest.approx(3)  # one [1,0,1] level at level 2 -> height 3
    assert direction_channel(3)[:, 0].tolist() == [1, 0, 1]


# --- masks and the TD target ------------------------------------------------------------

def test_td_target_by_hand_with_masks_and_a_terminal_row():
    returns = torch.tensor([1.0, 2.0, -10.0, 0.5])
    factors = torch.tensor([0.9, 0.81, 0.0, 0.9])      # 0: the game ended, nothing to bootstrap
    next_q = torch.tensor([[5.0, 9.0, 1.0],
                           [5.0, 9.0, 1.0],
                           [3.0, 3.0, 3.0],
                           [7.0, 7.0, 7.0]])
    mask = torch.tensor([[True, False, True],   # the 9 is masked: max is 5
                         [False, True, False],
                         [False, False, False],  # terminal: all false
                         [False, False, False]])  # no legal move: no bootstrap either
    y = td_targets(returns, factors, mask, next_q)
    expected = torch.tensor([1.0 + 0.9 * 5.0, 2.0 + 0.81 * 9.0, -10.0, 0.5])
    assert torch.allclose(y, expected)
    assert torch.isfinite(y).all()
    # Double DQN: the online net picks (among legal), the target net values
    online = torch.tensor([[0.0, 100.0, 1.0], [0.0, 1.0, 0.0], [1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    y2 = td_targets(returns, factors, mask, next_q, online)
    assert torch.allclose(y2, torch.tensor([1.0 + 0.9 * 1.0, 2.0 + 0.81 * 9.0, -10.0, 0.5]))


def test_negamax_target_is_minus_the_opponents_best_legal_value():
    # Toppled (the mover lost), the opponent left with no safe move (the mover won), and two
    # positions that go on, valued for the opponent to move: the target is minus its best.
    returns = torch.tensor([-1.0, 1.0, 0.0, 0.0])
    factors = torch.tensor([0.0, 0.0, -1.0, -1.0])
    next_q = torch.tensor([[0.9, 0.9, 0.9, 0.9],
                           [0.9, 0.9, 0.9, 0.9],
                           [0.7, -0.2, 0.95, 0.1],      # 0.95 is illegal: the opponent's best is 0.7
                           [-0.4, -0.6, 5.0, -0.9]])   # every legal reply loses: best -0.4
    mask = torch.tensor([[False] * 4, [False] * 4, [True, True, False, True], [True, True, False, True]])
    assert td_targets(returns, factors, mask, next_q).tolist() == pytest.approx([-1.0, 1.0, -0.7, 0.4])
    # Two plies on, the same player moves again: the factor is +gamma**2; clip bounds the target.
    y = td_targets(torch.zeros(1), torch.tensor([0.81]), torch.tensor([[True, True]]), torch.tensor([[0.3, 9.0]]),
                   clip=1.0)
    assert y.item() == pytest.approx(1.0)


def test_masked_max_is_finite_for_all_false_rows():
    q = torch.tensor([[MASK_VALUE * 10, 1.0], [float("-inf"), 2.0]])
    m = torch.zeros(2, 2, dtype=bool)
    assert torch.equal(masked_max(q, m), torch.zeros(2))


def test_untrained_network_never_picks_an_illegal_move():
    rng = np.random.default_rng(0)
    for levels in (3, 5, 8):
        net = _net(levels)
        towers = BatchedTowers(64, levels)
        for _ in range(6 * levels):
            masks = towers.action_masks()
            a = greedy_actions(net.q_patterns(towers.patterns), masks)
            live = masks.any(axis=1)
            assert masks[np.flatnonzero(live), a[live]].all()
            assert (a[~live] == -1).all()
            # play on with random legal moves to reach varied positions
            r = towers.sample_actions(rng)
            res = towers.step(np.where(r >= 0, r, 0))
            assert not res.illegal.any()
            towers.reset(towers.collapsed | ~towers.has_safe_move())


def test_untrained_agent_best_move_is_always_legal():
    net = _net(4)
    agent = Agent(net, {"levels": 4})
    rng = np.random.default_rng(1)
    for _ in range(20):
        t = Tower.initial(4)
        while t.has_safe_move():
            move = agent.best_move(t)
            assert t.is_legal(move)
            q = agent.q_values(t)
            assert set(q) == set(t.legal_moves())
            moves = t.safe_moves()
            t = t.play(moves[rng.integers(len(moves))])


# --- reward, environment, n-step, replay -----------------------------------------------------

def test_vectorised_reward_equals_tower_reward():
    rng = np.random.default_rng(3)
    towers = BatchedTowers(32, 5)
    for _ in range(30):
        a = towers.sample_actions(rng)
        res = towers.step(np.where(a >= 0, a, 0))
        r = seed_rewards(towers.patterns, towers.moves, res.collapsed, res.goal, "local")
        for i in range(32):
            if a[i] < 0:
                continue
            t = towers.tower(i)
            assert r[i] == pytest.approx(reward(t, int(towers.moves[i]), bool(res.goal[i]), "local"))
        towers.reset(towers.collapsed | res.goal)


def test_games_report_finished_games_and_reset():
    games = RulesGames(8, [3], h_max_for(3), seed=0)
    seen = 0
    for _ in range(50):
        step = games.step(games.random_actions())
        seen += len(step.finished)
        assert len(step.finished) == int(step.dones.sum())
        for i, moves, _, _ in step.finished:
            assert step.dones[i] and 0 <= moves <= 8
            assert games.moves[i] == 0   # the game restarted
    assert seen > 0


def _push_game(backups: NStepBackups, rewards, dones, follow=None) -> Transitions:
    """One game in one slot, position k written as the pattern k (so a transition names its positions)."""
    obs = lambda k: np.full((1, 4), k, dtype=np.uint8)  # noqa: E731
    mask = np.ones((1, 12), dtype=bool)
    outs = []
    for k, (r, d) in enumerate(zip(rewards, dones)):
        f = None if follow is None else np.array([follow[k]])
        out = backups.push(obs(k), mask, np.array([k]), np.array([r]), obs(k + 1), mask, np.array([d]), f)
        if out is not None:
            outs.append(out)
    t = Transitions.concat(outs)
    order = np.argsort(t.actions)
    return Transitions(*(getattr(t, f)[order] for f in ("obs", "obs_mask", "actions", "returns", "factors",
                                                         "next_obs", "next_mask")))


def test_nstep_returns_by_hand():
    g = 0.5
    t = _push_game(NStepBackups(1, 3, g, h_max=4), [1.0, 2.0, 4.0, 8.0, 16.0], [False] * 4 + [True])
    assert t.actions.tolist() == [0, 1, 2, 3, 4]
    assert t.returns.tolist() == [1 + 2 * g + 4 * g * g, 2 + 4 * g + 8 * g * g, 4 + 8 * g + 16 * g * g, 8 + 16 * g, 16]
    assert t.factors.tolist() == [g ** 3, g ** 3, 0, 0, 0]
    assert t.next_obs[0, 0] == 3 and t.next_obs[1, 0] == 4


def test_negamax_backups_follow_greedy_replies_and_cut_at_exploration():
    # Five moves; the game ends with move 4 leaving the opponent no safe move (+1 for its mover).
    rewards, dones = [0, 0, 0, 0, 1], [False] * 4 + [True]
    greedy = [True, True, False, True, True]   # move 2 was exploratory
    t = _push_game(NStepBackups(1, 16, 1.0, 4, sign=-1.0), rewards, dones, greedy)
    # (return, factor, bootstrap position) per move
    got = list(zip(t.returns.tolist(), t.factors.tolist(), t.next_obs[:, 0].tolist()))
    assert got[4][:2] == (1.0, 0.0)           # terminal
    assert got[3][:2] == (-1.0, 0.0)          # the greedy reply won: the mover of move 3 lost
    assert got[2][:2] == (1.0, 0.0)           # two plies back: the sign flips again
    assert got[1] == (0.0, -1.0, 2)           # reply 2 was exploratory: bootstrap at position 2
    assert got[0] == (0.0, 1.0, 2)            # reply 1 greedy: follow it, the sign flips
    one = _push_game(NStepBackups(1, 1, 1.0, 4, sign=-1.0), rewards, dones, greedy)
    assert list(zip(one.returns, one.factors, one.next_obs[:, 0])) == [
        (0, -1, 1), (0, -1, 2), (0, -1, 3), (0, -1, 4), (1, 0, 5)]
    disc = _push_game(NStepBackups(1, 16, 0.9, 4, sign=-1.0), rewards, dones, greedy)
    assert disc.returns[3] == pytest.approx(-0.9) and disc.returns[2] == pytest.approx(0.81)
    assert disc.factors[1] == pytest.approx(-0.9) and disc.factors[0] == pytest.approx(0.81)
    two = _push_game(NStepBackups(1, 2, 1.0, 4, sign=-1.0), rewards, dones, [True] * 5)
    assert (two.returns[3], two.factors[3]) == (-1.0, 0.0)                    # two plies to the end
    assert (two.returns[2], two.factors[2], two.next_obs[2, 0]) == (0.0, 1.0, 4)  # two plies, then bootstrap


def test_replay_buffer_evicts_oldest():
    buf = ReplayBuffer(5, h_max=4)
    for k in range(8):
        buf.add(Transitions(np.full((1, 4), k), np.ones((1, 12), bool), np.array([k]), np.array([float(k)]),
                            np.array([1.0]), np.zeros((1, 4)), np.ones((1, 12), bool)))
    assert buf.size == 5
    assert sorted(buf.actions.tolist()) == [3, 4, 5, 6, 7]
    assert sorted(buf.sample(64)["actions"].tolist())[0] >= 3


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="levels"):
        make_config("tuned", levels=1)
    with pytest.raises(ValueError, match="gamma"):
        make_config("tuned", gamma=1.5)
    with pytest.raises(ValueError, match="preset"):
        make_config("nope")
    with pytest.raises(ValueError, match="unknown training option"):
        make_config("tuned", colour="red")


def test_epsilon_schedule():
    cfg = make_config("tuned", learning_starts=100, eps_start=0.5, eps_end=0.1, eps_decay_steps=100)
    assert make_config("tuned", "versus").epsilon(12_800 + 83_200) == pytest.approx(0.05)
    assert cfg.epsilon(0) == 1.0 and cfg.epsilon(99) == 1.0
    assert cfg.epsilon(100) == pytest.approx(0.5)
    assert cfg.epsilon(150) == pytest.approx(0.3)
    assert cfg.epsilon(10_000) == pytest.approx(0.1)


# --- API ------------------------------------------------------------------------------------

def test_agent_refuses_a_tower_too_tall_for_it():
    agent = Agent(_net(3), {"levels": 3})
    with pytest.raises(ValueError, match="trained for 3 levels"):
        agent.q_values(Tower.initial(6))


def test_agent_holder_swaps_while_another_thread_uses_the_old_agent(tmp_path):
    a1, a2 = Agent(_net(3), {"levels": 3, "tag": 1}), Agent(_net(3), {"levels": 3, "tag": 2})
    holder = AgentHolder(a1)
    errors: list[BaseException] = []
    stop = threading.Event()

    def user():
        try:
            while not stop.is_set():
                agent = holder.get()
                t = Tower.initial(3)
                for _ in range(3):
                    t = t.play(agent.best_move(t)) if t.has_safe_move() else t
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=user) for _ in range(3)]
    for th in threads:
        th.start()
    for k in range(50):
        old = holder.swap(a2 if k % 2 == 0 else a1)
        assert old in (a1, a2)
    path = save_checkpoint(tmp_path / "c.safetensors", _net(3), {"step": 1})
    holder.load(path)
    stop.set()
    for th in threads:
        th.join()
    assert not errors
    assert holder.get().metadata["step"] == 1
    with pytest.raises(ValueError):
        holder.load(tmp_path / "missing.safetensors")
    assert holder.get().metadata["step"] == 1  # a failed load keeps the current agent


def test_best_move_is_the_highest_q_value_and_analyse_agrees():
    # (speed is measured by `jenga-viz bench train --latency`, not by a timed test)
    agent = Agent(_net(6), {"levels": 6})
    t = Tower.initial(6)
    while t.has_safe_move():
        q = agent.q_values(t)
        best = agent.best_move(t)
        assert q[best] == max(q.values())
        values, best2 = agent.analyse(t)
        assert best2 == best and values == q
        grid = agent.q_grid(t)
        assert grid[best] == pytest.approx(q[best])
        t = t.play(t.safe_moves()[0])


def test_trainer_runs_in_a_thread_and_stops_on_request(tmp_path):
    from jenga_viz.agent.train import Trainer

    cfg = make_config("tuned", levels=3, total_steps=10 ** 7, eval_every=256, learning_starts=256,
                      out=str(tmp_path / "t.safetensors"))
    trainer = Trainer(cfg)
    stop = threading.Event()
    seen: list[tuple] = []

    def on_checkpoint(path, meta):
        seen.append((path, meta))
        agent = Agent.load(path)  # what the app does: load the new checkpoint and swap it in
        assert agent.metadata["step"] == meta["step"]
        if len(seen) >= 2:
            stop.set()

    result: dict = {}
    th = threading.Thread(target=lambda: result.update(trainer.run(stop, on_checkpoint=on_checkpoint)))
    th.start()
    th.join(timeout=60)
    assert not th.is_alive(), "the trainer did not stop when asked"
    assert len(seen) >= 2 and seen[1][1]["step"] > seen[0][1]["step"]
    assert result["steps"] < 10 ** 7


# --- the versus network: the same QNetwork with the shared head ---------------------------

def test_solo_and_versus_are_one_network_with_one_trunk_and_one_heu_scaling():
    solo, versus = QNetwork(NetConfig.for_levels(18)), QNetwork(NetConfig.for_versus(18))
    for net in (solo, versus):
        assert isinstance(net.conv[0], RowConv2d) and "heu_fc.0.weight" in net.state_dict()
    assert hasattr(solo, "advantage") and not hasattr(solo, "level_head")
    assert hasattr(versus, "level_head") and not hasattr(versus, "advantage")
    # The Heu features of the tallest possible tower stay in [0, 1] for any board.
    pats = np.full((1, 52), 0b101, dtype=np.uint8)
    assert 0 < heuristic_features(pats).max() <= 1
    pats[:] = 0b010
    assert heuristic_features(pats)[0, 0] == 1.0
    t = Tower.initial(5).play((1, 1))
    pats, masks = towers_to_arrays([t], 52)
    b = encode(pats, versus.cfg, masks)
    assert np.array_equal(b.board[0, 1].numpy()[:, 0], direction_channel(52)[:, 0])  # the rules' Dir channel
    takeable_rows = b.board[0, 2].numpy()[:, 0]                                      # rows of levels 0..3
    assert takeable_rows[-4:].tolist() == [1, 1, 1, 1] and takeable_rows[:-4].sum() == 0


def test_count_features_count_full_and_side_gap_takeable_levels():
    # top first: unfinished top "100", then 111 (not yet takeable), 110, 011, 101, 111
    t = Tower.from_layout("100 111 110 011 101 111")
    pats, masks = towers_to_arrays([t], 52)
    enc = encode(pats, NetConfig.for_versus(18), masks)
    counts = enc.counts[0].numpy()
    assert counts[:53].argmax() == 1            # one takeable full level (level 0)
    assert counts[53:106].argmax() == 2         # two side-gap levels (110, 011)


def test_removal_table_says_what_each_removal_does():
    d_full, d_gap, topples = removal_table()
    full, gap_01, sides, centre = 0b111, 0b011, 0b101, 0b010
    # 111: a side removal leaves a side gap, the centre removal leaves the dead 101.
    assert (d_full[full, 0], d_gap[full, 0], topples[full, 0]) == (-1, 1, False)
    assert (d_full[full, 1], d_gap[full, 1], topples[full, 1]) == (-1, 0, False)
    # layout "110" (slots 0 and 1): taking slot 0 leaves 010 (stands, dead); slot 1 topples.
    assert (d_gap[gap_01, 0], topples[gap_01, 0]) == (-1, False)
    assert topples[gap_01, 1]
    assert topples[sides, 0] and topples[sides, 2] and topples[centre, 1]


def test_untrained_versus_agent_never_picks_an_illegal_move_and_ranks_them_all(random_positions):
    torch.manual_seed(0)
    agent = Agent(QNetwork(NetConfig.for_versus(18)), {"kind": "versus"})
    towers = random_positions(80, seed=2)
    for t, move in zip(towers, agent.best_moves(towers)):
        assert t.is_legal(move), (t.layout(), move)
    ranked = agent.ranked_moves(towers[0])
    assert {m for m, _ in ranked} == set(towers[0].legal_moves())
    assert [q for _, q in ranked] == sorted((q for _, q in ranked), reverse=True)
    assert ranked[0][0] == agent.best_move(towers[0])


def test_masked_actions_lose_even_when_the_network_rates_them_highest():
    torch.manual_seed(0)
    net = QNetwork(NetConfig.for_versus(18))
    with torch.no_grad():
        net.level_head.out.bias.fill_(1000.0)   # every action scores huge, illegal ones included
    agent = Agent(net, {"kind": "versus"})
    t = Tower.from_layout("111 010 110")
    assert agent.best_move(t) in t.legal_moves()


def test_the_versus_agent_refuses_a_tower_that_outgrows_its_board():
    agent = Agent(QNetwork(NetConfig.for_versus(7)), {"kind": "versus"})
    assert agent.plays(Tower.initial(7)) is None
    with pytest.raises(ValueError, match="19-row board"):
        agent.best_move(Tower.initial(8))
