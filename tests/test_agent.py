"""The DQN agent: networks, masks, the TD target, n-step returns, the reward, the API."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from jenga_viz.agent.api import Agent, AgentHolder
from jenga_viz.agent.checkpoint import save_checkpoint
from jenga_viz.agent.dqn import (
    NEG,
    NStepAccumulator,
    ReplayBuffer,
    RulesVecEnv,
    greedy_actions,
    make_config,
    masked_max,
    seed_rewards,
    td_targets,
)
from jenga_viz.agent.network import NetConfig, QNetwork, RowConv2d, heuristic_features, patterns_to_boards
from jenga_viz.batched import BatchedTowers
from jenga_viz.tower import Tower, direction_channel, reward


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
    rewards = torch.tensor([1.0, 2.0, -10.0, 0.5])
    dones = torch.tensor([0.0, 0.0, 1.0, 0.0])
    discounts = torch.tensor([0.9, 0.81, 0.0, 0.9])
    next_q = torch.tensor([[5.0, 9.0, 1.0],
                           [5.0, 9.0, 1.0],
                           [3.0, 3.0, 3.0],
                           [7.0, 7.0, 7.0]])
    mask = torch.tensor([[True, False, True],   # the 9 is masked: max is 5
                         [False, True, False],
                         [False, False, False],  # terminal: all false
                         [False, False, False]])  # no legal move: no bootstrap either
    y = td_targets(rewards, dones, discounts, mask, next_q)
    expected = torch.tensor([1.0 + 0.9 * 5.0, 2.0 + 0.81 * 9.0, -10.0, 0.5])
    assert torch.allclose(y, expected)
    assert torch.isfinite(y).all()
    # Double DQN: the online net picks (among legal), the target net values
    online = torch.tensor([[0.0, 100.0, 1.0], [0.0, 1.0, 0.0], [1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    y2 = td_targets(rewards, dones, discounts, mask, next_q, online)
    assert torch.allclose(y2, torch.tensor([1.0 + 0.9 * 1.0, 2.0 + 0.81 * 9.0, -10.0, 0.5]))


def test_masked_max_is_finite_for_all_false_rows():
    q = torch.tensor([[NEG * 10, 1.0], [float("-inf"), 2.0]])
    m = torch.zeros(2, 2, dtype=bool)
    assert torch.equal(masked_max(q, m), torch.zeros(2))


def test_untrained_network_never_picks_an_illegal_move():
    rng = np.random.default_rng(0)
    for levels in (3, 5, 8):
        net = _net(levels)
        towers = BatchedTowers(64, levels)
        for _ in range(6 * levels):
            masks = towers.action_masks()
            a = greedy_actions(net, towers.patterns, masks)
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


def test_env_reports_finished_games_and_resets():
    env = RulesVecEnv(8, 3, seed=0)
    seen = 0
    for _ in range(50):
        obs, masks = env.observe()
        step = env.step(env.random_actions())
        seen += len(step.finished)
        assert len(step.finished) == int(step.dones.sum())
        for moves, _, _ in step.finished:
            assert 0 <= moves <= 8
    assert seen > 0


def test_nstep_returns_by_hand():
    g = 0.5
    acc = NStepAccumulator(1, 3, g, h_max=4)
    obs = lambda k: np.full((1, 4), k, dtype=np.uint8)  # noqa: E731
    mask = np.ones((1, 12), dtype=bool)
    outs = []
    for k, (r, d) in enumerate([(1.0, False), (2.0, False), (4.0, False), (8.0, False), (16.0, True)]):
        out = acc.push(obs(k), np.array([k]), np.array([r]), obs(k + 1), mask, np.array([d]))
        if out is not None:
            outs.append(out)
    o, a, ret, nxt, _, done, disc = (np.concatenate([x[f] for x in outs]) for f in range(7))
    assert a.tolist() == [0, 1, 2, 3, 4]
    assert ret.tolist() == [1 + 2 * g + 4 * g * g, 2 + 4 * g + 8 * g * g, 4 + 8 * g + 16 * g * g, 8 + 16 * g, 16]
    assert done.tolist() == [0, 0, 1, 1, 1]
    assert disc[:2].tolist() == [g ** 3, g ** 3]
    assert nxt[0, 0] == 3 and nxt[1, 0] == 4


def test_replay_buffer_evicts_oldest():
    buf = ReplayBuffer(5, h_max=4)
    for k in range(8):
        buf.add(np.full((1, 4), k), [k], [float(k)], np.zeros((1, 4)), np.ones((1, 12), bool), [0.0], [1.0])
    assert buf.size == 5
    assert sorted(buf.actions.tolist()) == [3, 4, 5, 6, 7]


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
    from jenga_viz.agent.api import Trainer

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
