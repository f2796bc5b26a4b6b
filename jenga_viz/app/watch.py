"""Watch mode's runner: a thread on which the agent plays game after game on its own."""

from __future__ import annotations

import threading
from collections.abc import Callable

#: Seconds (at speed 1) before each of the agent's moves, and before a finished game starts anew.
MOVE_PAUSE_S, RESTART_PAUSE_S = 0.6, 2.5


class WatchRunner:
    """Runs ``play(stop)`` (one game, played by the game driver: True when it ended, False when it
    was left) until stopped; after a game that ended it waits and calls ``restart(stop)``. The
    pauses scale with ``speed()``. Stopping is quick: the pauses wait on the stop flag, and a move
    in flight is an agent turn that New game, Undo and Mode stop (``turns.py``).
    """

    def __init__(self, play: Callable[[threading.Event], bool], restart: Callable[[threading.Event], None],
                 speed: Callable[[], float], alive: Callable[[], bool], name: str) -> None:
        self._play, self._restart = play, restart
        self._speed, self._alive, self._name = speed, alive, name
        self._stop = threading.Event()
        self.thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive() and not self._stop.is_set()

    def pause(self) -> float:
        """Seconds to wait before the agent's next move."""
        return MOVE_PAUSE_S / self._speed()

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
            if self._play(stop) and not stop.wait(RESTART_PAUSE_S / self._speed()):
                self._restart(stop)
