"""The hardening benchmarks still run and report what docs/hardening.md quotes (tiny runs).

Not a speed test: the figures come from the full runs (``jenga-viz bench load
--clients 20 --seconds 60``, ``jenga-viz bench soak --minutes 10``); this only guards
that the commands work and their JSON carries the fields the README reads.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(240)


def bench(*args: str) -> dict:
    done = subprocess.run([sys.executable, "-m", "jenga_viz.cli", "bench", *args, "--json"], capture_output=True,
                          text=True, timeout=200)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_bench_load_drives_real_tabs_and_reports_latency_memory_and_exceptions() -> None:
    r = bench("load", "--clients", "2", "--seconds", "4", "--physics", "rules", "--levels", "5")
    assert r["clients"] == 2 and r["actions"] > 0
    lat = r["latency_ms"]["all"]
    assert lat["n"] == r["actions"] and 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    srv = r["server"]
    assert srv["alive_at_end"] and srv["server_exceptions"] == 0
    assert srv["rss_mb_start"] > 0 and srv["rss_mb_end"] > 0 and srv["cpu_pct_mean"] is not None
    assert set(r["goals"]) == {"p99_le_250ms", "memory_growth_le_10pct", "zero_server_exceptions"}
    assert r["errors"]["tab_errors"] == 0


def test_bench_load_refuses_absurd_arguments(capsys) -> None:
    from jenga_viz.cli import main

    assert main(["bench", "load", "--clients", "0", "--seconds", "1"]) == 2
    assert "--clients 0" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_soak_plays_watch_games_and_counts_clients_and_threads() -> None:
    r = bench("soak", "--minutes", "0.4", "--tabs", "1", "--levels", "4", "--every", "2")
    assert r["games"] >= 1
    assert r["pybullet_clients"]["after"] == r["pybullet_clients"]["before"]
    # The tab's pybullet game ran in its own process, and that process is gone afterwards.
    assert r["physics_processes"] == {"before": 0, "running": 1, "after": 0}
    # What stays is multiprocessing's forkserver (and resource tracker), kept for the next game.
    assert r["descendant_processes"]["after"] <= r["descendant_processes"]["before"] + 2
    assert r["tree_pss_mb"]["end"] > 0
    assert r["threads"]["after"] == r["threads"]["before"]
    assert r["errors"]["tracebacks"] == 0 and r["errors"]["tab_errors"] == []
