"""The presets as users get them: what each one is, that a validation at the optimum is learnt, the
TensorBoard log, and learning the physical game from scratch."""

from __future__ import annotations

import json

import pytest
import torch

from jenga_viz.agent.network import QNetwork
from jenga_viz.agent.train import DEFAULT_PRESET, PRESETS, Trainer, make_config
from jenga_viz.agent.validate import GreedyGame
from jenga_viz.cli import main

pytestmark = pytest.mark.timeout(600)


def test_the_physics_preset_is_the_pybullet_default_and_says_what_it_is():
    # A changed default must fail here, loudly: docs/physics-training.md measured these.
    assert DEFAULT_PRESET == {"rules": "tuned", "pybullet": "physics"}
    cfg = make_config("physics", levels=10, physics="pybullet")
    assert (cfg.num_envs, cfg.learning_starts, cfg.eps_start, cfg.eps_end, cfg.eps_decay_steps) == (4, 500, 0.5, 0.02, 4000)
    assert (cfg.eval_every, cfg.total_steps, cfg.updates_per_step, cfg.batch_size) == (500, 10_000, 1, 128)
    assert cfg.mirror and cfg.double and cfg.huber and cfg.n_step == 3 and cfg.optimizer == "adam" and cfg.lr == 1e-4
    assert (cfg.p_random_start, cfg.val_positions, cfg.val_bar, cfg.min_updates) == (0.5, 200, 1.0, 100)
    net = cfg.net_config()
    assert (net.head, net.takeable, net.counts, net.move_features, net.channels, net.hidden) == \
        ("shared", True, True, False, 4, 96)
    tuned = make_config("tuned", levels=10)
    differs = {k for k in PRESETS["physics"]["solo"] if getattr(cfg, k) != getattr(tuned, k)}
    assert differs == {"num_envs", "learning_starts", "lr", "eps_decay_steps", "eval_every", "mirror", "total_steps"}


@pytest.mark.parametrize("levels", [5, 10, 18])
def test_no_untrained_network_passes_the_validation_bar(levels):
    """The bar (the fresh tower and 200 random positions at the optimum) is why 100 updates are enough."""
    validator = GreedyGame(levels, random_positions=200)
    cfg = make_config("tuned", levels=levels)
    for seed in range(4):
        torch.manual_seed(seed)
        v = validator.validate(QNetwork(cfg.net_config()))
        assert v["random_optimal_share"] < 0.5, (seed, v)


def test_tensorboard_gets_the_same_scalar_names_as_the_csv(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = tmp_path / "tb"
    assert main(["train", "--levels", "4", "--steps", "640", "--eval-every", "320", "--out", str(tmp_path / "a.safetensors"),
                 "--tensorboard", str(tb), "--no-progress", "--json"]) == 0
    acc = EventAccumulator(str(tb))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"charts/episodic_return", "charts/episodic_length", "eval/greedy_moves",
            "eval/random_optimal_share"} <= tags
    csv_names = {line.split(",")[3] for line in (tmp_path / "a.csv").read_text().splitlines()[1:]}
    assert tags == csv_names


def test_bad_training_choices_are_one_line(capsys, tmp_path):
    for argv, words in ((["train", "--levels", "5", "--preset", "nope"], "invalid choice: 'nope'"),
                        (["train", "--levels", "6", "--mode", "versus", "--preset", "physics"],
                         "the physics preset is for solo play"),
                        (["bench", "train", "--physics", "pybullet", "--from-scratch", "--init", str(tmp_path / "x")],
                         "--from-scratch and --init both")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err and len(err.strip().splitlines()) <= 2, err
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_the_physics_preset_learns_five_levels_on_pybullet_from_scratch(tmp_path, capsys):
    """A small from-scratch run on pybullet reaches 20 of 20 on held-out physics seeds."""
    from jenga_viz.agent.checkpoint import read_metadata

    out = tmp_path / "p.safetensors"
    assert main(["train", "--physics", "pybullet", "--levels", "5", "--steps", "2000", "--eval-every", "250",
                 "--seed", "3", "--out", str(out), "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    best = tmp_path / "p-best.safetensors"
    meta = read_metadata(best)
    assert meta["init"] == "none" and meta["trained_on"] == meta["validated_on"] == "pybullet"
    assert summary["best_score"] == 20
    assert main(["eval", "--physics", "pybullet", "--levels", "5", "--episodes", "3", "--seed", "400",
                 "--checkpoint", str(best), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["moves_all"] == [20, 20, 20]
