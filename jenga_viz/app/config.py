"""What ``jenga-viz serve`` can be told, and the ranges the page offers."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from jenga_viz.app.backends import PHYSICS, RULES
from jenga_viz.app.game import MODES
from jenga_viz.extraction import Extraction

__all__ = ["AppConfig", "MODES", "MIN_LEVELS", "MAX_LEVELS", "AGENT_CHOICES"]

MIN_LEVELS, MAX_LEVELS = 3, 18
#: Which trained agent a tab plays with: the best validated so far, or the trainer's latest.
AGENT_CHOICES = ("best", "latest")


@dataclass(frozen=True)
class AppConfig:
    """Everything ``jenga-viz serve`` can be told."""

    levels: int = 18
    host: str = "127.0.0.1"
    port: int = 8080
    checkpoint: Path | None = None
    train: bool = False
    #: What the background trainer learns on: ``rules`` (a thread) or ``pybullet`` (a child process).
    train_physics: str = "rules"
    physics: str = PHYSICS
    extract: str = "teleport"
    #: Most tabs running a pybullet game at once (each costs a core while a move plays out).
    physics_cap: int = 4
    #: Trainer options for tests and benchmarks (e.g. a short ``eval_every``); not on the command line.
    train_options: tuple[tuple[str, object], ...] = ()
    #: Where the background trainer writes its checkpoint (default: a folder under the temp dir).
    train_dir: Path | None = None

    def validate(self) -> None:
        if not MIN_LEVELS <= self.levels <= MAX_LEVELS:
            raise ValueError(f"--levels {self.levels} is out of range: choose {MIN_LEVELS} to {MAX_LEVELS}")
        if not 0 < self.port < 65536:
            raise ValueError(f"--port {self.port} is out of range: choose 1 to 65535")
        if self.physics not in (PHYSICS, RULES):
            raise ValueError(f"--physics {self.physics!r}: choose pybullet or rules")
        Extraction.of(self.extract)
        if self.train_physics not in ("rules", "pybullet"):
            raise ValueError(f"--train-physics {self.train_physics!r}: choose rules or pybullet")
        if self.physics_cap < 0:
            raise ValueError("the physics cap must be >= 0")
