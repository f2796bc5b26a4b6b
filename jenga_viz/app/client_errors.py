"""One short line, rate-limited, for each malformed message a client sends.

viser drops a websocket message it cannot decode (not msgpack, no known type, missing
fields) by letting the connection's handler fail, and ``websockets`` logs that with a
full traceback; a GUI update whose value does not convert fails in an asyncio task,
which asyncio logs the same way. Each is ~15 lines of someone else's stack, so a hostile
page could fill the server's log with a loop. :class:`ClientErrorFilter`, installed on
those two loggers, lets the first record of each exception type through whole (so a real
server bug, which would look the same, is still seen with its stack), turns the later ones
into one line naming the error, lets at most ``burst`` through per ``window`` seconds,
and says how many it held back. Tracebacks from the app's own callbacks are printed
elsewhere (viser's thread pool) and are left alone.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

#: The loggers that report a client's malformed traffic, and how to recognise it.
_SOURCES = {
    "websockets.server": ("connection handler failed",),
    "asyncio": ("Task exception was never retrieved",),
}


class ClientErrorFilter(logging.Filter):
    """Shortens and rate-limits log records about malformed client messages."""

    def __init__(self, burst: int = 5, window: float = 60.0, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.burst, self.window, self._clock = burst, window, clock
        self._lock = threading.Lock()
        self._window_start = -float("inf")
        self._in_window = 0
        self.held_back = 0  #: records dropped since the last one let through
        self._seen: set[str] = set()  #: exception types already shown with their stack

    @staticmethod
    def _about_a_client(record: logging.LogRecord) -> bool:
        starts = _SOURCES.get(record.name)
        if not starts:
            return False
        text = record.getMessage()
        if record.name == "asyncio" and "_handle_incoming_message" not in text:
            return False  # some other task's failure: not ours to hide
        return text.startswith(starts)

    def filter(self, record: logging.LogRecord) -> bool:
        if not self._about_a_client(record):
            return True
        with self._lock:
            now = self._clock()
            if now - self._window_start >= self.window:
                self._window_start, self._in_window = now, 0
            self._in_window += 1
            if self._in_window > self.burst:
                self.held_back += 1
                return False
            held, self.held_back = self.held_back, 0
            exc = record.exc_info[1] if record.exc_info else None
            kind = type(exc).__name__ if exc is not None else ""
            first = kind not in self._seen
            self._seen.add(kind)
        if first:
            with self._lock:
                self.held_back += held  # still to be reported on the next short line
            return True  # the whole record, stack and all, once per kind of error
        what = f"{type(exc).__name__}: {str(exc)[:120]}" if exc is not None else "no detail"
        note = f"; {held} more like it not shown" if held else ""
        record.msg = f"jenga-viz serve: dropped a malformed message from a client ({what}){note}"
        record.args = ()
        record.exc_info = record.exc_text = None
        record.stack_info = None
        return True


_installed: ClientErrorFilter | None = None
_install_lock = threading.Lock()


def install(burst: int = 5, window: float = 60.0) -> ClientErrorFilter:
    """Put one shared :class:`ClientErrorFilter` on the loggers that report client garbage (once)."""
    global _installed
    with _install_lock:
        if _installed is None:
            _installed = ClientErrorFilter(burst, window)
            for name in _SOURCES:
                logging.getLogger(name).addFilter(_installed)
        return _installed
