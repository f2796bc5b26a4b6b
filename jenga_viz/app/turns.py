"""The tab's lock, and the agent's turn that gives it back between tries and stops when asked.

viser runs callbacks on a thread pool, so two clicks can arrive at once. Whoever changes the
game holds the tab's :class:`TabLock` (moves never interleave; the backend has one owner).
Most actions take it without waiting and are refused ("a move is still playing out") when
it is held; the Extraction and Careful push settings wait for the move playing out instead.

An agent's turn (Agent move, a Versus reply, a Watch move) can take many tries: each
careful push that stops is followed by another. :class:`AgentTurns` runs one try at a time
under the lock and lets go between tries, and New game, Undo and Mode :meth:`~AgentTurns.stop`
it: the turn ends at its next safe point (between tries, or once the move playing out has
been shown, fast-forwarded), and the action that stopped it then takes the lock.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Generator, Iterator
from typing import TypeVar

#: The longest an action waits for a stopping turn (a try's preview and move, fast-forwarded)
#: before it says so and gives up: a request is answered, never queued forever.
STOP_WAIT_S = 30.0

Result = TypeVar("Result")


class TabLock:
    """A lock that knows which thread holds it (a turn gives it back between tries)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._owner: int | None = None

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        if not self._lock.acquire(blocking, timeout):
            return False
        self._owner = threading.get_ident()
        return True

    def release(self) -> None:
        self._owner = None
        self._lock.release()

    def release_if_mine(self) -> None:
        """Release it if this thread holds it (a stopped turn has already let go)."""
        if self._owner == threading.get_ident():
            self.release()

    def locked(self) -> bool:
        return self._lock.locked()

    def __enter__(self) -> "TabLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class AgentTurns:
    """At most one agent turn at a time per tab: whether one runs, and asking it to stop."""

    def __init__(self, lock: TabLock) -> None:
        self._lock = lock
        self._guard = threading.Lock()
        self._stop: threading.Event | None = None
        self._done = threading.Event()
        self._done.set()

    @property
    def running(self) -> bool:
        return not self._done.is_set()

    @property
    def stopping(self) -> bool:
        """A turn runs and has been asked to stop (frames are fast-forwarded, clicks refused)."""
        stop = self._stop
        return self.running and stop is not None and stop.is_set()

    def begin(self) -> threading.Event:
        """Mark an agent turn as running; returns its stop flag. :meth:`end` it."""
        with self._guard:
            stop = self._stop = threading.Event()
            self._done.clear()
        return stop

    def end(self) -> None:
        with self._guard:
            self._done.set()

    @contextlib.contextmanager
    def turn(self) -> Iterator[threading.Event]:
        """An agent turn as a block: :meth:`begin` and :meth:`end`; yields its stop flag."""
        stop = self.begin()
        try:
            yield stop
        finally:
            self.end()

    def stop(self, wait: float = STOP_WAIT_S) -> bool:
        """Ask the running turn to stop and wait for it; True once none runs (at once if none did)."""
        with self._guard:
            if self._stop is not None:
                self._stop.set()
            done = self._done
        return done.wait(wait)

    def play(self, tries: Generator[object, None, Result], stop: threading.Event) -> Result | None:
        """Run a turn's ``tries`` (a generator that plays one try per step and returns the turn's
        result), holding the tab's lock for each try and letting go between them.

        Entered holding the lock. Returns the result, still holding it; or None when ``stop``
        was set between tries: then the lock has been given back (the action that stopped
        the turn takes it) and the turn must change nothing more.
        """
        while True:
            try:
                next(tries)
            except StopIteration as end:
                return end.value
            self._lock.release()  # between tries: New game, Undo or Mode may come in now
            if stop.is_set():
                tries.close()
                return None
            self._lock.acquire()
            if stop.is_set():  # asked while we waited for the lock
                self._lock.release()
                tries.close()
                return None


class Tab:
    """The tab's lock and its agent turns, and how an action that finds them taken is answered.

    ``notify(title, body, colour, seconds)`` sends a notification; ``say(text)`` shows a line
    under the status at once; ``closed()`` says the tab has gone.
    """

    def __init__(self, notify: Callable[[str, str, str, float], None], say: Callable[[str], None],
                 closed: Callable[[], bool]) -> None:
        self.lock = TabLock()
        self.turns = AgentTurns(self.lock)
        self._notify, self._say, self._closed = notify, say, closed

    def take(self) -> bool:
        """Take the lock without waiting; False (the page told why) when a move is playing out, an
        agent's turn runs, or the tab has closed. A callback viser queued before the tab went
        away may still run: it must not start anything (a physics process would have no owner)."""
        if self._closed():
            return False
        if not self.turns.running and self.lock.acquire(blocking=False):
            if self._closed():  # closed while we waited for the lock
                self.lock.release()
                return False
            return True
        if self.turns.stopping:
            self._notify("Please wait", "The agent's turn is stopping; try again in a moment.", "yellow", 3)
        elif self.lock.locked():
            self._notify("Please wait", "A move is still playing out; try again when it has finished.", "yellow", 3)
        else:  # between the tries of the agent's turn
            self._notify("Please wait", "The agent is playing its turn; try again when it has moved.", "yellow", 3)
        return False

    def take_after_turn(self, action: str) -> bool:
        """For New game, Undo and Mode: stop the agent's turn if one runs (the page is told at once),
        then take the lock; else take it as :meth:`take` does. False (the page told why) when the
        tab is not free in time."""
        if not self.turns.running:
            return self.take()
        self._say(f"Stopping the agent's turn for {action}…")
        if not self.turns.stop() or not self.lock.acquire(timeout=STOP_WAIT_S):
            self._notify("Please wait", "The agent's turn has not stopped yet; try again.", "yellow", 6)
            return False
        if self._closed():
            self.lock.release()
            return False
        return True
