"""Hardening: the trainer under faults - SIGKILL mid-write, a full disk, a read-only folder.

What a user would see go wrong: after a crash the newest checkpoint does not load, or
``--resume`` starts from scratch; a full disk or a read-only folder corrupts the last
good checkpoint or ends hours of training.

The SIGKILL rounds use ``scripts/sigkill_trainer.py`` (the 50-kill figure in
docs/hardening.md comes from the same script run with ``--kills 50``).
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

pytest.importorskip("torch")
from jenga_viz.agent.checkpoint import load_checkpoint  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(400)


def _script():
    spec = importlib.util.spec_from_file_location("sigkill_trainer", REPO / "scripts" / "sigkill_trainer.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["sigkill_trainer"] = mod  # the fork server pickles the child's target by module name
    spec.loader.exec_module(mod)
    return mod


def _check(rep) -> None:
    bad = [r for r in rep.rounds if not r["loads"]]
    assert rep.load_failures == 0 and rep.lost_checkpoints == 0, bad
    assert rep.step_regressions == 0, rep.rounds
    assert rep.resumes_without_progress == 0, rep.rounds
    assert rep.final_run_exit == 0
    assert rep.kills_during_write_window >= rep.kills - 1, "the kills did not land during checkpoint writes"
    assert rep.kills_mid_write >= 1, "no kill cut a write in half: the test did not test anything"
    steps = [r["newest_step"] for r in rep.rounds if r["newest_step"] is not None]
    assert steps == sorted(steps) and rep.final_step > steps[-1], (steps, rep.final_step)


@pytest.fixture(scope="module")
def killed_three_times(tmp_path_factory):
    """Five SIGKILL rounds and a final resumed run, shared by the tests that read the outcome.

    Five, not three: about one kill in four lands just after the rename (the 50-kill run cut
    39 writes), and a loaded CI machine once saw three kills cut none."""
    return _script().run(kills=5, levels=4, every=64, mode="fork", seed=1, folder=tmp_path_factory.mktemp("kill"))


def test_sigkill_during_checkpoint_writes_never_loses_a_checkpoint(killed_three_times) -> None:
    _check(killed_three_times)


@pytest.mark.slow
def test_sigkill_ten_times_with_the_real_command(tmp_path: Path) -> None:
    rep = _script().run(kills=10, levels=4, every=64, mode="cli", seed=2, folder=tmp_path)
    _check(rep)


def test_killed_writes_leave_no_temporary_files_behind(killed_three_times) -> None:
    rep = killed_three_times
    assert rep.kills_mid_write >= 1
    assert rep.stale_tmp_files == 0


# --- full disk and read-only folder ----------------------------------------------------

@contextlib.contextmanager
def tmpfs(size: str):
    """A small tmpfs of its own (needs root); skips where mounting is not allowed."""
    where = Path("/tmp") / f"jenga-hardening-{uuid.uuid4().hex[:8]}"
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True)
    if done.returncode != 0:
        where.rmdir()
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip()})")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)
        with contextlib.suppress(OSError):
            where.rmdir()


def train(out: Path, steps: int, resume: bool) -> tuple[int | None, str]:
    args = ["train", "--levels", "4", "--steps", str(steps), "--eval-every", "64", "--out", str(out),
            "--no-progress", "--threads", "1", "--json"]
    return _script().train_once(args + (["--resume"] if resume else []), mode="fork")


_FAULT_RUNS: dict[str, tuple] = {}


def _fault_run(kind: str):
    """(faulty run's exit status, its output, step before, metadata after, leftover temp files); cached per kind."""
    if kind in _FAULT_RUNS:
        return _FAULT_RUNS[kind]
    with tmpfs("2m") as d:
        out = d / "agent.safetensors"
        code, log = train(out, 64, resume=False)
        assert code == 0, log
        _, meta = load_checkpoint(out)
        before = meta["step"]
        if kind == "readonly":
            r = subprocess.run(["mount", "-o", "remount,ro", str(d)], capture_output=True, text=True)
            assert r.returncode == 0, r.stderr
        else:  # fill what is left so the next checkpoint cannot be written
            with contextlib.suppress(OSError), open(d / "filler", "wb", buffering=0) as f:
                while True:
                    f.write(b"\0" * 4096)
        code, log = train(out, 64 + 640, resume=True)
        _, meta_after = load_checkpoint(out)  # raises if the old checkpoint was damaged
        leftovers = [p.name for p in d.iterdir() if p.name.endswith(".tmp")]
    _FAULT_RUNS[kind] = (code, log, before, meta_after, leftovers)
    return _FAULT_RUNS[kind]


@pytest.mark.parametrize("kind", ["full", "readonly"])
def test_a_full_or_readonly_folder_leaves_the_last_checkpoint_intact(kind: str) -> None:
    code, log, before, after, leftovers = _fault_run(kind)
    assert after["step"] == before  # the good checkpoint is still there and loads
    assert leftovers == []          # a failed write cleans up its temporary file
    assert "Traceback" not in log, log


@pytest.mark.parametrize("kind", ["full", "readonly"])
def test_a_full_or_readonly_folder_warns_and_training_goes_on(kind: str) -> None:
    code, log, before, after, leftovers = _fault_run(kind)
    assert code == 0, log
    assert "warning" in log.lower()
    assert '"steps": 704' in log, log
