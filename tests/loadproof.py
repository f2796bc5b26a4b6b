"""What lets a test pass on a busy machine (``make test-busy``), shared by the test modules.

* :data:`TRAIN_AT_NORMAL_PRIORITY`: training options for a test that waits for the background
  trainer's checkpoints. The page's trainer runs at the lowest priority by design (niceness
  +10, or SCHED_IDLE on pybullet), so with every core busy it may never get to run.
* :func:`latency_limit`: a promise such as "the page answers within a second" holds on an idle
  machine (``jenga-viz bench load`` measures it, README); with every core busy the server gets
  its share of the CPU only, so the limit a test allows grows with the load average per core.
* :data:`SETUP_WAIT`: how long a test waits for a step it only needs done (a typed value applied,
  a mode switched) before it checks anything; no promise of speed, so it is generous: on a busy
  machine such a message can queue behind a pybullet tower being built.
* :func:`wait_for_work`: a wait for a low-priority process's result, measured in the CPU seconds
  that process got rather than in wall seconds (at SCHED_IDLE it runs only when nothing else wants
  the CPU, so on a busy machine a wall-clock limit fails it for other people's work).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

from jenga_viz.benchmarks.procfs import tree_cpu_seconds

TRAIN_AT_NORMAL_PRIORITY: tuple[tuple[str, int], ...] = (("nice", 0),)
SETUP_WAIT: float = 30.0


def load_factor() -> float:
    """Runnable processes per core over the last minute, at least 1 (1 on an idle machine)."""
    try:
        load = os.getloadavg()[0]
    except OSError:  # pragma: no cover - not on Linux
        return 1.0
    return max(1.0, load / (os.cpu_count() or 1))


def latency_limit(seconds: float) -> float:
    """``seconds`` on an idle machine, stretched by :func:`load_factor` on a busy one."""
    return seconds * load_factor()


def wait_for_work(condition: Callable[[], bool], pid: Callable[[], int | None], cpu_seconds: float, what: str,
                  wall_cap: float = 900.0) -> None:
    """Poll ``condition`` until it holds; fail once process ``pid()`` (and its descendants) has had
    ``cpu_seconds`` of CPU since the wait began without it, or after ``wall_cap`` wall seconds (a
    process starved that long, or one that hangs asleep)."""
    start_wall = time.monotonic()
    start_cpu: float | None = None
    used = 0.0
    while not condition():
        who = pid()
        if who is not None:
            try:
                now = tree_cpu_seconds(who)
            except OSError:  # it exited: the condition must hold now or never
                now = None
            if now is not None:
                start_cpu = now if start_cpu is None else start_cpu
                used = now - start_cpu
        if used > cpu_seconds:
            raise AssertionError(f"no {what} after {used:.0f} CPU seconds of its process")
        if time.monotonic() - start_wall > wall_cap:
            raise AssertionError(f"no {what} after {wall_cap:.0f} s ({used:.0f} CPU seconds of its process)")
        time.sleep(0.05)
