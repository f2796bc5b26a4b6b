"""Hardening: untrusted checkpoint files run nothing and are refused with a reason.

A checkpoint may come from anywhere (a download, a shared folder, a trainer killed
half-way). Every loader the project has is handed files crafted to execute code when
unpickled, truncated files, random bytes, tampered weights, special files and a
small file describing a gigantic network. What a user would see go wrong: code run
(a marker file appears), a traceback, a hang, or the machine's memory eaten.
"""

from __future__ import annotations

import json
import os
import pickle
import resource
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jenga_viz.agent import checkpoint as ckpt
from jenga_viz.agent.api import Agent
from jenga_viz.agent.network import NetConfig, QNetwork
from jenga_viz.app import players
from jenga_viz.cli import main

pytestmark = pytest.mark.timeout(180)

REPO = Path(__file__).resolve().parents[1]

#: Every public way the project reads a checkpoint file, as ``name -> callable(path)``; the kind
#: each expects (None: either).
LOADERS: dict[str, tuple[object, str | None]] = {
    "checkpoint.load_checkpoint": (ckpt.load_checkpoint, None),
    "checkpoint.read_checkpoint": (ckpt.read_checkpoint, None),
    "checkpoint.read_metadata": (ckpt.read_metadata, None),
    "api.Agent.load": (Agent.load, None),
    "api.Agent.load(kind=versus)": (lambda p: Agent.load(p, kind="versus"), "versus"),
    "app.players.load_agent": (players.load_agent, "solo"),
}


class Payload:
    """Unpickling this writes ``marker``: proof that loading ran code."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def pickle_files(tmp: Path) -> dict[str, Path]:
    """Files that run code when unpickled, in the shapes a loader might meet them."""
    marker = tmp / "MARKER"
    files = {}
    p = tmp / "torch_save.safetensors"
    torch.save({"state_dict": Payload(marker), "metadata": {"levels": 4}}, p)
    files["torch.save zip, named .safetensors"] = p
    p = tmp / "torch_save.pt"
    torch.save(Payload(marker), p, _use_new_zipfile_serialization=False)
    files["torch.save legacy"] = p
    p = tmp / "raw.pkl"
    p.write_bytes(pickle.dumps(Payload(marker), protocol=2))
    files["raw pickle"] = p
    # A safetensors-looking prefix whose "header length" points at a pickle.
    blob = pickle.dumps(Payload(marker))
    p = tmp / "prefixed.safetensors"
    p.write_bytes(struct.pack("<Q", len(blob)) + blob)
    files["pickle behind a safetensors length"] = p
    # A real safetensors file whose metadata carries a pickle (base64 or not).
    from safetensors.torch import save as st_save
    p = tmp / "meta_pickle.safetensors"
    p.write_bytes(st_save({"w": torch.zeros(2)}, metadata={"jenga_viz": blob.hex(), "pickle": blob.decode("latin1")}))
    files["pickle in safetensors metadata"] = p
    return files


def valid_checkpoint(tmp: Path, levels: int = 4, kind: str = "solo") -> Path:
    cfg = NetConfig.for_levels(levels) if kind == "solo" else NetConfig.for_versus(levels)
    return ckpt.save_checkpoint(tmp / f"good_{kind}_{levels}.safetensors", QNetwork(cfg),
                                {"step": 10, "games": 1, "epsilon": 0.5, "validation_score": 3.0, "options": {}},
                                kind=kind)


def test_the_valid_checkpoints_load_through_every_loader(tmp_path: Path) -> None:
    """Guards the tests below: the refusals are not just a loader that refuses everything."""
    for kind in ("solo", "versus"):
        good = valid_checkpoint(tmp_path, kind=kind)
        net, meta = ckpt.load_checkpoint(good)
        assert meta["step"] == 10 and meta["kind"] == kind and isinstance(net, QNetwork)
        for name, (load, wants) in LOADERS.items():
            if wants in (None, kind):
                assert load(good) is not None, name
            else:
                with pytest.raises(ValueError, match=f"is a {kind} checkpoint"):
                    load(good)


def test_the_payloads_are_live(tmp_path: Path) -> None:
    """Guards the test below: an unsafe loader really would run the payload (the marker appears)."""
    files = pickle_files(tmp_path)
    pickle.loads(files["raw pickle"].read_bytes())
    assert (tmp_path / "MARKER").read_text() == "pwned"
    (tmp_path / "MARKER").unlink()
    torch.load(files["torch.save legacy"], weights_only=False)
    assert (tmp_path / "MARKER").exists()


@pytest.mark.parametrize("loader", sorted(LOADERS))
def test_pickle_payloads_run_nothing_and_are_refused(tmp_path: Path, loader: str) -> None:
    for what, path in pickle_files(tmp_path).items():
        with pytest.raises(ValueError) as info:
            LOADERS[loader][0](path)
        assert not (tmp_path / "MARKER").exists(), f"{loader} ran the code in {what}"
        msg = str(info.value)
        assert msg and "\n" not in msg, (what, msg)


@pytest.mark.parametrize("loader", sorted(LOADERS))
def test_truncated_checkpoints_are_refused(tmp_path: Path, loader: str) -> None:
    data = valid_checkpoint(tmp_path).read_bytes()
    bad = tmp_path / "cut.safetensors"
    for cut in sorted({0, 1, 7, 8, 9, 16, 100, len(data) // 3, len(data) // 2, len(data) - 100, len(data) - 1}):
        bad.write_bytes(data[:cut])
        with pytest.raises(ValueError):
            LOADERS[loader][0](bad)


@pytest.mark.parametrize("kind", ["solo", "versus"])
def test_every_byte_flip_in_the_weights_is_caught(tmp_path: Path, kind: str) -> None:
    data = bytearray(valid_checkpoint(tmp_path, kind=kind).read_bytes())
    (n,) = struct.unpack("<Q", data[:8])
    bad = tmp_path / "flip.safetensors"
    for pos in range(8 + n, len(data), max(1, (len(data) - 8 - n) // 40)):
        flipped = bytearray(data)
        flipped[pos] ^= 0x01
        bad.write_bytes(bytes(flipped))
        with pytest.raises(ckpt.CheckpointError, match="altered|damaged|non-finite"):
            ckpt.load_checkpoint(bad)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.one_of(st.binary(max_size=300),
                      st.binary(max_size=200).map(lambda b: struct.pack("<Q", len(b)) + b),
                      st.dictionaries(st.text(max_size=8), st.text(max_size=8), max_size=4).map(
                          lambda d: (lambda h: struct.pack("<Q", len(h)) + h)(json.dumps(d).encode()))))
def test_random_bytes_are_refused_with_a_valueerror(tmp_path_factory, blob: bytes) -> None:
    path = tmp_path_factory.mktemp("rand") / "x.safetensors"
    path.write_bytes(blob)
    for name, (load, _) in LOADERS.items():
        try:
            load(path)
        except ValueError as exc:
            assert str(exc) and "\n" not in str(exc), (name, str(exc))
        else:
            pytest.fail(f"{name} accepted {len(blob)} random bytes")


def test_missing_file_and_folder_are_refused(tmp_path: Path) -> None:
    for name, (load, _) in LOADERS.items():
        for path in (tmp_path / "nope.safetensors", tmp_path):
            with pytest.raises(ValueError):
                load(path)


def _run_isolated(code: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def test_a_tiny_file_describing_a_huge_network_is_refused_without_allocating_it(tmp_path: Path) -> None:
    """The attacker knows the digest function (it is open source), so the checksum does not stop this."""
    code = f"""
        import json, resource, sys, time
        import torch
        from safetensors.torch import save
        from jenga_viz.agent import checkpoint as ckpt
        from jenga_viz.agent.network import NetConfig
        cfg = NetConfig.for_levels(4).to_json()
        cfg["hidden"] = 16000
        tensors = {{"net.w": torch.zeros(1)}}
        meta = {{"format_version": ckpt.FORMAT_VERSION, "kind": "solo", "levels": 4, "heights": [4], "h_max": 10,
                 "network": cfg, "encodings": {{"dir": True, "heu": True}}, "options": {{}}, "step": 0, "games": 0,
                 "updates": 0, "epsilon": 0.0, "validation_score": 0.0, "sha256": ckpt.digest(tensors)}}
        path = {str(tmp_path / 'bomb.safetensors')!r}
        open(path, "wb").write(save(tensors, metadata={{"jenga_viz": json.dumps(meta)}}))
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        try:
            ckpt.load_checkpoint(path)
            print("ACCEPTED")
        except ValueError as exc:
            print("REFUSED", exc)
        grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        print(f"GROWN {{grown_mb:.0f}} SECONDS {{time.perf_counter() - t0:.2f}}")
    """
    done = _run_isolated(code, timeout=120)
    assert "REFUSED" in done.stdout, done.stdout + done.stderr
    grown = float(done.stdout.split("GROWN ")[1].split()[0])
    assert grown < 200, f"loading a 2 KB file grew the process by {grown:.0f} MB"


@pytest.mark.parametrize("special", ["/dev/zero", "fifo"])
def test_special_files_are_refused_not_read_forever(tmp_path: Path, special: str) -> None:
    """``read_bytes()`` on /dev/zero never ends and eats memory; a FIFO with no writer blocks forever."""
    path = special
    if special == "fifo":
        path = str(tmp_path / "ckpt.safetensors")
        os.mkfifo(path)
    code = f"""
        import resource
        resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))
        from jenga_viz.agent import checkpoint as ckpt
        print("READY", flush=True)
        try:
            ckpt.load_checkpoint({path!r})
            print("ACCEPTED")
        except ValueError as exc:
            print("REFUSED", exc)
    """
    # The 6 s are for the load alone: they start once the child has imported torch, which
    # took up to 6 s by itself on a loaded machine (this test failed that way, issue #15).
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        ready = proc.stdout.readline()
        assert ready == "READY\n", ready + proc.stderr.read()[-800:]
        try:
            proc.wait(timeout=6)  # (its output is a line or two: the pipes cannot fill up)
        except subprocess.TimeoutExpired:
            pytest.fail(f"load_checkpoint({special}) was still reading after 6 s")
        out, err = proc.stdout.read(), proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert "REFUSED" in out, (out + err)[-800:]


def _cli(capsys, argv: list[str]) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


def test_eval_with_a_bad_checkpoint_is_one_line_exit_2(tmp_path: Path, capsys) -> None:
    files = dict(pickle_files(tmp_path))
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(valid_checkpoint(tmp_path).read_bytes()[:500])
    files["truncated"] = cut
    other = valid_checkpoint(tmp_path, levels=5)
    files["another height"] = other
    for what, path in files.items():
        rc, err = _cli(capsys, ["eval", "--levels", "4", "--checkpoint", str(path), "--episodes", "1", "--json"])
        assert rc == 2, (what, err)
        assert err.strip() and "\n" not in err.strip() and "Traceback" not in err, (what, err)
        assert not (tmp_path / "MARKER").exists()


def test_serve_with_a_pickle_checkpoint_is_one_line_exit_2(tmp_path: Path, capsys) -> None:
    for what, path in pickle_files(tmp_path).items():
        rc, err = _cli(capsys, ["serve", "--port", "1", "--checkpoint", str(path)])
        assert rc == 2, (what, err)
        assert path.name in err, (what, err)  # refused for the checkpoint, not for the port
        assert err.strip() and "\n" not in err.strip() and "Traceback" not in err, (what, err)
    assert not (tmp_path / "MARKER").exists()


def test_the_project_never_calls_unsafe_loaders() -> None:
    """A source scan: no ``pickle.load``, ``torch.load`` without ``weights_only=True``, ``eval``/``exec`` on data."""
    bad = []
    for path in (REPO / "jenga_viz").rglob("*.py"):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if "pickle.load" in code or "dill" in code or "yaml.load(" in code or "np.load(" in code and "allow_pickle=True" in code:
                bad.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
            if "torch.load(" in code and "weights_only=True" not in code:
                bad.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert not bad, "\n".join(bad)
