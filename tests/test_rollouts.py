"""Training on pybullet: towers in worker processes or Ray actors, validated on pybullet, bad input refused."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

from jenga_viz import rollouts
from jenga_viz.agent.play import PhysicsGames
from jenga_viz.cli import main
from jenga_viz.tower import Tower, action_index

pytestmark = pytest.mark.timeout(300)


def _play(games: PhysicsGames, steps: int) -> list[tuple]:
    """``steps`` random moves in every game: what the trainer would store, as plain data."""
    rows = []
    for _ in range(steps):
        obs, masks = games.observe()
        actions = games.random_actions()
        res = games.step(actions)
        rows.append((obs.tolist(), masks.tolist(), actions.tolist(), res.next_patterns.tolist(),
                     res.rewards.tolist(), res.dones.tolist(), res.finished))
    return rows


def test_worker_processes_give_the_transitions_of_one_process():
    """Each tower's randomness is its own: 2 workers, 1 worker and this process play the same games."""
    runs = {}
    for workers in (0, 1, 2):
        games = PhysicsGames(4, [4], 10, seed=7, workers=workers)
        try:
            runs[workers] = _play(games, 12)
            if workers == 2:
                assert len(set(games.pool.pids)) == 2 and os.getpid() not in games.pool.pids
        finally:
            games.close()
    assert runs[0] == runs[1] == runs[2]
    assert any(row[6] for row in runs[0]), "some games ended, so fresh towers were built too"


def test_a_worker_that_dies_is_restarted_with_its_towers_where_they_stood():
    games = PhysicsGames(2, [6], 16, seed=3, workers=2)
    try:
        for level in range(3):  # the centre blocks of the lowest levels: the tower stands
            a = (games.h_max - 1 - level) * 3 + 1
            games.step(np.array([a, a]))
        before = [st.tower.levels for st in games.pool.states]
        moves = games.moves.copy()
        old = games.pool.pids
        restarted = rollouts.FAILURES["workers_restarted"]
        os.kill(old[0], signal.SIGKILL)
        a = (games.h_max - 1 - 3) * 3 + 1  # the centre of level 3, still full: the tower stands
        res = games.step(np.array([a, a]))
        assert rollouts.FAILURES["workers_restarted"] == restarted + 1
        assert games.pool.pids[0] != old[0] and games.pool.pids[1] == old[1]
        # The dead worker's tower was rebuilt where it stood and played its move: its game went on.
        assert not res.dones.any()
        assert games.moves[0] == moves[0] + 1
        assert games.pool.states[0].tower.levels == Tower(before[0]).play((3, 1)).levels
        _play(games, 2)
    finally:
        games.close()


def test_training_goes_on_when_a_worker_is_killed(tmp_path):
    from jenga_viz.agent.train import Trainer, make_config

    cfg = make_config("tuned", levels=4, physics="pybullet", workers=2, num_envs=2, total_steps=120,
                      eval_every=40, learning_starts=20, batch_size=16, val_seeds=(500_000,),
                      out=str(tmp_path / "k.safetensors"))
    games = PhysicsGames(2, [4], cfg.h_max, seed=0, workers=2)
    restarted = rollouts.FAILURES["workers_restarted"]
    killed = []

    def kill_one(path, meta):
        if not killed:
            killed.append(games.pool.pids[1])
            os.kill(killed[0], signal.SIGKILL)

    summary = Trainer(cfg, games=games).run(on_checkpoint=kill_one)
    assert killed and summary["steps"] == 120
    assert rollouts.FAILURES["workers_restarted"] > restarted
    assert games.pool.shards == []  # closed at the end of the run


def test_two_steps_in_flight_give_the_transitions_of_steps_taken_one_at_a_time():
    """The trainer keeps one bank's step in flight while it learns from the other's: the same moves
    played that way (banks of towers 0, 2 and 1, 3, each step queued behind the other) end in the
    same towers as one step at a time, and steps are collected in the order they were sent."""
    actions_of = {}
    ends = {}
    for pipelined in (False, True):
        games = PhysicsGames(4, [4], 10, seed=5, workers=2)
        try:
            rng = np.random.default_rng(0)
            banks = [np.array([0, 2]), np.array([1, 3])]
            played = []
            if pipelined:
                tickets = []
                for k, rows in enumerate(banks):
                    acts = np.zeros(4, np.int64)
                    acts[rows] = actions_of[(0, k)]
                    tickets.append(games.submit(acts, np.isin(np.arange(4), rows)))
                with pytest.raises(ValueError, match="not the oldest step in flight"):
                    games.collect(tickets[1])
                for step in range(1, 6):
                    for k, rows in enumerate(banks):
                        played.append(games.collect(tickets.pop(0)).rewards[rows].tolist())
                        if step < 5:
                            acts = np.zeros(4, np.int64)
                            acts[rows] = actions_of[(step, k)]
                            tickets.append(games.submit(acts, np.isin(np.arange(4), rows)))
            else:
                for step in range(5):
                    for k, rows in enumerate(banks):
                        acts = np.zeros(4, np.int64)
                        acts[rows] = actions_of[(step, k)] = games.random_actions(rows)
                        played.append(games.step(acts, np.isin(np.arange(4), rows)).rewards[rows].tolist())
            ends[pipelined] = (played, [(st.tower.levels, st.moves, st.game) for st in games.pool.states])
        finally:
            games.close()
    assert ends[True] == ends[False]


def _banked_run(workers: int, backend: str = "process") -> tuple:
    from jenga_viz.agent.train import Trainer, make_config

    cfg = make_config("tuned", levels=4, physics="pybullet", workers=workers, num_envs=4, total_steps=90,
                      eval_every=10**9, learning_starts=30, batch_size=16, val_seeds=(500_000,))
    games = PhysicsGames(4, [4], cfg.h_max, seed=0, workers=workers, backend=backend)
    assert games.banks == 2
    trainer = Trainer(cfg, games=games)
    summary = trainer.run()
    assert summary["steps"] == 90 and summary["updates"] > 0
    return summary["updates"], summary["games"], trainer.net.state_dict()


def _same_network(a: tuple, b: tuple) -> None:
    import torch

    assert a[:2] == b[:2]
    for name, weight in a[2].items():
        assert torch.equal(weight, b[2][name]), name


@pytest.fixture(scope="module")
def banked_on_two_workers() -> tuple:
    """The banked run on two worker processes: the reference of both tests below."""
    return _banked_run(2)


def test_banked_training_learns_the_same_network_with_one_worker_or_two(banked_on_two_workers):
    """Two banks of two towers (one step in flight while the learner learns): the run is the same
    whatever the number of workers, weights included."""
    _same_network(_banked_run(1), banked_on_two_workers)


@pytest.mark.slow  # one Ray start: 17 s alone, 18-159 s beside the other test files (make test-slow)
def test_ray_actors_give_the_transitions_and_the_trained_network_of_the_process_pool(monkeypatch,
                                                                                    banked_on_two_workers):
    """The pool starts a Ray of its own, even where RAY_ADDRESS names a cluster that is not there;
    its actors play the process pool's games, and a banked run on them (in the same Ray: one
    start, the costly part) learns the process pool's network, since Ray runs an actor's calls
    in the order they were sent, as a worker's queue does."""
    ray = pytest.importorskip("ray", reason='Ray is the optional extra: pip install -e ".[cluster]"')
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")
    runs = {}
    try:
        for backend in ("process", "ray"):
            games = PhysicsGames(4, [4], 10, seed=11, workers=2, backend=backend)
            try:
                runs[backend] = _play(games, 8)
                if backend == "ray":
                    assert len(set(games.pool.pids)) == 2 and os.getpid() not in games.pool.pids
            finally:
                games.close()
        assert runs["ray"] == runs["process"]
        assert ray.is_initialized()
        on_ray = _banked_run(2, backend="ray")
    finally:
        ray.shutdown()
    _same_network(banked_on_two_workers, on_ray)


def test_a_banked_run_that_reaches_its_episodes_validates_once_and_stops():
    """The other bank's step in flight is dropped at the stop, not played and validated again."""
    from jenga_viz.agent.train import Trainer, make_config

    cfg = make_config("tuned", levels=4, physics="pybullet", workers=2, num_envs=4, total_steps=10**6,
                      total_episodes=3, eval_every=10**9, learning_starts=10**6, val_seeds=(500_000,))
    games = PhysicsGames(4, [4], cfg.h_max, seed=0, workers=2)
    trainer = Trainer(cfg, games=games)
    summary = trainer.run()
    assert 3 <= summary["games"] <= 4  # the bank that ended the third game may end a fourth with it
    assert len(trainer.history) == 1 and trainer.history[0]["games"] == summary["games"]


def test_a_worker_that_dies_with_two_steps_in_flight_is_rebuilt_and_both_are_played():
    games = PhysicsGames(4, [6], 16, seed=3, workers=2)
    try:
        first = games.submit(games.random_actions(), np.array([True, False, True, False]))
        games.collect(first)
        states = [(st.tower.levels, st.moves) for st in games.pool.states]
        restarted = rollouts.FAILURES["workers_restarted"]
        victim = games.pool.pids[1]
        os.kill(victim, signal.SIGSTOP)  # it takes neither step before it dies
        a = games.submit(games.random_actions(), np.array([False, True, False, True]))
        b = games.submit(games.random_actions(), np.array([True, False, True, False]))
        os.kill(victim, signal.SIGKILL)
        games.collect(a)
        games.collect(b)
        assert rollouts.FAILURES["workers_restarted"] == restarted + 1
        moved = [st.moves - m for st, (_, m) in zip(games.pool.states, states)]
        # every tower played its one move (or its game ended and a fresh one began)
        assert all(d == 1 or st.moves == 0 for d, st in zip(moved, games.pool.states)), moved
    finally:
        games.close()


@pytest.mark.parametrize("argv, says", [
    (["--workers", "0"], "--workers must be a whole number from 1"),
    (["--workers", "-3"], "--workers must be a whole number from 1"),
    (["--workers", "100000"], "--workers must be a whole number from 1"),
    (["--workers", "two"], "--workers must be a whole number"),
    (["--ray", "127.0.0.1:1"], "no Ray cluster answers there"),
    (["--ray", "nonsense"], "is not an address"),
    (["--init", "checkpoints/dqn-levels-10.safetensors"], "was trained for 10 levels, not 5"),
    (["--envs", "0"], "--envs must be a whole number of towers from 1"),
    (["--envs", "5000"], "--envs must be a whole number of towers from 1"),
    (["--envs", "1", "--workers", "2"], "fewer towers than --workers 2"),
])
def test_bad_worker_counts_ray_addresses_and_init_heights_are_one_line_and_exit_2(capsys, argv, says):
    if "--ray" in argv:
        pytest.importorskip("ray", reason='Ray is the optional extra: pip install -e ".[cluster]"')
    code = main(["train", "--physics", "pybullet", "--levels", "5", "--steps", "10", "--no-progress", *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert says in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


@pytest.mark.parametrize("flag", [["--workers", "2"], ["--envs", "4"]])
def test_workers_without_pybullet_are_refused(capsys, flag):
    assert main(["train", "--levels", "5", *flag, "--steps", "10"]) == 2
    assert "add --physics pybullet" in capsys.readouterr().err


def _random_policy_moves(levels: int, seeds: list[int]) -> float:
    from jenga_viz.physics import PhysicsTower
    from jenga_viz.tower import Tower

    rng = np.random.default_rng(0)
    made = []
    for s in seeds:
        sim = PhysicsTower.from_tower(Tower.initial(levels), seed=s)
        moves = 0
        try:
            while sim.tower.has_safe_move():
                legal = sim.tower.legal_moves()
                result = sim.extract(legal[rng.integers(len(legal))])
                if result.collapsed or sim.tower.collapsed:
                    break
                moves += 1
        finally:
            sim.close()
        made.append(moves)
    return float(np.mean(made))


@pytest.mark.slow
def test_train_on_pybullet_with_two_workers_is_validated_on_pybullet_and_beats_random(tmp_path, capsys):
    """The issue's check: train --physics pybullet --levels 5 --steps 1500 --workers 2."""
    from jenga_viz.agent.api import Agent
    from jenga_viz.agent.checkpoint import read_metadata
    from jenga_viz.agent.evaluate import evaluate

    out = tmp_path / "p5.safetensors"
    assert main(["train", "--physics", "pybullet", "--levels", "5", "--steps", "1500", "--workers", "2",
                 "--out", str(out), "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for path in (out, tmp_path / "p5-best.safetensors"):
        meta = read_metadata(path)
        assert meta["trained_on"] == "pybullet" and meta["validated_on"] == "pybullet"
        assert meta["validation_seeds"] == [500_000, 500_001]
    assert summary["validated_on"] == "pybullet" and meta["validation_score"] == summary["best_score"]
    seeds = list(range(100, 104))  # neither training (>= 1,000,000) nor validation seeds
    # The last checkpoint, after about 250 gradient updates (the physics preset: one per four moves
    # after the first 500, random ones); the best may be an early, luckier one.
    assert read_metadata(out)["updates"] >= 240
    trained = evaluate(Agent.load(out, levels=5), 5, episodes=len(seeds), physics="pybullet", seed=seeds[0])
    random_moves = _random_policy_moves(5, seeds)
    assert trained["mean_moves"] > random_moves + 5, (trained, random_moves)


def test_a_trainer_killed_outright_leaves_no_worker_behind():
    """The workers get SIGTERM when the process that started them dies, even by SIGKILL."""
    import subprocess
    import sys
    import time

    code = ("import os, signal\n"
            "from jenga_viz.agent.play import PhysicsGames\n"
            "g = PhysicsGames(2, [3], 7, workers=2)\n"
            "print('PIDS', *g.pool.pids, flush=True)\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stdout
    line = next(x for x in out.splitlines() if x.startswith("PIDS "))  # pybullet prints on stdout too
    pids = [int(w) for w in line.split()[1:]]
    assert len(pids) == 2

    def alive(pid: int) -> bool:
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().split(")")[-1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + 20
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(p) for p in pids), "a rollout worker outlived its trainer"


def test_bench_train_on_pybullet_times_rounds_of_one_and_two_workers(capsys):
    import time

    started = time.perf_counter()
    assert main(["bench", "train", "--physics", "pybullet", "--levels", "4", "--envs", "2", "--moves", "16",
                 "--learning-starts", "4", "--repeats", "2", "--json"]) == 0
    elapsed = time.perf_counter() - started
    out = json.loads(capsys.readouterr().out)
    assert [(r["round"], r["workers"]) for r in out["results"]] == [(0, 1), (0, 2), (1, 1), (1, 2)]
    assert all(r["moves"] == 16 and r["moves_per_s"] > 0 for r in out["results"])
    # The rates are moves per second of this run's own wall clock, read here around the command:
    # the rounds it timed fit inside it (a rate per CPU second, per millisecond or per round would not).
    timed = [r["moves"] / r["moves_per_s"] for r in out["results"]]
    assert timed == pytest.approx([r["wall_s"] for r in out["results"]])
    assert 0 < sum(timed) <= elapsed, (timed, elapsed)
    rates = {(r["round"], r["workers"]): r["moves_per_s"] for r in out["results"]}
    ratios = [rates[(k, 2)] / rates[(k, 1)] for k in (0, 1)]
    assert out["ratios_2_to_1"] == pytest.approx(ratios)
    assert out["ratio_2_to_1"] == pytest.approx(sum(ratios) / 2)  # the median of two rounds
    assert out["goal_ratio_ge_1_6"] == (out["ratio_2_to_1"] >= 1.6)


def test_a_careful_push_that_stops_is_no_move_and_is_not_offered_again():
    """Training with careful pushes: a push that stops makes no move (reward 0, the same position), its
    block leaves the legal moves until a block comes out, and then it is offered again."""
    h = Tower.initial(12).h_max
    shard = rollouts.TowerShard([0], [12], h, seed=0, extract="push", careful=True)
    try:
        # Seed 0's tower is built from its training seed; find a tight block by trying the middle levels.
        start = shard.states[0].tower
        for move in [(6, 0), (6, 2), (5, 0), (7, 0), (4, 0), (8, 2)]:
            action = action_index(move, h)
            step = shard.step([action])
            st = step.states[0]
            if st.tried:
                break
            start = st.tower  # a block came out: try the next from there
        else:
            pytest.fail("no careful push stopped on this tower")
        assert step.rewards == [0.0] and step.dones == [False] and not step.ended
        assert st.tower == start and st.tried == (action,)
        mask = st.action_mask(h)
        assert not mask[action] and mask.sum() == start.action_mask(h).sum() - 1
        # A block that comes out clears the list: the stopped one is offered again.
        safe = next(m for m in start.safe_moves() if action_index(m, h) != action)
        after = shard.step([action_index(safe, h)]).states[0]
        if after.tower != start:  # it came out (it may stop too)
            assert after.tried == () and after.action_mask(h)[action] == after.tower.action_mask(h)[action]
    finally:
        shard.close()
