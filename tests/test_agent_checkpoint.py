"""Checkpoints: round trip, refusals (mismatched, truncated, tampered, pickle), --resume, shipped agents."""

from __future__ import annotations

import json
import os
import pickle
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from jenga_viz.agent.api import SHIPPED_LEVELS, Agent, default_checkpoint
from jenga_viz.agent.checkpoint import CheckpointError, load_checkpoint, read_metadata, save_checkpoint
from jenga_viz.agent.network import NetConfig, QNetwork
from jenga_viz.cli import main
from jenga_viz.solver import max_moves
from jenga_viz.tower import Tower


def _save(path: Path, levels: int = 4, **kw) -> tuple[QNetwork, Path]:
    torch.manual_seed(1)
    net = QNetwork(NetConfig.for_levels(levels, **kw))
    return net, save_checkpoint(path, net, {"step": 123, "episode": 7, "epsilon": 0.25, "validation_score": 11,
                                            "options": {"double": True}})


def _rewrite_metadata(path: Path, change) -> None:
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    meta = json.loads(header["__metadata__"]["jenga_viz"])
    change(meta)
    header["__metadata__"]["jenga_viz"] = json.dumps(meta)
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + data[8 + n:])


def test_round_trip(tmp_path):
    net, path = _save(tmp_path / "a.safetensors")
    loaded, meta = load_checkpoint(path)
    pats = np.zeros((2, net.cfg.h_max), dtype=np.uint8)
    pats[:, :4] = 7
    pats[1, 1] = 0b101
    assert torch.allclose(loaded.q_patterns(pats), net.q_patterns(pats))
    for key in ("format_version", "levels", "h_max", "encodings", "options", "step", "episode", "epsilon",
                "validation_score"):
        assert key in meta
    assert meta["levels"] == 4 and meta["step"] == 123 and meta["encodings"] == {"dir": True, "heu": True}
    assert read_metadata(path)["validation_score"] == 11
    assert Agent.load(path).metadata["episode"] == 7
    # written atomically: no temporary file left behind
    assert [p.name for p in tmp_path.iterdir()] == ["a.safetensors"]


def test_refuses_another_height(tmp_path):
    _, path = _save(tmp_path / "a.safetensors", levels=4)
    with pytest.raises(CheckpointError, match="trained for 4 levels, not 5"):
        load_checkpoint(path, levels=5)


def test_refuses_another_architecture(tmp_path):
    _, path = _save(tmp_path / "a.safetensors", heu=True)
    _rewrite_metadata(path, lambda m: m["network"].update(heu=False))  # weights still have the Heu layer
    with pytest.raises(CheckpointError, match="does not fit the network"):
        load_checkpoint(path)
    _, path = _save(tmp_path / "b.safetensors", levels=4)
    _rewrite_metadata(path, lambda m: (m["network"].update(levels=6, h_max=16), m.update(levels=6, h_max=16)))
    with pytest.raises(CheckpointError, match="does not fit"):
        load_checkpoint(path)


def test_refuses_truncated(tmp_path):
    _, path = _save(tmp_path / "a.safetensors")
    data = path.read_bytes()
    for cut in (0, 5, 100, len(data) - 1):
        path.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match="truncated"):
            load_checkpoint(path)


def test_refuses_tampered_weights(tmp_path):
    _, path = _save(tmp_path / "a.safetensors")
    data = bytearray(path.read_bytes())
    data[-3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="altered"):
        load_checkpoint(path)


def test_refuses_other_format_version_and_foreign_files(tmp_path):
    _, path = _save(tmp_path / "a.safetensors")
    _rewrite_metadata(path, lambda m: m.update(format_version=99))
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(path)
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(other))
    with pytest.raises(CheckpointError, match="no jenga-viz metadata"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.safetensors")


class _Payload:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickle_payload_is_refused_and_never_executed(tmp_path):
    marker = tmp_path / "pwned"
    for name, writer in (("p.safetensors", lambda f: pickle.dump(_Payload(str(marker)), f)),
                         ("t.safetensors", lambda f: torch.save({"x": _Payload(str(marker))}, f))):
        path = tmp_path / name
        with open(path, "wb") as f:
            writer(f)
        with pytest.raises(CheckpointError):
            Agent.load(path)
        assert not marker.exists()


def test_resume_continues_step_count_and_epsilon(tmp_path, capsys):
    out = tmp_path / "r.safetensors"
    args = ["train", "--levels", "3", "--out", str(out), "--eval-every", "256", "--no-progress", "--json"]
    assert main(args + ["--steps", "512"]) == 0
    first = read_metadata(out)
    assert first["step"] >= 512
    assert main(args + ["--steps", "1024", "--resume"]) == 0
    second = read_metadata(out)
    assert second["step"] >= 1024 and second["step"] > first["step"]
    assert second["episode"] > first["episode"]
    from jenga_viz.agent.dqn import make_config

    cfg = make_config("tuned", levels=3)
    assert second["epsilon"] == pytest.approx(cfg.epsilon(second["step"]))
    assert second["epsilon"] <= first["epsilon"]
    # a resume with another architecture is refused
    assert main(args + ["--steps", "2048", "--resume", "--no-heu"]) == 2
    assert "architecture" in capsys.readouterr().err


def test_train_refuses_resume_without_checkpoint(tmp_path, capsys):
    assert main(["train", "--levels", "3", "--out", str(tmp_path / "none.safetensors"), "--resume"]) == 2
    assert "no checkpoint" in capsys.readouterr().err


# --- the shipped agents ------------------------------------------------------------------------

@pytest.mark.parametrize("levels", list(SHIPPED_LEVELS))
def test_shipped_checkpoint_plays_the_optimum(levels):
    path = default_checkpoint(levels)
    assert path.exists(), f"shipped checkpoint {path} is missing"
    assert path.stat().st_size < 5 * 1024 * 1024
    agent = Agent.load(path, levels=levels)
    tower = Tower.initial(levels)
    optimum = max_moves(tower)
    moves = 0
    while tower.has_safe_move():
        move = agent.best_move(tower)
        assert tower.is_legal(move)
        tower = tower.play(move)
        assert not tower.collapsed, f"the {levels}-level agent toppled the tower after {moves} moves"
        moves += 1
    assert moves == optimum


def test_eval_command_json(capsys):
    assert main(["eval", "--levels", "5", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res) >= {"levels", "episodes", "mean_moves", "max_moves", "min_moves", "optimum", "collapse_rate",
                        "optimal_move_rate"}
    assert res["optimum"] == max_moves(Tower.initial(5))
    assert res["mean_moves"] == res["max_moves"] == res["optimum"]
    assert res["optimal_move_rate"] == 1.0 and res["collapse_rate"] == 0.0


def test_eval_refuses_a_checkpoint_for_another_height(tmp_path, capsys):
    _, path = _save(tmp_path / "a.safetensors", levels=4)
    assert main(["eval", "--levels", "5", "--checkpoint", str(path), "--json"]) == 2
    assert "trained for 4 levels" in capsys.readouterr().err
