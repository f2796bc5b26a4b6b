"""Showing a move as it plays out: frames paced to the wall clock, the pusher, the force, the timings.

:class:`MoveDisplay` is the game's :class:`~jenga_viz.app.game.MoveView` for one tab. The
simulation runs ahead of real time; each frame is sent when it is due (30 per second of
wall-clock time), except while the agent's turn is stopping: then the rest of the move is
fast-forwarded, so New game, Undo and Mode wait for its end, not for its animation.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from jenga_viz.app.game import MoveResult, MoveSinks, TabGame

DISPLAY_FPS = 30.0


@dataclass
class MoveTiming:
    """Timings of the last move played, for ``jenga-viz bench serve``."""

    #: perf_counter when the tab's last action began (its callback's entry): a click, Agent move,
    #: New game, Undo or Mode
    started: float = 0.0
    first_frame: float | None = None  #: perf_counter when the first frame was sent
    frame_times: list[float] = field(default_factory=list)
    finished: float = 0.0
    cpu_seconds: float = 0.0        #: process CPU time spent while the move played out
    collapsed: bool = False


class MoveScene(Protocol):
    """The parts of the tab's scene a move moves (``scene.TowerScene``)."""

    def set_poses(self, positions: np.ndarray, wxyz: np.ndarray) -> int: ...
    def show_pusher(self, position: np.ndarray, wxyz: np.ndarray) -> None: ...
    def hide_pusher(self) -> None: ...


class MovePanels(Protocol):
    """The parts of the tab's panel a move writes to (``panels.Panels``)."""

    def show_force(self, text: str) -> None: ...
    def show_hint(self, text: str) -> None: ...


class MoveDisplay:
    """See the module docstring. ``after_move()`` refreshes the rest of the tab once a move is over;
    ``say(text)`` shows a line under the status at once."""

    def __init__(self, game: TabGame, scene: MoveScene, panels: MovePanels, speed: Callable[[], float],
                 fast_forward: Callable[[], bool], closed: Callable[[], bool], say: Callable[[str], None],
                 after_move: Callable[[], None]) -> None:
        self.game, self.scene, self.panels = game, scene, panels
        self._speed, self._fast_forward, self._closed = speed, fast_forward, closed
        self._say, self._after_move = say, after_move
        self.timing = MoveTiming()
        self._push: tuple[np.ndarray, np.ndarray, float] | None = None
        self._cpu0 = 0.0

    def sinks(self) -> MoveSinks:
        t0 = time.perf_counter()
        self._cpu0 = time.process_time()
        self.timing.first_frame = None
        self.timing.frame_times = []
        self.panels.show_hint("")
        self._push = None
        k = 0

        def frame(pos: np.ndarray, quat: np.ndarray) -> None:
            nonlocal k
            if self._closed():
                return
            due, now = t0 + k / DISPLAY_FPS, time.perf_counter()
            if due > now and not self._fast_forward():
                time.sleep(due - now)
            self.scene.set_poses(pos, quat)
            if self._push is not None:
                self.scene.show_pusher(self._push[0], self._push[1])
                if k % 3 == 0:
                    self.panels.show_force(f"Push force: {self._push[2]:.2f} N")
            now = time.perf_counter()
            if self.timing.first_frame is None:
                self.timing.first_frame = now
            self.timing.frame_times.append(now)
            k += 1

        def push(at: np.ndarray, q: np.ndarray, force: float) -> None:
            self._push = (at, q, force)

        return MoveSinks(frame, push, DISPLAY_FPS / self._speed())

    def checking(self) -> None:
        # Previews take a few tenths of a second: say so at once, so the click is answered.
        self._say("The agent is checking its top choices in the physics before it moves…")

    def moved(self, result: MoveResult) -> None:
        out = result.outcome
        assert out is not None and self.game.backend is not None
        self._push = None
        self.scene.hide_pusher()
        self.scene.set_poses(*self.game.backend.poses())  # the settled end state
        self.timing.finished = time.perf_counter()
        self.timing.cpu_seconds = time.process_time() - self._cpu0
        self.timing.collapsed = out.collapsed
        if self.game.physics and self.game.extraction.pushed:
            self.panels.show_force(f"Peak force: {out.peak_force_n:.2f} N")
        self._after_move()
