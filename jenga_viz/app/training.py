"""``serve --train``: the DQN trainer in a background thread, publishing what it does to listeners.

The trainer (``jenga_viz.agent.train.Trainer``) runs at low priority (niceness +10 on
its own thread, one torch thread) and writes a checkpoint atomically after every
validation. It knows nothing of the page: it tells its listeners
(:class:`TrainingListener`, e.g. the server) that its state changed, that a checkpoint
is on disk, or that a write failed; the server reloads the file through ``Agent.load``
-- the file on disk is the only thing trainer and app share -- so a damaged or
mismatched checkpoint is refused there and the previous agent stays. Pause stops the
run at its next step (it saves a checkpoint); resume starts a new run from that
checkpoint. A run that raises is reported and leaves the service paused: Resume tries again.
"""

from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

__all__ = ["TrainerService", "TrainingState", "TrainingListener", "TOTAL_STEPS"]

#: Environment moves a background run may take (it is meant to run as long as the server).
TOTAL_STEPS = 50_000_000


@dataclass(frozen=True)
class TrainingState:
    """What the page shows of the trainer."""

    text: str                                          #: the training line (markdown)
    games: list[float] = field(default_factory=list)   #: games played at each validation
    scores: list[float] = field(default_factory=list)  #: validation score at each
    paused: bool = False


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
    ``overrides``: training options (tests and benchmarks).
    """

    def __init__(self, levels: int, out_dir: Path | None = None, resume: Path | None = None,
                 **overrides: Any) -> None:
        self.levels = levels
        # A fresh folder per server by default: two servers on one machine must not share a file.
        out_dir = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="jenga-viz-serve-train-"))
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"cannot use {out_dir} for training output: {exc.strerror or exc}") from exc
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

    def add_listener(self, listener: TrainingListener) -> None:
        """``listener`` hears of every state change, checkpoint and failed write from now on."""
        with self._lock:
            self._listeners.append(listener)

    # control ------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._shutdown.set()
        self._stop_run.set()
        self._thread.join(timeout=30)

    @property
    def paused(self) -> bool:
        return self._paused.is_set()

    def set_paused(self, paused: bool) -> None:
        if paused:
            self._paused.set()
            self._stop_run.set()
            self.status = "paused"
        else:
            self._paused.clear()
            self.status = "resuming"
        self._publish()

    # the thread ---------------------------------------------------------------------
    def _config(self):
        from jenga_viz.agent.train import make_config

        kw = dict(levels=self.levels, total_steps=TOTAL_STEPS, out=str(self.out), threads=1, nice=10)
        kw.update(self.overrides)
        return make_config("tuned", **kw)

    def _loop(self) -> None:
        from jenga_viz.agent.train import Trainer

        resume = self.resume_from
        while not self._shutdown.is_set():
            if self._paused.is_set():
                self._shutdown.wait(0.2)
                continue
            self._stop_run.clear()
            try:
                trainer = Trainer(self._config(), resume=resume)
            except ValueError as exc:
                if resume is not None:
                    resume = None  # e.g. --checkpoint with other options: train from scratch instead
                    self.status = f"could not resume ({exc}); training from scratch"
                    continue
                self._fail(str(exc))
                continue
            self.status = "training" + (f" (resumed at step {trainer.step})" if trainer.step else " from scratch")
            self._publish()
            self.running = True
            try:
                summary = trainer.run(self._stop_run, on_checkpoint=self._on_checkpoint, on_warning=self._on_warning)
            except Exception as exc:  # the page must outlive a failed run
                self._fail(f"{type(exc).__name__}: {exc}")
                continue
            finally:
                self.running = False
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
            last = f"; last validation {self.scores[-1]:.0f} moves at game {self.games[-1]:.0f}" \
                if self.scores else ""
            warning = f"; warning: {self.warning}" if self.warning else ""
            return (f"**Training** ({self.levels} levels): {self.status}; {self.checkpoints} checkpoints"
                    f"{last}{warning}")

    def state(self) -> TrainingState:
        """A snapshot of what the page shows."""
        text = self.text()
        with self._lock:
            return TrainingState(text, list(self.games), list(self.scores), self.paused)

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
