"""One tab's training controls: Start training, Pause / Resume, and what the trainer shows.

The server owns the one trainer; a tab only asks it to start or pause, and is told of its
state. Kept out of :class:`~jenga_viz.app.session.GameSession`, which is about the game.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from jenga_viz.app import settings
from jenga_viz.app.backends import RULES
from jenga_viz.app.panels import Panels
from jenga_viz.app.settings import Refused
from jenga_viz.app.training import TrainingState

__all__ = ["TrainingHost", "TrainingControls"]


class TrainingHost(Protocol):
    """What the training controls need of the server."""

    def set_training_paused(self, paused: bool) -> None: ...
    def start_training(self, physics: str, levels: int) -> str | None:
        """Start the background trainer; ``None`` when it started, else why not (nothing changed)."""


class TrainingControls:
    """Wires a tab's training buttons to the server and shows the trainer's state in them."""

    def __init__(self, panels: Panels, host: TrainingHost, notify: Callable[..., None],
                 levels: Callable[[], int], closed: Callable[[], bool]) -> None:
        self.panels, self.host, self.notify, self.levels, self.closed = panels, host, notify, levels, closed
        panels.start_training.on_click(lambda _e: self.start(panels.train_on.value))
        panels.pause.on_click(lambda _e: host.set_training_paused(True))
        panels.resume.on_click(lambda _e: host.set_training_paused(False))

    def start(self, physics: object) -> None:
        """Start training: the server's one trainer learns this tab's height on ``physics``
        (rules or pybullet); a second start, a world the page does not offer, or one this
        server cannot simulate is refused with a notification and nothing changes."""
        try:
            world = settings.train_physics(physics)
        except Refused as no:
            self.notify(no.title, no.body, "red", no.seconds)
            if not self.closed():
                self.panels.train_on.value = RULES
            return
        why = self.host.start_training(world, self.levels())
        if why is not None:
            self.notify("Training not started", why, "yellow", 8)

    def show(self, state: TrainingState) -> None:
        """The trainer's state changed: the training line, the plot and the buttons."""
        if not self.closed():
            self.panels.set_training(state.text, state.games, state.scores, state.paused, state.physics)
