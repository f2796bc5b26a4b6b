"""``serve --train``: the DQN trainer in the background, publishing what it does to listeners.

On the rules (``--train-physics rules``, the default) the trainer
(``jenga_viz.agent.train.Trainer``) runs in a thread of the server at low priority
(niceness +10 on its own thread, one torch thread). On pybullet (``--train-physics
pybullet``) it runs in a child process (``spawn``, Linux's SCHED_IDLE priority -- it
gets only the CPU time nobody else wants -- one torch thread, its towers in that
process): pybullet holds the interpreter lock while it steps, so a trainer in the
server's process would starve every tab. The child sends its checkpoints, warnings
and failures back over a queue; a thread of the server hands them to the listeners, so
the rest of this module does not care where the trainer runs. Either way it writes a
checkpoint atomically after every validation (on pybullet: validated with pybullet games
on fixed seeds). It knows nothing of the page: it tells its listeners
(:class:`TrainingListener`, e.g. the server) that its state changed, that a checkpoint
is on disk, or that a write failed; the server reloads the file through ``Agent.load``
-- the file on disk is the only thing trainer and app share -- so a damaged or
mismatched checkpoint is refused there and the previous agent stays. Pause stops the
run at its next step (it saves a checkpoint); resume starts a new run from that
checkpoint. A run that raises is reported and leaves the service paused: Resume tries again.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

__all__ = ["TrainerService", "TrainingState", "TrainingListener", "TOTAL_STEPS", "TRAIN_PHYSICS", "prepare_out_dir"]

#: What the page's trainer can learn on.
TRAIN_PHYSICS = ("rules", "pybullet")
#: pybullet runs: the physics preset (as ``jenga-viz train --physics pybullet``), its towers in the
#: trainer's own process.
PYBULLET_OPTIONS: dict[str, Any] = dict(workers=0)


def preset_for(physics: str) -> str:
    """The preset the page trains with on ``physics`` (``jenga-viz train``'s default there)."""
    from jenga_viz.agent.train import DEFAULT_PRESET

    return DEFAULT_PRESET[physics]

#: Environment moves a background run may take (it is meant to run as long as the server).
TOTAL_STEPS = 50_000_000


def prepare_out_dir(path: Path | str) -> Path:
    """``--train-dir``: made if missing; one that cannot be (a file in the way, no permission)
    is a ValueError that names it."""
    out_dir = Path(path)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot use {out_dir} for training output: {exc.strerror or exc}") from exc
    return out_dir


@dataclass(frozen=True)
class TrainingState:
    """What the page shows of the trainer."""

    text: str                                          #: the training line (markdown)
    games: list[float] = field(default_factory=list)   #: games played at each validation
    scores: list[float] = field(default_factory=list)  #: validation score at each
    paused: bool = False
    physics: str = "rules"                             #: what the trainer learns on


class TrainingListener(Protocol):
    """Who hears from the trainer (every method is called on the trainer's thread)."""

    def training_changed(self, state: TrainingState) -> None: ...
    def training_checkpoint(self, path: Path, metadata: dict[str, Any]) -> None: ...
    def training_warning(self, message: str) -> None: ...


class TrainerService:
    """Owns the trainer thread, its pause state and the validation history the plot shows.

    ``levels``: the height trained on; ``resume``: a checkpoint to continue (e.g.
    ``--checkpoint``; one that does not fit is dropped and training starts from scratch);
    ``out_dir``: where the checkpoint goes (default: a fresh temporary folder);
    ``overrides``: training options (tests and benchmarks; ``nice=0`` runs the trainer at normal
    priority, so a test on a busy machine does not wait for idle cores).
    """

    def __init__(self, levels: int, out_dir: Path | None = None, resume: Path | None = None,
                 physics: str = "rules", **overrides: Any) -> None:
        if physics not in TRAIN_PHYSICS:
            raise ValueError(f"--train-physics {physics!r}: choose rules or pybullet")
        self.levels = levels
        self.physics = physics
        # A fresh folder per server by default: two servers on one machine must not share a file.
        out_dir = prepare_out_dir(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="jenga-viz-serve-train-"))
        self.out = out_dir / f"serve-levels-{self.levels:02d}.safetensors"
        self.resume_from = resume
        self.overrides = overrides
        self.games: list[float] = []
        self.scores: list[float] = []
        self.status = "starting"
        self.error: str | None = None
        self.warning: str | None = None  #: the last failed write, shown until training ends
        self.checkpoints = 0
        #: True while a training run is in progress (False when paused and the run has returned).
        self.running = False
        self._listeners: list[TrainingListener] = []
        self._paused = threading.Event()
        self._stop_run = threading.Event()
        self._shutdown = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="jenga-viz-trainer", daemon=True)
        self._child: Any = None          # the pybullet trainer's process, while it runs
        self._child_stop: Any = None     # its stop event (a multiprocessing.Event)

    def add_listener(self, listener: TrainingListener) -> None:
        """``listener`` hears of every state change, checkpoint and failed write from now on."""
        with self._lock:
            self._listeners.append(listener)

    # control ------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._shutdown.set()
        self._signal_stop()
        self._thread.join(timeout=30)
        child = self._child
        if child is not None and child.is_alive():
            child.terminate()
            child.join(timeout=5)

    def _signal_stop(self) -> None:
        self._stop_run.set()
        if self._child_stop is not None:
            self._child_stop.set()

    @property
    def child_pid(self) -> int | None:
        """The pybullet trainer's process id while it runs (None on the rules, or between runs)."""
        child = self._child
        return child.pid if child is not None and child.is_alive() else None

    @property
    def paused(self) -> bool:
        return self._paused.is_set()

    def set_paused(self, paused: bool) -> None:
        if paused:
            self._paused.set()
            self._signal_stop()
            self.status = "paused"
        else:
            self._paused.clear()
            self.status = "resuming"
        self._publish()

    # the thread ---------------------------------------------------------------------
    def _config(self):
        from jenga_viz.agent.train import make_config

        return make_config(preset_for(self.physics), **self._config_options())

    def _config_options(self) -> dict[str, Any]:
        kw: dict[str, Any] = dict(levels=self.levels, total_steps=TOTAL_STEPS, out=str(self.out), threads=1, nice=10,
                                  physics=self.physics)
        if self.physics == "pybullet":
            kw.update(PYBULLET_OPTIONS)
        kw.update(self.overrides)
        return kw

    def _started(self, step: int) -> None:
        self.status = "training" + (f" (resumed at step {step})" if step else " from scratch")
        self._publish()

    def _run_here(self, resume: Path | None) -> dict[str, Any]:
        """One run in this process (a thread of the server): the rules trainer."""
        from jenga_viz.agent.train import Trainer

        try:
            trainer = Trainer(self._config(), resume=resume)
        except ValueError as exc:
            raise _CannotStart(str(exc)) from None
        self._started(trainer.step)
        self.running = True
        try:
            return trainer.run(self._stop_run, on_checkpoint=self._on_checkpoint, on_warning=self._on_warning)
        finally:
            self.running = False

    def _run_in_child(self, resume: Path | None) -> dict[str, Any]:
        """One run in a child process (the pybullet trainer); its messages come back over a queue."""
        ctx = multiprocessing.get_context("spawn")
        messages = ctx.Queue()
        self._child_stop = ctx.Event()
        if self._stop_run.is_set():
            self._child_stop.set()
        child = ctx.Process(target=_child_main, name="jenga-viz-trainer",
                            args=(self._config_options(), str(resume) if resume else None, messages,
                                  self._child_stop), daemon=True)
        child.start()
        self._child = child
        self.running = True
        try:
            while True:
                try:
                    kind, *payload = messages.get(timeout=0.5)
                except queue.Empty:
                    if not child.is_alive():
                        raise _ChildFailed(f"the training process ended unexpectedly (exit code {child.exitcode})")
                    continue
                if kind == "started":
                    self._started(payload[0])
                elif kind == "checkpoint":
                    self._on_checkpoint(Path(payload[0]), payload[1])
                elif kind == "warning":
                    self._on_warning(payload[0])
                elif kind == "cannot_start":
                    raise _CannotStart(payload[0])
                elif kind == "error":
                    raise _ChildFailed(payload[0])
                elif kind == "done":
                    return payload[0]
        finally:
            self.running = False
            child.join(timeout=30)
            if child.is_alive():
                child.terminate()
                child.join(timeout=5)
            self._child = None

    def _loop(self) -> None:
        resume = self.resume_from
        while not self._shutdown.is_set():
            if self._paused.is_set():
                self._shutdown.wait(0.2)
                continue
            self._stop_run.clear()
            try:
                summary = (self._run_in_child if self.physics == "pybullet" else self._run_here)(resume)
            except _CannotStart as exc:
                if resume is not None:
                    resume = None  # e.g. --checkpoint with other options: train from scratch instead
                    self.status = f"could not resume ({exc}); training from scratch"
                    continue
                self._fail(str(exc))
                continue
            except Exception as exc:  # the page must outlive a failed run
                self._fail(str(exc) if isinstance(exc, _ChildFailed) else f"{type(exc).__name__}: {exc}")
                continue
            if self.out.exists():
                resume = self.out
            if not self._paused.is_set() and not self._shutdown.is_set():
                self.status = f"finished: {summary.get('steps')} steps"
                self._publish()
                return

    def _fail(self, why: str) -> None:
        """A run failed: say why and wait, paused, for the page's Resume to try again."""
        self.error = why
        self._paused.set()
        self.status = f"stopped: {why} (press Resume training to try again)"
        self._publish()

    def _each_listener(self, call: str, *args: Any) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            try:
                getattr(listener, call)(*args)
            except Exception:  # a listener that fails must not stop the trainer
                pass

    def _on_warning(self, message: str) -> None:
        """A write failed (full disk, read-only folder): training goes on; the listeners are told."""
        self.warning = message
        self._each_listener("training_warning", message)
        self._publish()

    def _on_checkpoint(self, path: Path, metadata: dict) -> None:
        with self._lock:
            self.checkpoints += 1
            if metadata.get("validation_score") is not None:
                self.games.append(float(metadata.get("games") or 0))
                self.scores.append(float(metadata["validation_score"]))
        self._each_listener("training_checkpoint", Path(path), metadata)
        self._publish()

    # what the page shows ------------------------------------------------------------
    def text(self) -> str:
        with self._lock:
            world = " on pybullet" if self.physics == "pybullet" else ""
            last = f"; last validation {self.scores[-1]:g} moves{world} at game {self.games[-1]:.0f}" \
                if self.scores else ""
            warning = f"; warning: {self.warning}" if self.warning else ""
            where = "on pybullet, in a child process" if self.physics == "pybullet" else "on the rules"
            return (f"**Training** ({self.levels} levels, {where}): {self.status}; {self.checkpoints} checkpoints"
                    f"{last}{warning}")

    def state(self) -> TrainingState:
        """A snapshot of what the page shows."""
        text = self.text()
        with self._lock:
            return TrainingState(text, list(self.games), list(self.scores), self.paused, self.physics)

    def _publish(self) -> None:
        self._each_listener("training_changed", self.state())

    def wait_for_checkpoints(self, n: int, timeout: float) -> bool:
        """For tests and benchmarks: wait until ``n`` checkpoints arrived."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.checkpoints >= n:
                return True
            time.sleep(0.05)
        return False


class _CannotStart(ValueError):
    """The run could not be set up (e.g. a checkpoint to resume that does not fit)."""


class _ChildFailed(RuntimeError):
    """The training process failed (its message says how) or died."""


def _lowest_priority() -> None:
    """Linux: SCHED_IDLE, so the trainer runs only on CPU time nobody else wants (the tabs come
    first); elsewhere niceness +10."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # type: ignore[attr-defined]
        return
    except (AttributeError, OSError):
        pass
    try:
        os.nice(10)
    except OSError:
        pass


def _child_main(options: dict[str, Any], resume: str | None, messages: Any, stop: Any) -> None:
    """The pybullet trainer's process: train, and tell the server over ``messages``."""
    from jenga_viz.rollouts import die_with_parent

    die_with_parent()  # a server that dies takes its trainer with it
    if options.get("nice", 0) > 0:  # the default; ``nice=0`` (tests on a busy machine) keeps normal priority
        _lowest_priority()
    options = dict(options, nice=0)  # the whole process runs at its priority already
    try:
        from jenga_viz.agent.train import Trainer, make_config

        try:
            trainer = Trainer(make_config(preset_for(options.get("physics", "rules")), **options), resume=resume)
        except ValueError as exc:
            messages.put(("cannot_start", str(exc)))
            return
        messages.put(("started", trainer.step))
        summary = trainer.run(stop, on_checkpoint=lambda path, meta: messages.put(("checkpoint", str(path), meta)),
                              on_warning=lambda message: messages.put(("warning", message)))
        messages.put(("done", {k: v for k, v in summary.items() if isinstance(v, (int, float, str, bool))}))
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the server
        messages.put(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        messages.close()
        messages.join_thread()
