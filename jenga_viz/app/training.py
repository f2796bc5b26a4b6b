"""``serve --train``: the DQN trainer in a background thread, feeding the page.

The trainer (``jenga_viz.agent.api.Trainer``) runs at low priority (niceness +10 on
its own thread, one torch thread) and writes a checkpoint atomically after every
validation game. The app reloads that file through ``Agent.load`` - the file on disk
is the only thing trainer and app share - so a damaged or mismatched checkpoint is
refused there and the previous agent stays. Pause stops the run at its next step
(it saves a checkpoint); resume starts a new run from that checkpoint. A run that
raises is shown on the page and leaves the service paused: Resume tries again.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from jenga_viz.app.server import JengaApp
    from jenga_viz.app.session import GameSession

#: Environment steps a background run may take (it is meant to run as long as the server).
TOTAL_STEPS = 50_000_000


class TrainerService:
    """Owns the trainer thread, its pause state and the validation history the plot shows."""

    def __init__(self, app: "JengaApp", out_dir: Path | None = None, **overrides: Any) -> None:
        self.app = app
        self.levels = app.config.levels
        # A fresh folder per server by default: two servers on one machine must not share a file.
        out_dir = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="jenga-viz-serve-train-"))
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"cannot use {out_dir} for training output: {exc.strerror or exc}") from exc
        self.out = out_dir / f"serve-levels-{self.levels:02d}.safetensors"
        self.overrides = overrides
        self.episodes: list[float] = []
        self.scores: list[float] = []
        self.status = "starting"
        self.error: str | None = None
        self.warning: str | None = None  #: the last failed write, shown until training ends
        self.checkpoints = 0
        #: True while a training run is in progress (False when paused and the run has returned).
        self.running = False
        self._paused = threading.Event()
        self._stop_run = threading.Event()
        self._shutdown = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="jenga-viz-trainer", daemon=True)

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
        self._broadcast()

    # the thread ---------------------------------------------------------------------
    def _config(self):
        from jenga_viz.agent.api import make_config

        kw = dict(levels=self.levels, total_steps=TOTAL_STEPS, out=str(self.out), threads=1, nice=10)
        kw.update(self.overrides)
        return make_config("tuned", **kw)

    def _loop(self) -> None:
        from jenga_viz.agent.api import Trainer

        resume: Path | None = self.app.config.checkpoint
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
            self._broadcast()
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
                self._broadcast()
                return

    def _fail(self, why: str) -> None:
        """A run failed: show why and wait, paused, for the page's Resume to try again."""
        self.error = why
        self._paused.set()
        self.status = f"stopped: {why} (press Resume training to try again)"
        self._broadcast()

    def _on_warning(self, message: str) -> None:
        """A write failed (full disk, read-only folder): training goes on; every tab is told."""
        self.warning = message
        for session in self.app.live_sessions():
            try:
                session.notify("Training: a write failed", f"{message[0].upper()}{message[1:]}.", "yellow", 10)
            except Exception:  # a closing tab must not stop the trainer
                pass
        self._broadcast()

    def _on_checkpoint(self, path: Path, metadata: dict) -> None:
        with self._lock:
            self.checkpoints += 1
            if metadata.get("validation_score") is not None:
                self.episodes.append(float(metadata.get("episode") or 0))
                self.scores.append(float(metadata["validation_score"]))
        self.app.new_checkpoint(Path(path), metadata)
        self._broadcast()

    # the page -----------------------------------------------------------------------
    def text(self) -> str:
        with self._lock:
            last = f"; last validation {self.scores[-1]:.0f} moves at episode {self.episodes[-1]:.0f}" \
                if self.scores else ""
            warning = f"; warning: {self.warning}" if self.warning else ""
            return (f"**Training** ({self.levels} levels): {self.status}; {self.checkpoints} checkpoints"
                    f"{last}{warning}")

    def refresh_session(self, session: "GameSession") -> None:
        with self._lock:
            episodes, scores = list(self.episodes), list(self.scores)
        session.panels.set_training(self.text(), episodes, scores, self.paused)

    def _broadcast(self) -> None:
        for s in self.app.live_sessions():
            try:
                self.refresh_session(s)
            except Exception:  # a closing tab must not stop the trainer
                pass

    def wait_for_checkpoints(self, n: int, timeout: float) -> bool:
        """For tests and benchmarks: wait until ``n`` checkpoints arrived."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.checkpoints >= n:
                return True
            time.sleep(0.05)
        return False
