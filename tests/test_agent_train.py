"""The one trainer, in both modes: it learns, it counts moves, the flags mean the same, it resumes."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
import torch

from jenga_viz.agent.api import Agent, default_checkpoint
from jenga_viz.agent.checkpoint import read_checkpoint, read_metadata
from jenga_viz.agent.matches import evaluate_versus
from jenga_viz.agent.network import QNetwork
from jenga_viz.agent.play import RulesGames
from jenga_viz.agent.train import Trainer, make_config
from jenga_viz.cli import main
from jenga_viz.tower import Tower

pytestmark = pytest.mark.timeout(300)


def _metrics(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --- each mode learns ------------------------------------------------------------------------

def test_solo_learns_the_five_level_optimum(tmp_path):
    cfg = make_config("tuned", levels=5, seed=0, total_steps=200_000, stop_at_optimum=True,
                      out=str(tmp_path / "s.safetensors"))
    summary = Trainer(cfg).run()
    assert summary["reached_optimum"] and summary["validation"]["score"] == summary["optimum"] == 20
    # The checkpoint plays the same 20 moves.
    agent = Agent.load(tmp_path / "s.safetensors", levels=5)
    t, moves = Tower.initial(5), 0
    while t.has_safe_move():
        t = t.play(agent.best_move(t))
        assert not t.collapsed
        moves += 1
    assert moves == 20


def test_versus_learns_to_beat_the_random_player_at_six_levels(tmp_path):
    cfg = make_config("tuned", "versus", levels=6, seed=0, total_steps=16_000, eval_every=16_000,
                      learning_starts=1_600, eps_decay_steps=8_000, num_envs=32, batch_size=128, val_per_height=10,
                      out=str(tmp_path / "v.safetensors"))
    Trainer(cfg).run()
    trained = evaluate_versus(6, "random", games=100, agent=Agent.load(tmp_path / "v.safetensors"), seed=1)
    torch.manual_seed(0)
    untrained = evaluate_versus(6, "random", games=100, agent=Agent(QNetwork(cfg.net_config()), {"kind": "versus"}),
                                seed=1)
    assert trained["wins"] >= 90, trained
    assert untrained["wins"] < 60, untrained   # so the 90 is learnt, not the random player's weakness


# --- --steps counts moves in both modes --------------------------------------------------------

@pytest.mark.parametrize("mode", ["solo", "versus"])
def test_steps_are_environment_moves_in_both_modes(tmp_path, capsys, mode):
    out = tmp_path / f"{mode}.safetensors"
    assert main(["train", "--mode", mode, "--levels", "7", "--steps", "3000", "--out", str(out),
                 "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    meta = read_metadata(out)
    assert meta["kind"] == mode and meta["step"] == summary["steps"] == 3000
    # Every game finished is one row of charts/episodic_length, and took at least one move.
    lengths = [r for r in _metrics(out.with_suffix(".csv")) if r["name"] == "charts/episodic_length"]
    assert meta["games"] == summary["games"] == len(lengths)
    assert 0 < meta["games"] <= 3000
    assert meta["heights"] == ([7] if mode == "solo" else [6, 7])


# --- the same flags in both modes -----------------------------------------------------------------

@pytest.mark.parametrize("mode", ["solo", "versus"])
def test_preset_eval_every_and_threads_are_honoured(tmp_path, capsys, mode):
    saved = torch.get_num_threads()
    torch.set_num_threads(2)
    out = tmp_path / "c.safetensors"
    try:
        assert main(["train", "--mode", mode, "--levels", "6", "--steps", "1024", "--eval-every", "256",
                     "--preset", "seed", "--threads", "1", "--out", str(out), "--no-progress", "--json"]) == 0
        assert torch.get_num_threads() == 2, "the trainer did not restore torch's thread count"
    finally:
        torch.set_num_threads(saved)
    options = read_metadata(out)["options"]
    assert (options["optimizer"], options["n_step"], options["double"], options["huber"]) == ("rmsprop", 1, False,
                                                                                              False)
    evals = [int(r["step"]) for r in _metrics(out.with_suffix(".csv")) if r["name"].startswith("eval/")]
    assert sorted(set(evals)) == [256, 512, 768, 1024]


@pytest.mark.parametrize("mode", ["solo", "versus"])
def test_a_checkpoint_that_cannot_be_written_is_a_warning_in_both_modes(tmp_path, mode):
    out = tmp_path / "blocked.safetensors"
    out.mkdir()   # a folder where the file should go: every write fails (root ignores chmod)
    # (the command refuses such an --out up front; the trainer meets it when a folder turns bad later)
    cfg = make_config("tuned", mode, levels=6, total_steps=512, eval_every=256, out=str(out),
                      metrics=str(tmp_path / "m.csv"))
    summary = Trainer(cfg, progress=False).run()
    assert summary["steps"] == 512
    assert any("could not be written" in w and "training goes on" in w for w in summary["warnings"])


@pytest.mark.parametrize("argv, says", [
    (["--out", "{tmp}"], "is a folder: name a file in it"),
    (["--out", "{tmp}/agent.csv"], "would be written over the checkpoint"),
    (["--out", "{tmp}/a.safetensors", "--metrics", "{tmp}/a.safetensors"], "would be written over the checkpoint"),
    (["--out", "{tmp}/a.safetensors", "--metrics", "{tmp}"], "--metrics"),
    (["--out", "/proc/no-such-folder/a.safetensors"], "cannot make its folder"),
])
def test_train_refuses_outputs_it_could_not_write_before_training(tmp_path, capsys, argv, says):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    before = sorted(tmp_path.iterdir())
    assert main(["train", "--levels", "5", "--steps", "64", "--no-progress", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err, err
    assert sorted(tmp_path.iterdir()) == before  # nothing written


def test_the_checkpoint_folder_setting_is_honoured_for_both_kinds(tmp_path, monkeypatch):
    for name in ("dqn-levels-05.safetensors", "versus.safetensors"):
        shutil.copy(default_checkpoint(5).parent / name, tmp_path / name)
    monkeypatch.setenv("JENGA_VIZ_CHECKPOINTS", str(tmp_path))
    assert default_checkpoint(5) == tmp_path / "dqn-levels-05.safetensors"
    assert default_checkpoint(kind="versus") == tmp_path / "versus.safetensors"
    assert Agent.load(kind="versus").path == tmp_path / "versus.safetensors"
    (tmp_path / "versus.safetensors").unlink()
    with pytest.raises(ValueError, match="does not exist"):
        Agent.load(kind="versus")


# --- resume and init -------------------------------------------------------------------------------

def test_resume_continues_the_network_target_optimizer_and_counts(tmp_path):
    out = tmp_path / "r.safetensors"
    kw = dict(levels=6, seed=0, eval_every=640, learning_starts=640, num_envs=32, batch_size=64,
              val_per_height=4, target_update=7, out=str(out))
    first = Trainer(make_config("tuned", "versus", total_steps=1280, **kw))
    first.run()
    saved = read_checkpoint(out, kind="versus")
    assert saved.target is not None and saved.optimizer is not None and saved.metadata["updates"] == first.updates
    second = Trainer(make_config("tuned", "versus", total_steps=1920, **kw), resume=out)
    assert (second.step, second.games_played, second.updates) == (1280, first.games_played, first.updates)
    for k, v in second.target.state_dict().items():
        assert torch.equal(v, saved.target[k])       # the target network, not a copy of the online one
    state = second.opt.state_dict()["state"]
    assert state and all(float(s["step"]) == first.updates for s in state.values())
    second.run()
    after = read_metadata(out)
    assert after["step"] == 1920 and after["games"] > first.games_played
    assert after["epsilon"] == pytest.approx(make_config("tuned", "versus", **kw).epsilon(1920))


def test_init_starts_from_the_weights_with_the_counts_at_zero(tmp_path):
    src = tmp_path / "src.safetensors"
    Trainer(make_config("tuned", levels=5, total_steps=2560, eval_every=2560, out=str(src))).run()
    cfg = make_config("tuned", levels=5, total_steps=64, eval_every=64, out=str(tmp_path / "i.safetensors"))
    trainer = Trainer(cfg, init=src)
    assert trainer.step == trainer.games_played == trainer.updates == 0
    assert trainer.metadata()["init"] == {"checkpoint": "src.safetensors", "trained_on": "rules", "step": 2560,
                                          "init": "none"}
    for k, v in Agent.load(src).net.state_dict().items():
        assert torch.equal(trainer.net.state_dict()[k], v)
    with pytest.raises(ValueError, match="another architecture"):
        Trainer(make_config("tuned", levels=5, heu=False), init=src)
    with pytest.raises(ValueError, match="is a solo checkpoint, not a versus one"):
        Trainer(make_config("tuned", "versus", levels=5), init=src)


def test_the_games_are_pluggable(tmp_path):
    """A trainer plays whatever Games it is given (here: 4-level towers with exploring starts)."""
    cfg = make_config("tuned", levels=4, total_steps=256, eval_every=256, num_envs=8)
    games = RulesGames(8, [4], cfg.h_max, p_random_start=1.0, seed=5)
    fresh = Tower.initial(4)
    assert any(games.towers.tower(i) != fresh for i in range(8))   # not all fresh: these games are played
    before = [games.towers.tower(i) for i in range(8)]
    summary = Trainer(cfg, games=games).run()
    assert summary["steps"] == 256 and summary["games"] > 0
    # These very games were played: their towers moved on (256 moves over 8 towers).
    assert sum(games.towers.tower(i) != t for i, t in enumerate(before)) >= 4
