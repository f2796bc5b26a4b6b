"""Shared test set-up: slow tests run only when asked for (``-m slow`` or ``RUN_SLOW=1``)."""

from __future__ import annotations

import json
import os
import statistics
from collections import defaultdict
from pathlib import Path

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # One torch (OpenMP) thread per worker process, and for the servers and trainers it starts:
    # with a worker per core and more, two threads each wait for one another by spinning, and a
    # 0.3 s check of a shipped agent took 5-9 s in the parallel suite.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

try:  # the property tests draw the same examples every run: the default suite passes every
    # time or fails every time (HYPOTHESIS_PROFILE=explore draws new ones, for a search)
    from hypothesis import settings

    settings.register_profile("repeatable", derandomize=True, database=None)
    settings.register_profile("explore")
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))
except ImportError:  # pragma: no cover - hypothesis is in the test extra
    pass


#: Seconds each test file took in the default suite (``make test-durations`` rewrites it).
FILE_SECONDS = Path(__file__).with_name("file_seconds.json")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--record-file-seconds", metavar="PATH", default=None,
                     help="write the seconds each test file took (setup, call, teardown) to PATH as JSON")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    longest_files_first(items)
    markexpr = config.getoption("-m") or ""
    if "slow" in markexpr or os.environ.get("RUN_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow or RUN_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def longest_files_first(items: list[pytest.Item]) -> None:
    """Order the test files by the seconds they took last time, longest first, each file's tests
    in their own order. ``make test`` hands whole files to its workers in this order
    (``--dist loadfile --no-loadscope-reorder``): a long file started last would leave the other
    workers idle while it finishes. A file not measured yet counts as the median file."""
    try:
        seconds = json.loads(FILE_SECONDS.read_text())
    except (OSError, ValueError):
        return
    median = statistics.median(seconds.values()) if seconds else 0.0
    position = {id(item): i for i, item in enumerate(items)}
    items.sort(key=lambda item: (-seconds.get(file_of(item.nodeid), median), position[id(item)]))


def file_of(nodeid: str) -> str:
    return nodeid.split("::", 1)[0]


class FileSeconds:
    """``--record-file-seconds``: adds up every report's duration by test file (on xdist's
    controller, which receives every worker's reports)."""

    def __init__(self, path: str) -> None:
        self.path = Path(path)
        self.seconds: dict[str, float] = defaultdict(float)

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        self.seconds[file_of(report.nodeid)] += report.duration

    def pytest_sessionfinish(self) -> None:
        ranked = dict(sorted(((f, round(s, 1)) for f, s in self.seconds.items()), key=lambda fs: -fs[1]))
        tmp = self.path.with_suffix(".tmp")  # whole or not at all: the next run reads it
        tmp.write_text(json.dumps(ranked, indent=1) + "\n")
        tmp.replace(self.path)


def pytest_configure(config: pytest.Config) -> None:
    path = config.getoption("--record-file-seconds")
    if path and not hasattr(config, "workerinput"):  # the controller (or a run without workers)
        config.pluginmanager.register(FileSeconds(path), "file-seconds")


@pytest.fixture
def app_factory():
    """Start real ``JengaApp`` servers on free loopback ports; every one is stopped after the test."""
    from jenga_viz.app.server import start_on_free_port

    apps = []

    def make(**kw):
        app = start_on_free_port(**kw)
        apps.append(app)
        return app

    yield make
    for a in apps:
        a.stop()


@pytest.fixture(scope="session")
def random_positions():
    """``make(count, seed, heights=(6, 19))``: standing positions with a safe move left, from
    games of random legal moves at starting heights drawn from ``range(*heights)``."""
    import numpy as np

    from jenga_viz.tower import Tower

    def make(count: int, seed: int = 0, heights: tuple[int, int] = (6, 19)) -> list[Tower]:
        rng = np.random.default_rng(seed)
        out = []
        while len(out) < count:
            t = Tower.initial(int(rng.integers(*heights)))
            for _ in range(int(rng.integers(0, 60))):
                legal = t.legal_moves()
                nxt = t.play(legal[rng.integers(len(legal))])
                if nxt.is_terminal():
                    break
                t = nxt
            out.append(t)
        return out

    return make
