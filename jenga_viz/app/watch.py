"""Watch mode's runner: a thread on which the agent plays on its own, starting anew when a game ends."""

from __future__ import annotations

import threading
from collections.abc import Callable

#: Seconds (at speed 1) between the agent's moves, and before a finished game starts anew.
MOVE_PAUSE_S, RESTART_PAUSE_S = 0.6, 2.5


class WatchRunner:
    """Runs ``step(stop)`` over and over until stopped, with a pause between steps scaled by ``speed()``.

    ``step`` plays one agent move (False: the tab was busy, try again at once); when
    ``is_over()`` after a pause, ``restart(stop)`` starts a new game. Stopping is quick: the
    pauses wait on the stop flag, and a move in flight is the step's to end (``turns.py``).
    """

    def __init__(self, step: Callable[[threading.Event], bool], is_over: Callable[[], bool],
                 restart: Callable[[threading.Event], None], speed: Callable[[], float],
                 alive: Callable[[], bool], name: str) -> None:
        self._step, self._is_over, self._restart = step, is_over, restart
        self._speed, self._alive, self._name = speed, alive, name
        self._stop = threading.Event()
        self.thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive() and not self._stop.is_set()

    def start(self) -> None:
        self.stop()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, args=(self._stop,), name=f"watch-{self._name}", daemon=True)
        self.thread.start()

    def stop(self) -> None:
        """Ask the runner to stop (the move in flight, if any, ends at its next safe point)."""
        self._stop.set()

    def _loop(self, stop: threading.Event) -> None:
        while not stop.is_set() and self._alive():
            if not self._step(stop):
                continue
            if stop.wait(MOVE_PAUSE_S / self._speed()):
                break
            if self._is_over() and not stop.wait(RESTART_PAUSE_S / self._speed()):
                self._restart(stop)
