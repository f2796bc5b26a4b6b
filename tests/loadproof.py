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
"""

from __future__ import annotations

import os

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
