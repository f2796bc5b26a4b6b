"""Shared test set-up: slow tests run only when asked for (``-m slow`` or ``RUN_SLOW=1``)."""

from __future__ import annotations

import os

import pytest

try:  # the property tests draw the same examples every run: the default suite passes every
    # time or fails every time (HYPOTHESIS_PROFILE=explore draws new ones, for a search)
    from hypothesis import settings

    settings.register_profile("repeatable", derandomize=True, database=None)
    settings.register_profile("explore")
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))
except ImportError:  # pragma: no cover - hypothesis is in the test extra
    pass


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    markexpr = config.getoption("-m") or ""
    if "slow" in markexpr or os.environ.get("RUN_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: run with -m slow or RUN_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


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
