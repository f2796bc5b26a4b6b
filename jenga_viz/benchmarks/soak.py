"""``jenga-viz bench soak``: Watch-mode games for minutes with the trainer running.

Runs the web app in this process (``JengaApp`` with ``train=True``, so the background
trainer writes checkpoints and every tab picks each one up) and opens ``--tabs`` tabs
with :class:`jenga_viz.app.probe.Probe` over viser's websocket protocol on 127.0.0.1,
each switched to Mode "Watch" at the highest speed: the agent plays game after game on
its own. For ``--minutes`` it samples, every ``--every`` seconds, this process's
resident memory and thread count and each tab's move counter. Figures:

* ``games``: games finished (a tab's ``Moves: N`` dropping back to 0 is a new game),
  ``moves`` played, trainer checkpoints written and loaded;
* ``memory_mb`` over time, growth from the end of warm-up (the first minute, or the
  first fifth of a shorter run) to the last sample;
* ``pybullet_clients`` (in this process: should stay 0), ``physics_processes`` (the
  pybullet games, each its own child process), ``descendant_processes`` (everything
  below this process in /proc, the forkserver included) and ``threads`` before the app
  starts, while it runs, and after it stops (a leak shows as a count that does not
  come back);
* ``errors``: tracebacks printed by callbacks (viser's thread pool prints them to
  stderr; they are captured), trainer errors, tab disconnects.

In process, so pybullet's table of connections and the app's child processes can be read exactly. Bounded: the
run stops by itself after ``--minutes``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import statistics
import sys
import threading
import time
from typing import Any

from jenga_viz.benchmarks.load import growth_pct
from jenga_viz.benchmarks.procfs import descendants, proc_status, tree_memory
from jenga_viz.benchmarks.rules import machine

_MOVES = re.compile(r"Moves: (\d+)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=10.0, help="how long to run (default 10)")
    parser.add_argument("--tabs", type=int, default=2, help="tabs in Watch mode (default 2)")
    parser.add_argument("--levels", type=int, default=10, help="tower levels (default 10)")
    parser.add_argument("--physics", choices=("pybullet", "rules"), default="pybullet")
    parser.add_argument("--every", type=float, default=5.0, help="seconds between samples (default 5)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")


def pybullet_clients(limit: int = 1024) -> int | None:
    """How many pybullet connections this process holds (pybullet's own table)."""
    try:
        import pybullet as p
    except ImportError:
        return None
    return sum(1 for i in range(limit) if p.getConnectionInfo(physicsClientId=i)["isConnected"])


def _counts() -> dict[str, int | None]:
    from jenga_viz.app.physics_process import live_games

    return {"pybullet_clients": pybullet_clients(), "physics_processes": live_games(),
            "descendant_processes": len(descendants(os.getpid())), "threads": threading.active_count()}


class _Tee(io.TextIOBase):
    """stderr that also keeps a copy (viser prints callback tracebacks there)."""

    def __init__(self, inner) -> None:
        self.inner, self.buf, self.lock = inner, [], threading.Lock()

    def write(self, s: str) -> int:
        with self.lock:
            self.buf.append(s)
        return self.inner.write(s)

    def flush(self) -> None:
        self.inner.flush()

    def text(self) -> str:
        with self.lock:
            return "".join(self.buf)


def _sample_tabs(app: Any, probes: list[Any], minutes: float,
                 every: float) -> tuple[list[dict[str, Any]], list[int], list[int], list[str]]:
    """Every ``every`` seconds for ``minutes``: each tab's games (a Moves count that went down is a
    new game), and this process's memory and threads. Returns (samples, games per tab, moves
    in each tab's finished games, errors)."""
    tabs = len(probes)
    samples: list[dict[str, Any]] = []
    games, last_moves, moves_total = [0] * tabs, [0] * tabs, [0] * tabs
    errors: list[str] = []
    t0 = time.perf_counter()
    deadline = t0 + minutes * 60
    while True:
        now = time.perf_counter()
        for i, p in enumerate(probes):
            m = _MOVES.search(p.status())
            n = int(m.group(1)) if m else last_moves[i]
            if n < last_moves[i]:
                games[i] += 1
                moves_total[i] += last_moves[i]
            last_moves[i] = n
            with p._lock:  # keep the probe's memory flat over a long run
                p.received.clear()
            if not p._thread.is_alive():
                errors.append(f"tab {i} disconnected")
        st = proc_status_self()
        trainer = app.trainer
        samples.append({"t": round(now - t0, 1), "rss_mb": round(st.get("VmRSS", 0) / 1024, 1),
                        "tree_pss_mb": tree_memory(os.getpid())["pss_mb"],
                        "threads": st.get("Threads"), "games": sum(games),
                        "checkpoints": trainer.checkpoints if trainer else None})
        if now >= deadline:
            return samples, games, moves_total, errors
        time.sleep(min(every, max(0.0, deadline - now)))


def _memory(samples: list[dict[str, Any]], minutes: float) -> dict[str, Any]:
    """This process's memory, and with its physics processes (PSS: shared pages counted once),
    after the warm-up (the trainer's replay buffer and the first physics worlds fill the first minute)."""
    warm_t = min(60.0, 0.2 * minutes * 60)
    warm = next((x for x in samples if x["t"] >= warm_t), samples[-1]) if samples else {}
    last = samples[-1] if samples else {}
    growth = growth_pct(warm.get("rss_mb"), last.get("rss_mb"))
    return {
        "memory_mb": {"first": samples[0]["rss_mb"] if samples else None, "after_warmup": warm.get("rss_mb"),
                      "warmup_s": warm.get("t"),
                      "end": last.get("rss_mb"), "growth_pct": round(growth, 1) if growth is not None else None,
                      "max": max((s["rss_mb"] for s in samples), default=None),
                      "median": statistics.median(s["rss_mb"] for s in samples) if samples else None},
        "tree_pss_mb": {"first": samples[0]["tree_pss_mb"] if samples else None,
                        "after_warmup": warm.get("tree_pss_mb"), "end": last.get("tree_pss_mb"),
                        "growth_pct": growth_pct(warm.get("tree_pss_mb"), last.get("tree_pss_mb")),
                        "max": max((s["tree_pss_mb"] for s in samples), default=None)},
    }


def measure(minutes: float, tabs: int = 2, levels: int = 10, physics: str = "pybullet",
            every: float = 5.0) -> dict[str, Any]:
    if not 0 < minutes <= 24 * 60:
        raise ValueError(f"--minutes {minutes}: choose more than 0 and at most 1440")
    if not 1 <= tabs <= 20:
        raise ValueError(f"--tabs {tabs}: choose 1 to 20")
    if not 0.1 <= every <= 3600:
        raise ValueError(f"--every {every}: choose 0.1 to 3600 seconds between samples")
    from jenga_viz.app.probe import Probe
    from jenga_viz.app.server import start_on_free_port

    info = machine()
    before = {**_counts(), "os_threads": proc_status_self().get("Threads")}
    tee = _Tee(sys.stderr)
    # viser prints its banner on stdout: keep stdout for the report (--json).
    with contextlib.redirect_stderr(tee), contextlib.redirect_stdout(sys.stderr):
        app = start_on_free_port(levels=levels, train=True, physics=physics, physics_cap=max(tabs, 1))
        probes: list[Probe] = []
        try:
            for _ in range(tabs):
                p = Probe("127.0.0.1", app.config.port, timeout=60)
                p.wait_until(lambda p=p: "Blocks:" in p.status(), 60)
                p.set_value("GuiSliderMessage", "Speed", 4.0)
                p.set_value("GuiDropdownMessage", "Mode", "Watch")
                probes.append(p)
            running = _counts()
            samples, games, moves_total, errors = _sample_tabs(app, probes, minutes, every)
            trainer = app.trainer
            trainer_state = {"checkpoints": trainer.checkpoints if trainer else None,
                             "status": trainer.status if trainer else None,
                             "error": trainer.error if trainer else None,
                             "agent": app.agents.get().label}
        finally:
            for p in probes:
                p.close()
            time.sleep(1.0)  # let the server see the disconnects
            app.stop()
    time.sleep(1.0)
    after = {**_counts(), "os_threads": proc_status_self().get("Threads"),
             "thread_names": sorted({t.name.rstrip("0123456789_-") for t in threading.enumerate()})}
    err_text = tee.text()
    tracebacks = [b.strip().splitlines()[-1] for b in err_text.split("Traceback (most recent call last):")[1:]
                  if b.strip()]
    games_total = sum(games)
    return {
        "minutes": minutes, "tabs": tabs, "levels": levels, "physics": physics,
        "games": games_total, "games_per_tab": games, "moves_in_finished_games": sum(moves_total),
        "mean_moves_per_game": round(sum(moves_total) / games_total, 1) if games_total else None,
        "trainer": trainer_state,
        **_memory(samples, minutes),
        "memory_over_time": samples[:: max(1, len(samples) // 20)] + ([samples[-1]] if samples else []),
        **{key: {"before": before[key], "running": running[key], "after": after[key]}
           for key in ("pybullet_clients", "physics_processes", "descendant_processes")},
        "threads": {"before": before["threads"], "running": running["threads"], "after": after["threads"],
                    "os_before": before["os_threads"], "os_after": after["os_threads"],
                    "names_after": after["thread_names"]},
        "errors": {"tracebacks": len(tracebacks), "traceback_lines": sorted(set(tracebacks))[:10],
                   "trainer_error": trainer_state["error"], "tab_errors": sorted(set(errors))},
        "machine": info,
    }


def proc_status_self() -> dict[str, int]:
    return proc_status(os.getpid())


def run(args: argparse.Namespace) -> int:
    r = measure(args.minutes, args.tabs, args.levels, args.physics, args.every)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"jenga-viz bench soak: {r['tabs']} Watch tabs, {r['levels']} levels, {r['physics']}, "
          f"{r['minutes']} min, trainer on ({r['machine']['nproc']} cores, {r['machine']['cpu_model']})")
    print(f"  games {r['games']} (per tab {r['games_per_tab']}), mean moves/game {r['mean_moves_per_game']}")
    print(f"  trainer: {r['trainer']['checkpoints']} checkpoints; {r['trainer']['status']}")
    m = r["memory_mb"]
    print(f"  memory {m['first']} MB at start, {m['after_warmup']} after warm-up, {m['end']} at end "
          f"(growth {m['growth_pct']}%), max {m['max']}")
    t = r["tree_pss_mb"]
    print(f"  with the physics processes (PSS): {t['first']} MB at start, {t['after_warmup']} after warm-up, "
          f"{t['end']} at end (growth {t['growth_pct']}%), max {t['max']}")
    print(f"  pybullet clients in process {r['pybullet_clients']}; physics processes {r['physics_processes']}; "
          f"all child processes {r['descendant_processes']}")
    print(f"  threads {r['threads']['before']} -> "
          f"{r['threads']['running']} -> {r['threads']['after']}")
    print(f"  errors {r['errors']}")
    return 0
