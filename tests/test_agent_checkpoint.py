"""Checkpoints: one format for both kinds; round trip, refusals (mismatched, truncated, tampered,
forged with a recomputed digest, pickle), --resume, the shipped agents."""

from __future__ import annotations

import json
import os
import pickle
import struct
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from jenga_viz.agent.api import SHIPPED_LEVELS, Agent, default_checkpoint
from jenga_viz.agent.checkpoint import (
    MAX_CHECKPOINT_BYTES,
    CheckpointError,
    digest,
    load_checkpoint,
    read_checkpoint,
    read_metadata,
    save_checkpoint,
)
from jenga_viz.agent.network import NetConfig, QNetwork
from jenga_viz.cli import main
from jenga_viz.solver import max_moves
from jenga_viz.tower import Tower


def _save(path: Path, levels: int = 4, **kw) -> tuple[QNetwork, Path]:
    torch.manual_seed(1)
    net = QNetwork(NetConfig.for_levels(levels, **kw))
    return net, save_checkpoint(path, net, {"step": 123, "games": 7, "epsilon": 0.25, "validation_score": 11,
                                            "options": {"double": True}})


def _save_versus(path: Path, levels: int = 7) -> tuple[QNetwork, Path]:
    torch.manual_seed(2)
    net = QNetwork(NetConfig.for_versus(levels))
    target = QNetwork(net.cfg)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    loss = net.q_patterns(np.zeros((1, net.cfg.h_max), np.uint8), np.ones((1, 3 * net.cfg.h_max), bool)).sum()
    loss.backward()
    opt.step()  # so the optimizer has state to save
    return net, save_checkpoint(path, net, {"step": 64, "games": 3, "validation_score": 0.5}, kind="versus",
                                target=target, optimizer=opt)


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


def _forge(path: Path, change) -> None:
    """Rewrite ``path``'s tensors with ``change(tensors)`` and recompute its digest, as anyone can."""
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    meta = json.loads(json.loads(data[8:8 + n])["__metadata__"]["jenga_viz"])
    tensors = dict(st_load(data))
    change(tensors)
    meta["sha256"] = digest(tensors)
    path.write_bytes(st_save(tensors, metadata={"jenga_viz": json.dumps(meta)}))

def test_round_trip(tmp_path):
    net, path = _save(tmp_path / "a.safetensors")
    loaded, meta = load_checkpoint(path)
    pats = np.zeros((2, net.cfg.h_max), dtype=np.uint8)
    pats[:, :4] = 7
    pats[1, 1] = 0b101
    assert torch.allclose(loaded.q_patterns(pats), net.q_patterns(pats))
    for key in ("format_version", "kind", "levels", "heights", "h_max", "encodings", "options", "step", "games",
                "epsilon", "validation_score"):
        assert key in meta
    assert meta["kind"] == "solo" and meta["levels"] == 4 and meta["step"] == 123
    assert meta["encodings"] == {"dir": True, "heu": True, "takeable": False, "counts": False}
    assert read_metadata(path)["validation_score"] == 11
    assert Agent.load(path).metadata["games"] == 7
    # written atomically: no temporary file left behind
    assert [p.name for p in tmp_path.iterdir()] == ["a.safetensors"]


def test_versus_round_trip_keeps_the_training_state(tmp_path):
    net, path = _save_versus(tmp_path / "v.safetensors")
    ck = read_checkpoint(path, kind="versus")
    t = Tower.initial(7)
    agent = Agent(ck.net, ck.metadata)
    assert agent.kind == "versus" and agent.q_values(t) == pytest.approx(Agent(net, {"kind": "versus"}).q_values(t))
    assert ck.target is not None and set(ck.target) == set(net.state_dict())
    assert ck.optimizer is not None and ck.optimizer["class"] == "Adam" and ck.optimizer["state"]
    # The kind is checked: a versus file is no solo agent and the other way round.
    with pytest.raises(CheckpointError, match="is a versus checkpoint, not a solo one"):
        Agent.load(path, kind="solo")
    _, solo = _save(tmp_path / "s.safetensors")
    with pytest.raises(CheckpointError, match="is a solo checkpoint, not a versus one"):
        Agent.load(solo, kind="versus")
    # A versus agent covers every height up to its own, not above.
    assert Agent.load(path, levels=5).levels == 7
    with pytest.raises(CheckpointError, match="up to 7 starting levels, not 9"):
        Agent.load(path, levels=9)


@pytest.mark.parametrize("kind", ["solo", "versus"])
def test_a_nan_weight_is_refused_even_with_its_digest_recomputed(tmp_path, kind):
    _, path = (_save if kind == "solo" else _save_versus)(tmp_path / "a.safetensors")
    _forge(path, lambda t: t["net.embed.0.weight"].view(-1).__setitem__(0, float("nan")))
    with pytest.raises(CheckpointError, match="non-finite weights .*net.embed.0.weight") as info:
        Agent.load(path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("kind", ["solo", "versus"])
def test_wrong_shapes_are_refused_even_with_the_digest_recomputed(tmp_path, kind):
    _, path = (_save if kind == "solo" else _save_versus)(tmp_path / "a.safetensors")
    _forge(path, lambda t: t.update({"net.embed.0.weight": torch.zeros(3, 5)}))
    with pytest.raises(CheckpointError, match="does not fit the network .*net.embed.0.weight is \\(3, 5\\)"):
        Agent.load(path)
    _, path = (_save if kind == "solo" else _save_versus)(tmp_path / "b.safetensors")
    _forge(path, lambda t: t.update({"net.extra": torch.zeros(2)}))
    with pytest.raises(CheckpointError, match="unexpected net.extra"):
        Agent.load(path)


@pytest.mark.parametrize("kind", ["solo", "versus"])
def test_a_file_over_the_size_cap_is_refused_before_it_is_read(tmp_path, kind):
    _, path = (_save if kind == "solo" else _save_versus)(tmp_path / "a.safetensors")
    big = MAX_CHECKPOINT_BYTES // 4 + 1   # float32s: just over the cap
    _forge(path, lambda t: t.update({"net.padding": torch.zeros(big)}))
    assert path.stat().st_size > MAX_CHECKPOINT_BYTES
    with pytest.raises(CheckpointError, match="over the 64 MB"):
        Agent.load(path)


@pytest.mark.parametrize("kind", ["solo", "versus"])
def test_the_cli_refuses_a_forged_checkpoint_in_one_line_exit_2(tmp_path, capsys, kind):
    _, path = (_save if kind == "solo" else _save_versus)(tmp_path / "a.safetensors")
    _forge(path, lambda t: t["net.embed.0.weight"].view(-1).__setitem__(3, float("inf")))
    argv = (["eval", "--levels", "4", "--checkpoint", str(path), "--json"] if kind == "solo" else
            ["eval", "--mode", "versus", "--levels", "6", "--games", "2", "--checkpoint", str(path), "--json"])
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "non-finite weights" in err and "Traceback" not in err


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
    assert main(args + ["--steps", "2304"]) == 0   # learning starts after 2,000 moves
    first = read_metadata(out)
    assert first["step"] == 2304 and first["updates"] > 0
    assert main(args + ["--steps", "4608", "--resume"]) == 0   # the replay buffer refills first
    second = read_metadata(out)
    assert second["step"] == 4608
    assert second["games"] > first["games"] and second["updates"] > first["updates"]
    from jenga_viz.agent.train import make_config

    cfg = make_config("tuned", levels=3)
    assert second["epsilon"] == pytest.approx(cfg.epsilon(second["step"]))
    assert second["epsilon"] <= first["epsilon"]
    # a resume with another architecture is refused
    assert main(args + ["--steps", "2048", "--resume", "--no-heu"]) == 2
    err = capsys.readouterr().err
    assert "another architecture" in err and "heu: True vs False" in err and len(err.strip().splitlines()) == 1
    # ... and one for another height says so (it used to print both architectures whole)
    other = [a if a != "3" else "4" for a in args]
    assert main(other + ["--steps", "2048", "--resume"]) == 2
    assert "was trained for 3 levels, not 4: pass --levels 3" in capsys.readouterr().err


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


@pytest.mark.parametrize("levels", list(SHIPPED_LEVELS))
def test_shipped_checkpoint_plays_the_optimum_from_random_positions(levels):
    """Its shipping check (500 random positions, recorded in it) passed the bar, and on 25 other
    positions (seed 11, none of them its training or check positions) it plays the solver's optimum."""
    from jenga_viz.agent.evaluate import evaluate_random_starts

    agent = Agent.load(default_checkpoint(levels), levels=levels)
    shipped = agent.metadata["random_starts"]
    assert shipped["positions"] == 500 and shipped["optimal_share"] >= 0.99 and shipped["mean_shortfall"] <= 0.02
    again = evaluate_random_starts(agent, levels, positions=25, seed=11)
    assert again["optimal_share"] == 1.0, (again["optimal_share"], again["worst_shortfall"])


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


def test_eval_checked_on_pybullet_gives_the_same_keys_and_plays_the_optimum(capsys):
    assert main(["eval", "--physics", "pybullet", "--levels", "4", "--episodes", "1", "--checked", "--json"]) == 0
    out = capsys.readouterr()
    res = json.loads(out.out)
    assert "[4 levels] game 1/1 (seed 0): 14 moves, stood;" in out.err  # the per-game progress line
    assert set(res) >= {"levels", "episodes", "mean_moves", "max_moves", "min_moves", "optimum", "collapse_rate",
                        "optimal_move_rate"}
    assert res["checked"] is True and res["extract"] == "teleport" and res["seeds"] == [0]
    assert res["mean_moves"] == res["optimum"] == 14 and res["collapse_rate"] == 0.0
    assert 0.0 <= res["max_displacement_mm"] < 2.0


def test_eval_careful_push_on_pybullet_counts_abandoned_pushes(capsys):
    assert main(["eval", "--physics", "pybullet", "--levels", "3", "--episodes", "1", "--extract", "push",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["extract"] == "push" and res["careful"] is True and res["checked"] is False
    # Seed 0 is deterministic: two careful pushes stop at tight blocks, the agent tries its next
    # choices, and the game ends standing after 5 moves with every block within 2 mm.
    assert res["abandoned"] == 2.0 and res["moves_all"] == [5] and res["collapse_rate"] == 0.0
    assert res["max_displacement_mm"] < 2.0


def test_eval_tap_on_pybullet_plays_the_optimum_and_refuses_careful(capsys):
    assert main(["eval", "--physics", "pybullet", "--levels", "5", "--episodes", "2", "--extract", "tap",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["extract"] == "tap" and res["careful"] is False and res["seeds"] == [0, 1]
    # Taps get out the blocks a push would stop at: both games go to the optimum.
    assert res["moves_all"] == [20, 20] == [res["optimum"]] * 2 and res["collapse_rate"] == 0.0
    assert res["abandoned"] == 0.0 and res["max_displacement_mm"] < 3.0
    for extract in ("tap", "teleport", "feel"):
        assert main(["eval", "--physics", "pybullet", "--levels", "5", "--extract", extract, "--careful"]) == 2
        assert "--careful is for --extract push" in capsys.readouterr().err


def test_eval_feel_taps_the_blocks_a_careful_push_stops_at(capsys):
    """5 levels, seed 0: careful pushes alone are stuck after 11 moves (29 stopped). Felt, each
    block that stops is tapped out: the game goes to the optimum, and the line says how many."""
    assert main(["eval", "--physics", "pybullet", "--levels", "5", "--extract", "feel", "--json"]) == 0
    out = capsys.readouterr()
    res = json.loads(out.out)
    assert res["extract"] == "feel" and res["careful"] is False and res["stuck_rate"] == 0.0
    assert res["moves_all"] == [20] == [res["optimum"]] and res["abandoned"] == 0.0
    assert res["tapped"] >= 1 and f"{int(res['tapped'])} felt tight and tapped" in out.err
    assert res["max_displacement_mm"] < 4.0


@pytest.mark.slow  # ~60 s: 98 taps on a tower that grows to 50 levels
def test_an_18_level_tap_game_goes_to_the_optimum(capsys):
    """Slow pushes stop (careful) or drag the tower at the tight blocks: 31 moves checked,
    17 plain. Taps get them out: seed 0 plays the rules optimum to the end."""
    assert main(["eval", "--physics", "pybullet", "--levels", "18", "--extract", "tap", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["moves_all"] == [98] and res["collapse_rate"] == 0.0 and res["optimal_move_rate"] == 1.0


@pytest.mark.slow  # 35 s: a 6-level careful-push game played out, previews of every move at its end
def test_a_stuck_checked_agent_tries_tight_blocks_rather_than_topple_the_tower(capsys):
    """6 levels, seed 0, careful pushes: after 11 moves (today's 6-level agent; the one shipped
    before 20 Dec got stuck after 10) every push the preview tries would stop at a tight block
    or topple. The agent used to play its first choice anyway: four tight blocks nudged, then a
    push the preview said topples, and the tower fell. Now it tries only pushes that would stop;
    when only toppling ones are left it is stuck."""
    assert main(["eval", "--physics", "pybullet", "--levels", "6", "--episodes", "1", "--extract", "push",
                 "--checked", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["moves_all"] == [11] and res["stuck_rate"] == 1.0 and res["collapse_rate"] == 0.0
    assert res["abandoned"] == 13.0 and res["max_displacement_mm"] < 2.0  # the tight blocks it tried


def test_a_stuck_choice_names_the_best_push_that_only_stops():
    from jenga_viz.agent.api import Agent, default_checkpoint
    from jenga_viz.agent.checked import TowerPreviews, checked_move, fails
    from jenga_viz.physics import PhysicsTower

    agent = Agent.load(default_checkpoint(4), levels=4)
    with PhysicsTower.from_tower(Tower.initial(4), seed=0) as pt:
        game = TowerPreviews(pt, mode="push", careful=True)
        for _ in range(7):  # seed 0: 7 checked moves, then stuck (as eval plays it)
            choice = checked_move(agent, game)
            assert not choice.stuck
            pt.extract(choice.move, mode="push", careful=True)
        choice = checked_move(agent, game)
        previews = choice.previews
    assert choice.stuck and set(previews) == set(pt.tower.legal_moves())
    assert all(fails(p) for p in previews.values())
    stops = [m for m, p in previews.items() if p.abandoned and not p.collapsed]
    ranked = [m for m, _ in sorted(agent.q_values(pt.tower).items(), key=lambda kv: -kv[1])]
    assert choice.move == min(stops, key=ranked.index) and not choice.exhausted
    assert choice.status().endswith(f"the agent tried {choice.move}, which would only stop.")
    assert f"{len(previews) - sum(p.collapsed for p in previews.values())} careful pushes would stop" in choice.status()


def test_eval_checked_needs_pybullet(capsys):
    assert main(["eval", "--levels", "4", "--checked"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--physics pybullet" in err


@pytest.mark.parametrize("levels", [10, 18])
def test_shipped_pybullet_agents_were_trained_and_validated_on_pybullet(levels):
    """checkpoints/dqn-pybullet-levels-NN: trained on pybullet from scratch (its held-out pybullet games at the
    optimum) or fine-tuned from the rules agent (no worse there than the rules agent), judged on pybullet on
    seeds neither training nor validation used; optimal on the rules from the fresh tower and from >= 99 % of
    500 random positions."""
    path = default_checkpoint(levels, physics="pybullet")
    assert path.is_file(), f"the shipped pybullet agent for {levels} levels is missing: {path}"
    assert path.stat().st_size < 5 * 1024 * 1024
    agent = Agent.load(path, levels=levels)
    md = agent.metadata
    assert md["trained_on"] == "pybullet" and md["validated_on"] == "pybullet"
    held_out = set().union(*(e["seeds"] for e in md["held_out_evaluation"]))
    assert not held_out & set(md["validation_seeds"]) and max(held_out) < 1_000_000  # training seeds are >= 1e6
    if md.get("init") == "none":
        assert "fine_tuned_from" not in md
        (pybullet,) = md["held_out_evaluation"]
        assert pybullet["physics"] == "pybullet" and pybullet["mean_moves"] == pybullet["optimum"]
    else:
        assert md["fine_tuned_from"] == f"dqn-levels-{levels:02d}.safetensors"
        pybullet, rules = md["held_out_evaluation"]
        assert pybullet["mean_moves"] >= rules["mean_moves"]
    assert md["random_starts"]["optimal_share"] >= 0.99 and md["random_starts"]["positions"] == 500
    tower, moves = Tower.initial(levels), 0
    while tower.has_safe_move():
        tower = tower.play(agent.best_move(tower))
        assert not tower.collapsed
        moves += 1
    assert moves == max_moves(Tower.initial(levels))
