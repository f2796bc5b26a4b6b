#!/usr/bin/env python
"""Fault injection: SIGKILL the trainer at random moments during checkpoint writes.

Each round starts ``jenga-viz train --levels N --out DIR/agent.safetensors`` (with
``--resume`` once a checkpoint exists) checkpointing every few steps, waits until a
checkpoint write is in flight (its temporary file ``.agent.safetensors.*.tmp`` has
appeared), sleeps a random fraction of a millisecond or two and sends SIGKILL. After
every kill it checks what a user relies on:

* the newest checkpoint on disk loads (``load_checkpoint``: digest, shapes, metadata);
* its step count never goes backwards, and the next ``--resume`` run writes a
  checkpoint with a larger step count than the one it resumed from.

A final resumed run is left to finish normally (exit 0). Prints a summary (``--json``
for JSON). Exit status 1 if any check failed.

``--mode cli`` (default) runs the installed command in a fresh interpreter per round,
exactly as a user would; ``--mode fork`` runs the same ``jenga_viz.cli.main(["train",
...])`` in processes forked from a preloaded fork server, which skips the interpreter
and torch start-up (seconds per round) so a test can afford several rounds.

    python scripts/sigkill_trainer.py --kills 50 --json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

NAME = "agent.safetensors"
# The fork server unpickles the child's target by module name: make this file importable.
sys.path.insert(0, str(Path(__file__).resolve().parent))


@dataclass
class Round:
    index: int
    resumed_from: int | None        #: step of the checkpoint this round resumed from (None: fresh)
    saw_write: bool                  #: a temporary file was seen, so the kill landed during/just after a write
    tmp_left: int                    #: temporary files on disk right after the kill (>0: killed mid-write)
    newest_step: int | None          #: step of the newest checkpoint on disk after the kill
    loads: bool                      #: that checkpoint loaded
    error: str = ""


@dataclass
class Report:
    kills: int = 0
    kills_mid_write: int = 0         #: kills that left a temporary file behind (the write was cut)
    kills_during_write_window: int = 0
    loads_ok: int = 0
    load_failures: int = 0
    lost_checkpoints: int = 0        #: a checkpoint that existed before a kill and was unusable after
    step_regressions: int = 0
    resumes_without_progress: int = 0
    stale_tmp_files: int = 0         #: temporary files left in the folder at the end
    final_run_exit: int | None = None
    final_step: int | None = None
    wall_s: float = 0.0
    mode: str = "cli"
    rounds: list[dict] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return (self.load_failures == 0 and self.lost_checkpoints == 0 and self.step_regressions == 0
                and self.resumes_without_progress == 0 and self.final_run_exit == 0)


def _train_argv(levels: int, out: Path, every: int, resume: bool, steps: int) -> list[str]:
    argv = ["train", "--levels", str(levels), "--steps", str(steps), "--eval-every", str(every),
            "--out", str(out), "--no-progress", "--threads", "1", "--seed", "0"]
    return argv + (["--resume"] if resume else [])


def _fork_child(argv: list[str], log: str | None = None, env: dict[str, str] | None = None) -> None:
    # Runs in a child of the fork server, which has the server's environment, not the caller's.
    os.environ.update(env or {})
    fd = os.open(log or os.devnull, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    from jenga_viz.cli import main

    code = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


class _Runner:
    """Starts trainer processes, by a fresh interpreter (cli) or from a fork server (fork)."""

    def __init__(self, mode: str) -> None:
        self.mode = mode
        if mode == "fork":
            self.ctx = mp.get_context("forkserver")
            self.ctx.set_forkserver_preload(["torch", "jenga_viz.cli", "jenga_viz.agent.train",
                                             "jenga_viz.commands.train", "jenga_viz.solver"])

    def start(self, argv: list[str], log: str | None = None, env: dict[str, str] | None = None):
        """Start ``jenga-viz ARGV``; ``env``: extra environment variables for it."""
        if self.mode == "fork":
            p = self.ctx.Process(target=_fork_child, args=(argv, log, env), daemon=True)
            p.start()
            return p
        return subprocess.Popen([sys.executable, "-m", "jenga_viz.cli", *argv], env={**os.environ, **(env or {})},
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    @staticmethod
    def alive(p) -> bool:
        return p.is_alive() if hasattr(p, "is_alive") else p.poll() is None

    @staticmethod
    def kill(p) -> None:
        os.kill(p.pid, signal.SIGKILL)
        if hasattr(p, "join"):
            p.join(10)
        else:
            p.wait(10)

    @staticmethod
    def wait(p, timeout: float) -> int | None:
        if hasattr(p, "join"):
            p.join(timeout)
            return p.exitcode
        try:
            return p.wait(timeout)
        except subprocess.TimeoutExpired:
            return None


def train_once(argv: list[str], mode: str = "fork", timeout: float = 300,
               env: dict[str, str] | None = None) -> tuple[int | None, str]:
    """Run ``jenga-viz ARGV`` to the end: (exit status, stdout and stderr together); a
    negative status is the signal that ended it, None a run still going at ``timeout`` (killed)."""
    if mode == "cli":
        done = subprocess.run([sys.executable, "-m", "jenga_viz.cli", *argv], capture_output=True, text=True,
                              timeout=timeout, env={**os.environ, **(env or {})})
        return done.returncode, done.stdout + done.stderr
    with tempfile.NamedTemporaryFile("r", suffix=".log") as log:
        runner = _Runner(mode)
        p = runner.start(argv, log.name, env)
        code = runner.wait(p, timeout)
        if code is None:
            runner.kill(p)
        return code, Path(log.name).read_text()


def _tmp_files(folder: Path) -> list[str]:
    return [e.name for e in os.scandir(folder) if e.name.startswith(f".{NAME}.") and e.name.endswith(".tmp")]


def _newest(folder: Path) -> tuple[int | None, bool, str]:
    """(step, loads, error) of the checkpoint on disk; (None, True, '') when there is none yet."""
    from jenga_viz.agent.checkpoint import load_checkpoint

    path = folder / NAME
    if not path.exists():
        return None, True, ""
    try:
        _, meta = load_checkpoint(path)
    except ValueError as exc:
        return None, False, str(exc)
    return int(meta["step"]), True, ""


def run(kills: int, levels: int = 4, every: int = 64, mode: str = "cli", seed: int = 0,
        folder: Path | None = None, write_timeout: float = 60.0, max_delay_ms: float = 3.0) -> Report:
    """Run ``kills`` kill rounds then one clean resumed run; see the module docstring."""
    rng = random.Random(seed)
    own = folder is None
    folder = Path(tempfile.mkdtemp(prefix="jenga-sigkill-")) if own else Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / NAME
    runner = _Runner(mode)
    rep = Report(mode=mode)
    t_start = time.perf_counter()
    last_step: int | None = None
    try:
        for i in range(kills):
            resumed_from = last_step
            before_tmp = set(_tmp_files(folder))
            p = runner.start(_train_argv(levels, out, every, resume=out.exists(), steps=10**9))
            deadline = time.perf_counter() + write_timeout
            saw = False
            # Wait for a write to begin: a new temporary file, written by this process.
            while time.perf_counter() < deadline and runner.alive(p):
                if set(_tmp_files(folder)) - before_tmp:
                    saw = True
                    break
            delay = rng.uniform(0.0, max_delay_ms) / 1000.0
            if delay:
                time.sleep(delay)
            if not runner.alive(p):
                why = "trainer exited by itself before it could be killed"
                if hasattr(p, "stderr") and p.stderr is not None:
                    why += ": " + p.stderr.read().decode(errors="replace").strip()[-300:]
                raise RuntimeError(why)
            runner.kill(p)
            if hasattr(p, "stderr") and p.stderr is not None:
                p.stderr.close()
            tmp_left = len(set(_tmp_files(folder)) - before_tmp)
            step, loads, load_err = _newest(folder)
            rep.kills += 1
            rep.kills_during_write_window += saw
            rep.kills_mid_write += tmp_left > 0
            if loads:
                rep.loads_ok += 1
            else:
                rep.load_failures += 1
                if last_step is not None:
                    rep.lost_checkpoints += 1
            if step is not None and last_step is not None:
                if step < last_step:
                    rep.step_regressions += 1
                elif step == last_step and saw and tmp_left == 0:
                    # A new write finished (its temp file is gone) yet the step did not grow.
                    rep.resumes_without_progress += 1
            rep.rounds.append(asdict(Round(i, resumed_from, saw, tmp_left, step, loads, load_err)))
            if step is not None:
                last_step = step
        # A last resumed run, left to finish: exit 0 and a larger step count.
        base = last_step or 0
        p = runner.start(_train_argv(levels, out, every, resume=out.exists(), steps=base + 4 * every))
        rep.final_run_exit = runner.wait(p, 300)
        if hasattr(p, "stderr") and p.stderr is not None:
            p.stderr.close()
        step, loads, _ = _newest(folder)
        rep.final_step = step
        if not loads:
            rep.load_failures += 1
        if step is None or step <= base:
            rep.resumes_without_progress += 1
        rep.stale_tmp_files = len(_tmp_files(folder))
    finally:
        rep.wall_s = round(time.perf_counter() - t_start, 1)
        if own:
            shutil.rmtree(folder, ignore_errors=True)
    return rep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=50)
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--every", type=int, default=64, help="--eval-every: steps between checkpoints")
    ap.add_argument("--mode", choices=("cli", "fork"), default="cli")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.kills < 1:
        ap.error("--kills must be >= 1")
    rep = run(a.kills, a.levels, a.every, a.mode, a.seed)
    summary = {k: v for k, v in asdict(rep).items() if k != "rounds"}
    summary["ok"] = rep.ok
    if a.json:
        print(json.dumps(summary))
    else:
        for k, v in summary.items():
            print(f"{k:>28}: {v}")
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
