"""Shared test set-up: slow tests run only when asked for (``-m slow`` or ``RUN_SLOW=1``)."""

from __future__ import annotations

import os

import pytest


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
    from jenga_viz.app.server import AppConfig, JengaApp, free_port

    apps = []

    def make(**kw):
        app = JengaApp(AppConfig(port=free_port(), **kw)).start()
        apps.append(app)
        return app

    yield make
    for a in apps:
        a.stop()
