"""Hardening: the trainer under faults - SIGKILL mid-write, a full disk, a read-only folder.

What a user would see go wrong: after a crash the newest checkpoint does not load, or
``--resume`` starts from scratch or from the wrong step; a full disk or a read-only folder
corrupts the last good checkpoint or ends hours of training.

The default SIGKILL tests cut writes by design, not by luck: the checkpoint writer's
test-only hook (``JENGA_VIZ_KILL_IN_WRITE``, in ``jenga_viz/agent/checkpoint.py``) makes a
real ``jenga-viz train`` process SIGKILL itself at a named stage of a write, so which write
is cut, and where, is known before the run. The random-timing rounds
(``scripts/sigkill_trainer.py``, the 50-kill study in docs/hardening.md) are slow tests.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest

pytest.importorskip("torch")
from jenga_viz.agent.checkpoint import KILL_ENV, load_checkpoint  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(400)
NAME = "agent.safetensors"
EVERY = 64  # --eval-every: a checkpoint every 64 steps (two batches of 32 towers)


def _script():
    spec = importlib.util.spec_from_file_location("sigkill_trainer", REPO / "scripts" / "sigkill_trainer.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["sigkill_trainer"] = mod  # the fork server pickles the child's target by module name
    spec.loader.exec_module(mod)
    return mod


# --- SIGKILL at a named stage of a checkpoint write --------------------------------------

@dataclass
class Round:
    """One ``jenga-viz train`` run and what it left in the folder."""

    kill: str | None             #: the stage it was told to die at (None: a clean run)
    exit: int | None             #: its exit status; -9 is SIGKILL
    log: str
    step: int | None             #: step of the checkpoint in place afterwards (None: none, or it did not load)
    digest: str | None           #: SHA-256 of that file
    tmp: dict[str, bytes]        #: temporary files beside it: name -> contents


def _state(folder: Path) -> tuple[int | None, str | None, dict[str, bytes]]:
    out = folder / NAME
    step = digest = None
    if out.exists():
        digest = hashlib.sha256(out.read_bytes()).hexdigest()
        with contextlib.suppress(ValueError):
            step = int(load_checkpoint(out)[1]["step"])
    tmp = {p.name: p.read_bytes() for p in folder.iterdir() if p.name.startswith(f".{NAME}.") and p.name.endswith(".tmp")}
    return step, digest, tmp


def _round(folder: Path, steps: int, kill: str | None) -> Round:
    argv = ["train", "--levels", "4", "--steps", str(steps), "--eval-every", str(EVERY), "--out", str(folder / NAME),
            "--no-progress", "--threads", "1", "--json"] + (["--resume"] if (folder / NAME).exists() else [])
    code, log = _script().train_once(argv, mode="fork", timeout=120, env={KILL_ENV: kill} if kill else None)
    return Round(kill, code, log, *_state(folder))


def _load_bytes(data: bytes) -> dict:
    """The metadata of the checkpoint ``data`` holds (``ValueError`` if it is not a whole one)."""
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / NAME).write_bytes(data)
        return load_checkpoint(Path(d) / NAME)[1]


@pytest.fixture(scope="module")
def staged(tmp_path_factory) -> dict[str, Round]:
    """Kills at every stage, in one folder, each run resuming from what the last one left:

    * ``bad``: a malformed hook value (no checkpoint may be written);
    * ``bytes``: the 2nd write of a fresh run cut after 8 bytes (the old checkpoint: step 64);
    * ``fsync``: a resumed run's 1st write (step 128) killed after the fsync, before the rename;
    * ``rename``: a resumed run's 1st write (step 128) killed after the rename, before the folder fsync;
    * ``half``: a resumed run's 2nd write (step 256) cut after half the file (the old one: step 192);
    * ``final``: a clean resumed run to step 320.

    Each killed run is given more steps than it needs, so a hook that did not fire shows as exit 0."""
    d = tmp_path_factory.mktemp("staged")
    r: dict[str, Round] = {}
    r["bad"] = _round(d, 2 * EVERY, "sometimes")
    r["bytes"] = _round(d, 4 * EVERY, "bytes:8@2")
    r["fsync_before"] = Round(None, None, "", *_state(d))
    r["fsync"] = _round(d, 4 * EVERY, "fsync")
    r["rename"] = _round(d, 4 * EVERY, "rename")
    size = (d / NAME).stat().st_size
    r["half"] = _round(d, 8 * EVERY, f"bytes:{size // 2}@2")
    r["final"] = _round(d, 5 * EVERY, None)
    return r


KILLED = ("bytes", "fsync", "rename", "half")


def test_every_named_stage_kills_the_trainer_there(staged) -> None:
    for name in KILLED:
        assert staged[name].exit == -signal.SIGKILL, (name, staged[name].exit, staged[name].log[-2000:])
    # Known before the run: the two byte cuts and the fsync kill leave a temporary file, the rename kill none.
    kills_mid_write = sum(bool(staged[n].tmp) for n in KILLED)
    assert kills_mid_write == 3, {n: list(staged[n].tmp) for n in KILLED}
    assert staged["final"].exit == 0, staged["final"].log[-2000:]


def test_a_malformed_hook_value_is_refused_in_one_line(staged) -> None:
    bad = staged["bad"]
    assert bad.exit == 2, bad.log[-2000:]
    assert KILL_ENV in bad.log and "Traceback" not in bad.log, bad.log[-2000:]
    assert bad.digest is None and bad.tmp == {}  # nothing written, nothing left


def test_a_write_cut_after_n_bytes_leaves_the_old_checkpoint_whole(staged) -> None:
    for name, old_step in (("bytes", EVERY), ("half", 3 * EVERY)):
        r = staged[name]
        assert r.step == old_step, (name, r.step)  # the checkpoint in place loads: the old one
        (cut,) = r.tmp.values()                    # the cut write's temporary file: N bytes...
        n = int(r.kill.split(":")[1].split("@")[0])
        assert len(cut) == n, (name, len(cut), n)
        with pytest.raises(ValueError):            # ...of a checkpoint: one that would be refused
            _load_bytes(cut)


def test_a_kill_after_the_fsync_leaves_the_old_checkpoint_byte_for_byte(staged) -> None:
    before, r = staged["fsync_before"], staged["fsync"]
    assert r.step == EVERY and r.digest == before.digest   # the old file, untouched
    (whole,) = r.tmp.values()                              # the new one, whole but never put in place
    assert _load_bytes(whole)["step"] == 2 * EVERY


def test_a_kill_after_the_rename_leaves_the_new_checkpoint(staged) -> None:
    r = staged["rename"]
    assert r.step == 2 * EVERY and r.tmp == {}


def test_the_next_start_removes_the_temporary_files_a_killed_write_left(staged) -> None:
    for cut, after in (("bytes", "fsync"), ("fsync", "rename"), ("half", "final")):
        left = set(staged[cut].tmp)
        assert left and not left & set(staged[after].tmp), (cut, after, list(staged[after].tmp))
    assert staged["final"].tmp == {}


def test_resume_continues_from_the_checkpoint_on_disk(staged) -> None:
    # Each resumed run's first write is one checkpoint interval past the step it found on disk.
    assert _load_bytes(next(iter(staged["fsync"].tmp.values())))["step"] == EVERY + EVERY   # from 64
    assert staged["rename"].step == EVERY + EVERY                                            # from 64 again
    assert staged["half"].step == 2 * EVERY + EVERY                                          # from 128
    final = staged["final"]
    assert final.step == 5 * EVERY and json.loads(final.log.strip().splitlines()[-1])["steps"] == 5 * EVERY


# --- SIGKILL at random moments (slow: the study in docs/hardening.md) --------------------

def _check(rep) -> None:
    bad = [r for r in rep.rounds if not r["loads"]]
    assert rep.load_failures == 0 and rep.lost_checkpoints == 0, bad
    assert rep.step_regressions == 0, rep.rounds
    assert rep.resumes_without_progress == 0, rep.rounds
    assert rep.final_run_exit == 0
    assert rep.kills_during_write_window >= rep.kills - 1, "the kills did not land during checkpoint writes"
    assert rep.kills_mid_write >= 1, "no kill cut a write in half: the test did not test anything"
    assert rep.stale_tmp_files == 0
    steps = [r["newest_step"] for r in rep.rounds if r["newest_step"] is not None]
    assert steps == sorted(steps) and rep.final_step > steps[-1], (steps, rep.final_step)


@pytest.mark.slow
def test_sigkill_at_random_moments_never_loses_a_checkpoint(tmp_path: Path) -> None:
    """Ten kills timed at random inside writes: about three in four cut one (39 of 50 in the study)."""
    _check(_script().run(kills=10, levels=4, every=64, mode="fork", seed=1, folder=tmp_path))


@pytest.mark.slow
def test_sigkill_ten_times_with_the_real_command(tmp_path: Path) -> None:
    rep = _script().run(kills=10, levels=4, every=64, mode="cli", seed=2, folder=tmp_path)
    _check(rep)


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
