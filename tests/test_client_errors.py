"""ClientErrorFilter: malformed client traffic becomes one short, rate-limited log line."""

from __future__ import annotations

import logging
import sys

from jenga_viz.app.client_errors import ClientErrorFilter


def record(name: str, msg: str, exc: BaseException | None = None) -> logging.LogRecord:
    exc_info = (type(exc), exc, None) if exc is not None else None
    return logging.LogRecord(name, logging.ERROR, __file__, 1, msg, (), exc_info)


def test_the_first_of_a_kind_keeps_its_stack_later_ones_become_one_line() -> None:
    f = ClientErrorFilter(burst=5, window=60.0, clock=lambda: 0.0)
    first = record("websockets.server", "connection handler failed", KeyError("type"))
    assert f.filter(first)
    assert first.getMessage() == "connection handler failed" and first.exc_info is not None  # shown whole
    r = record("websockets.server", "connection handler failed", KeyError("uuid"))
    assert f.filter(r)
    assert r.getMessage() == "jenga-viz serve: dropped a malformed message from a client (KeyError: 'uuid')"
    assert r.exc_info is None  # no traceback printed


def test_at_most_burst_per_window_then_a_count_of_what_was_held_back() -> None:
    now = [0.0]
    f = ClientErrorFilter(burst=3, window=60.0, clock=lambda: now[0])
    shown = [f.filter(record("websockets.server", "connection handler failed", ValueError("x"))) for _ in range(10)]
    assert shown == [True] * 3 + [False] * 7  # the first whole, two short lines, then nothing
    now[0] = 61.0  # the next window
    r = record("websockets.server", "connection handler failed", ValueError("y"))
    assert f.filter(r)
    assert r.getMessage().endswith("; 7 more like it not shown")


def test_other_records_pass_untouched() -> None:
    f = ClientErrorFilter(burst=0, window=60.0, clock=lambda: 0.0)
    try:
        raise RuntimeError("ours")
    except RuntimeError:
        exc_info = sys.exc_info()
    mine = logging.LogRecord("jenga_viz", logging.ERROR, __file__, 1, "trainer failed", (), exc_info)
    other_task = record("asyncio", "Task exception was never retrieved\nfuture: <Task coro=<something_else()>>",
                        RuntimeError("x"))
    for r in (mine, other_task, record("websockets.server", "server listening on 127.0.0.1:8080")):
        msg = r.getMessage()
        assert f.filter(r) and r.getMessage() == msg
    assert mine.exc_info is exc_info
