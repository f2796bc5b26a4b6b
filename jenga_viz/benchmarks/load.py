"""``jenga-viz bench load``: many concurrent tabs against one ``jenga-viz serve``.

Starts ``jenga-viz serve`` as its own process on 127.0.0.1 (so its CPU time and memory
are its own), then opens ``--clients`` tabs with :class:`jenga_viz.app.probe.Probe`,
each a real websocket client speaking viser's protocol. For ``--seconds`` every tab,
in its own thread, repeatedly does one of:

* click a **legal** block (the lowest block on screen: level 0 is always takeable);
* click a **forbidden** block (the highest: the top level never is);
* press **"Agent move"**;

waits for the move to finish (the status panel's ``Moves: N``), thinks for a random
0.2-1.0 s and goes again; a finished game is restarted with "New game". Figures:

* ``latency_ms``: from sending the click/press to the first message that answers it
  (a pose update of the tower, a status update, or the refusal notification), p50/p99
  overall and per action; ``agent_move_starts``: from pressing "Agent move" to the first
  pose update of its move (after the physics check, in pybullet games);
* ``server``: CPU (percent of one core, from /proc) and resident memory at start (all
  tabs connected) and end, memory growth in percent, thread count, and whether the
  server printed any traceback (``server_exceptions``);
* ``tree``: the same for the server together with its physics processes (every pybullet
  game runs in a child process): CPU, and memory as PSS so shared pages count once;
* ``errors``: actions with no answer within 15 s, disconnects.

Goals (issue 7): p99 <= 250 ms, memory growth <= 10 %, zero server exceptions.
Loopback only; every loop is bounded by the deadline and stops by itself.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from jenga_viz.app.server import PORT_IN_USE, free_port
from jenga_viz.benchmarks.procfs import proc_cpu_seconds, proc_status, tree_cpu_seconds, tree_memory
from jenga_viz.benchmarks.rules import machine
from jenga_viz.commands.args import seed_type

#: Messages that show a tab the tower moved or its panel changed.
_ANSWERS = ("SetPositionMessage", "SetOrientationMessage", "SceneNodeUpdateMessage", "GuiUpdateMessage",
            "NotificationShowMessage")
_GAME_OVER = ("fell", "toppled", "No legal move", "No safe move", "no legal move")
_MOVES = re.compile(r"Moves: (\d+)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clients", type=int, default=20, help="concurrent tabs (default 20)")
    parser.add_argument("--seconds", type=float, default=60.0, help="how long the tabs play (default 60)")
    parser.add_argument("--levels", type=int, default=18, help="tower levels each tab plays (default 18)")
    parser.add_argument("--physics", choices=("pybullet", "rules"), default="pybullet",
                        help="what the server offers (default pybullet; tabs past the cap get the rules engine)")
    parser.add_argument("--physics-cap", type=int, default=4, help="the server's cap on physics games (default 4)")
    parser.add_argument("--train", action="store_true",
                        help="the server also trains a DQN in the background (serve --train)")
    parser.add_argument("--train-physics", choices=("rules", "pybullet"), default="rules",
                        help="with --train: what the trainer learns on (serve --train-physics; pybullet runs it "
                             "in a child process)")
    parser.add_argument("--seed", type=seed_type(), default=0)
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")


# --- the server process ------------------------------------------------------------

class ServerProcess:
    """``jenga-viz serve`` in a subprocess, on loopback; its stdout and stderr kept in files.

    ``host=None`` leaves ``--host`` out, so the server binds its own default (tests check
    that default is loopback). Used by ``bench load``, ``bench serve`` and the tests.
    """

    def __init__(self, args: list[str], start_timeout: float = 120.0, host: str | None = "127.0.0.1",
                 attempts: int = 5) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="jenga-bench-")
        self.err_path = Path(self._dir.name) / "serve.err"
        self.out_path = Path(self._dir.name) / "serve.out"
        host_args = ["--host", host] if host is not None else []
        # free_port() only says a port was free a moment ago: one taken before the server
        # binds it is refused (exit 2), and another is tried.
        for attempt in range(attempts):
            self.port = free_port()
            self._out = open(self.out_path, "w")
            self._err = open(self.err_path, "w")
            self.proc = subprocess.Popen([sys.executable, "-m", "jenga_viz.cli", "serve", *host_args,
                                          "--port", str(self.port), *args], stdout=self._out, stderr=self._err,
                                         stdin=subprocess.DEVNULL)
            deadline = time.monotonic() + start_timeout
            while "open http" not in self.out_path.read_text():
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    self.stop()
                    if PORT_IN_USE in self.stderr() and attempt < attempts - 1:
                        break
                    raise ValueError(f"jenga-viz serve did not start: {self.stderr()[-500:]}")
                time.sleep(0.2)
            else:
                return

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def tracebacks(self) -> list[str]:
        """Tracebacks the server printed, each as its last line (the exception)."""
        found = []
        for block in self.stderr().split("Traceback (most recent call last):")[1:]:
            # The exception line: the first one after the stack that is not a frame or source line.
            lines = [ln for ln in block.strip().splitlines()
                     if ln and not ln.startswith(" ") and not ln.lstrip().startswith("File \"")]
            found.append(lines[0] if lines else "?")
        return found

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._out.close()
        self._err.close()


class Sampler(threading.Thread):
    """Samples a process tree's CPU and memory (the server and its physics processes) once a period."""

    def __init__(self, pid: int, period: float = 1.0) -> None:
        super().__init__(daemon=True, name="sampler")
        self.pid, self.period = pid, period
        self.samples: list[dict[str, float]] = []
        self._halt = threading.Event()
        self.t0 = time.perf_counter()

    def run(self) -> None:
        last_own, last_tree = proc_cpu_seconds(self.pid), tree_cpu_seconds(self.pid)
        last_t = time.perf_counter()
        while not self._halt.wait(self.period):
            try:
                own, cpu = proc_cpu_seconds(self.pid), tree_cpu_seconds(self.pid)
                st, tree = proc_status(self.pid), tree_memory(self.pid)
            except (OSError, ValueError):
                return
            now = time.perf_counter()
            dt = now - last_t
            self.samples.append({"t": round(now - self.t0, 2), "cpu_pct": 100 * (own - last_own) / dt,
                                 "tree_cpu_pct": 100 * (cpu - last_tree) / dt,
                                 "rss_mb": st.get("VmRSS", 0) / 1024, "threads": st.get("Threads", 0),
                                 "tree_pss_mb": tree["pss_mb"], "processes": tree["processes"]})
            last_own, last_tree, last_t = own, cpu, now

    def stop(self) -> None:
        self._halt.set()
        self.join(5)


# --- one tab -----------------------------------------------------------------------

def _make_probe_class():
    from jenga_viz.app.probe import Probe

    class LoadProbe(Probe):
        """A Probe that also tracks where each block is (to find the lowest and highest)."""

        def __init__(self, *a: Any, **kw: Any) -> None:
            self.z: dict[str, float] = {}
            super().__init__(*a, **kw)

        def _absorb(self, m: dict) -> None:
            super()._absorb(m)
            name = str(m.get("name", ""))
            if name.startswith("/tower/block_"):
                t = m.get("type")
                if t == "SetPositionMessage":
                    self.z[name] = float(m["position"][2])
                elif t == "RemoveSceneNodeMessage":
                    self.z.pop(name, None)
                elif t == "MeshMessage" and "position" in (m.get("props") or {}):
                    self.z[name] = float(m["props"]["position"][2])

        def lowest_and_highest(self) -> tuple[str, str] | None:
            with self._lock:
                if len(self.z) < 2:
                    return None
                ranked = sorted(self.z, key=self.z.get)
                return ranked[0], ranked[-1]

        def moves(self) -> int | None:
            m = _MOVES.search(self.status())
            return int(m.group(1)) if m else None

        def forget(self) -> None:
            """Drop received messages already looked at (the bench runs long; keep memory flat)."""
            with self._lock:
                self.received.clear()

    return LoadProbe


@dataclass
class TabStats:
    latency_ms: dict[str, list[float]] = field(default_factory=lambda: {"legal": [], "forbidden": [], "agent": []})
    #: "Agent move" press -> the first pose update of its move (the move itself, after the physics check)
    agent_move_starts_ms: list[float] = field(default_factory=list)
    actions: int = 0
    moves_made: int = 0
    refusals: int = 0           #: forbidden clicks answered with a notification
    busy: int = 0               #: "a move is still playing out"
    new_games: int = 0
    timeouts: int = 0
    errors: list[str] = field(default_factory=list)


def _refused_busy(r) -> bool:
    """The tab's answer to a press while its last action still held it."""
    return r.message.get("type") == "NotificationShowMessage" and r.message["props"].get("title") == "Please wait"


def _answer(since: int):
    def pred(r) -> bool:
        t = r.message.get("type")
        if t not in _ANSWERS:
            return False
        if t in ("SetPositionMessage", "SetOrientationMessage", "SceneNodeUpdateMessage"):
            return str(r.message.get("name", "")).startswith("/tower/")
        return True
    return pred


def _moved():
    """A pose update of a tower block: the move itself has begun."""
    def pred(r) -> bool:
        return (r.message.get("type") in ("SetPositionMessage", "SetOrientationMessage")
                and str(r.message.get("name", "")).startswith("/tower/"))
    return pred


def _tab(probe_cls, port: int, deadline: dict[str, float], seed: int, stats: TabStats, ready: threading.Barrier) -> None:
    rng = random.Random(seed)
    p = None
    try:
        p = probe_cls("127.0.0.1", port, timeout=60)
        p.wait_until(lambda: "Blocks:" in p.status() and p.lowest_and_highest() is not None, 60)
        p.set_value("GuiSliderMessage", "Speed", 4.0)  # short animations: more actions per minute
        try:
            ready.wait(120)
        except threading.BrokenBarrierError:
            pass
        while time.perf_counter() < deadline["t"]:
            status = p.status()
            if any(w in status for w in _GAME_OVER):
                # The page says the game is over a moment before the move that ended it lets go
                # of the tab; a New game pressed in that moment is refused ("Please wait") and is
                # pressed again (waiting 30 s for a game that never comes would end the tab).
                fresh = lambda: p.moves() == 0 and not any(w in p.status() for w in _GAME_OVER)  # noqa: E731
                give_up = time.perf_counter() + 30
                while not fresh():
                    p.forget()
                    mark = p.mark()
                    p.press("New game")
                    p.wait_for(lambda r: fresh() or _refused_busy(r), max(give_up - time.perf_counter(), 0.1), mark)
                stats.new_games += 1
                time.sleep(0.3)
                continue
            ends = p.lowest_and_highest()
            if ends is None:
                time.sleep(0.1)
                continue
            kind = rng.choices(("legal", "forbidden", "agent"), weights=(2, 1, 1))[0]
            before = p.moves() or 0
            p.forget()
            mark = p.mark()
            t0 = time.perf_counter()
            if kind == "agent":
                p.press("Agent move")
            else:
                p.click_node(ends[0] if kind == "legal" else ends[1])
            try:
                _, r = p.wait_for(_answer(mark), 15, mark)
            except TimeoutError:
                stats.timeouts += 1
                continue
            stats.actions += 1
            stats.latency_ms[kind].append((r.at - t0) * 1000)
            if kind == "forbidden":
                stats.refusals += r.message.get("type") == "NotificationShowMessage"
            elif _refused_busy(r):
                stats.busy += 1  # answered at once: the last move had not let go of the tab yet
            else:
                if kind == "agent":
                    try:
                        _, first_pose = p.wait_for(_moved(), 15, mark)
                        stats.agent_move_starts_ms.append((first_pose.at - t0) * 1000)
                    except TimeoutError:
                        pass  # a refused or abandoned move moves no block; the status still counts it
                try:  # the move plays out; wait until the status counts it (or says the tab was busy)
                    p.wait_until(lambda: (p.moves() or 0) > before or any(w in p.status() for w in _GAME_OVER), 30)
                    stats.moves_made += 1
                except TimeoutError:
                    stats.busy += 1
            time.sleep(rng.uniform(0.2, 1.0))
    except Exception as exc:  # a disconnect or a dead server is a result, not a crash of the bench
        stats.errors.append(f"{type(exc).__name__}: {exc}")
    finally:
        if p is not None:
            p.close()


# --- the benchmark -----------------------------------------------------------------

def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, int(round(q / 100 * (len(xs) - 1)))))
    return round(xs[k], 1)


def _lat(xs: list[float]) -> dict[str, Any]:
    return {"n": len(xs), "p50": _pct(xs, 50), "p99": _pct(xs, 99), "max": round(max(xs), 1) if xs else None,
            "mean": round(statistics.fmean(xs), 1) if xs else None}


def growth_pct(start: float | None, end: float | None) -> float | None:
    """How much ``end`` grew over ``start``, in percent (None without both)."""
    return round(100 * (end - start) / start, 1) if start and end else None


def _drive(clients: int, seconds: float, server: "ServerProcess", seed: int) -> dict[str, Any]:
    """Open the tabs, let them play until the deadline, and read the server at the deadline (while
    every tab is still open) and once they have gone: the raw readings :func:`measure` reports."""
    probe_cls = _make_probe_class()
    r: dict[str, Any] = {"idle": proc_status(server.pid)}
    sampler = Sampler(server.pid)
    stats = [TabStats() for _ in range(clients)]
    ready = threading.Barrier(clients + 1)
    deadline_box = {"t": time.perf_counter() + 10**6}
    threads = [threading.Thread(target=_tab, args=(probe_cls, server.port, deadline_box, seed * 1000 + i, stats[i],
                                                   ready), daemon=True, name=f"tab-{i}") for i in range(clients)]
    # Deadline fixed once every tab is connected (connecting 20 tabs takes a while).
    t_connect = time.perf_counter()
    for th in threads:
        th.start()
    try:
        ready.wait(180)
    except threading.BrokenBarrierError:
        pass
    r["connect_s"] = time.perf_counter() - t_connect
    r["start"], r["start_tree"] = proc_status(server.pid), tree_memory(server.pid)
    cpu0, tree_cpu0, t0 = proc_cpu_seconds(server.pid), tree_cpu_seconds(server.pid), time.perf_counter()
    sampler.t0 = time.perf_counter()
    sampler.start()
    deadline = time.perf_counter() + seconds
    deadline_box["t"] = deadline  # the tabs read it on every turn of their loop
    time.sleep(max(0.0, deadline - time.perf_counter()))
    # "End" is read at the deadline, while every tab is still open (and its physics
    # process running), so start and end describe the same set of games.
    alive = server.alive()
    r["end"] = proc_status(server.pid) if alive else {}
    r["end_tree"] = tree_memory(server.pid) if alive else {}
    r["cpu"] = (proc_cpu_seconds(server.pid) - cpu0) if alive else None
    r["tree_cpu"] = (tree_cpu_seconds(server.pid) - tree_cpu0) if alive else None
    r["elapsed"] = time.perf_counter() - t0
    sampler.stop()
    for th in threads:
        th.join(60)
    r["alive"] = alive and server.alive()
    # Memory once every tab has gone: what the server keeps (a leak) vs what it was holding for them.
    time.sleep(5.0)
    r["after"] = proc_status(server.pid) if server.alive() else {}
    r["after_tree"] = tree_memory(server.pid) if server.alive() else {}
    r["tracebacks"] = server.tracebacks()
    r["log"] = None
    if r["tracebacks"]:  # keep the evidence: the server's temporary folder goes with it
        fd, r["log"] = tempfile.mkstemp(prefix="jenga-bench-load-", suffix=".log")
        with os.fdopen(fd, "w") as fh:
            fh.write(server.stderr())
    r["stats"], r["samples"] = stats, sampler.samples
    return r


def _mean_pct(samples: list[dict[str, Any]], key: str) -> float | None:
    return round(statistics.fmean(s[key] for s in samples), 1) if samples else None


def _server_figures(r: dict[str, Any]) -> dict[str, Any]:
    """The server process alone: memory, threads, CPU, exceptions."""
    samples, start, end, after = r["samples"], r["start"], r["end"], r["after"]
    head, tail = samples[: max(1, len(samples) // 10)], samples[-max(1, len(samples) // 10):]
    start_rss, end_rss = start.get("VmRSS", 0) / 1024, end.get("VmRSS", 0) / 1024
    return {
        "alive_at_end": r["alive"],
        "rss_mb_idle": round(r["idle"].get("VmRSS", 0) / 1024, 1),
        "rss_mb_start": round(start_rss, 1), "rss_mb_end": round(end_rss, 1),
        "rss_growth_pct": growth_pct(start_rss, end_rss),
        "rss_mb_after_tabs_closed": round(after.get("VmRSS", 0) / 1024, 1),
        "rss_mb_peak": round(max((x["rss_mb"] for x in samples), default=0.0), 1),
        # RSS swings by +-100 MB while tabs stream moves: the last quarter's median is steadier than one sample.
        "rss_mb_median_last_quarter": round(statistics.median(x["rss_mb"] for x in samples[-max(1, len(samples) // 4):]), 1)
        if samples else None,
        "threads_start": start.get("Threads"), "threads_end": end.get("Threads"),
        "cpu_pct_mean": round(100 * r["cpu"] / r["elapsed"], 1) if r["cpu"] is not None else None,
        "cpu_pct_first_10pct": _mean_pct(head, "cpu_pct"),
        "cpu_pct_last_10pct": _mean_pct(tail, "cpu_pct"),
        "server_exceptions": len(r["tracebacks"]), "exception_lines": sorted(set(r["tracebacks"]))[:10],
        "server_log": r["log"],
    }


def _tree_figures(r: dict[str, Any]) -> dict[str, Any]:
    """The server with its physics processes (each pybullet game is a child process)."""
    samples, start_tree, end_tree, after_tree = r["samples"], r["start_tree"], r["end_tree"], r["after_tree"]
    head, tail = samples[: max(1, len(samples) // 10)], samples[-max(1, len(samples) // 10):]
    start_pss, end_pss = start_tree.get("pss_mb", 0.0), end_tree.get("pss_mb", 0.0)
    return {
        "processes_start": start_tree.get("processes"), "processes_end": end_tree.get("processes"),
        "processes_after_tabs_closed": after_tree.get("processes"),
        "pss_mb_start": start_pss, "pss_mb_end": end_pss,
        "pss_growth_pct": growth_pct(start_pss, end_pss),
        "pss_mb_after_tabs_closed": after_tree.get("pss_mb"),
        "pss_mb_peak": round(max((x["tree_pss_mb"] for x in samples), default=0.0), 1),
        "cpu_pct_mean": round(100 * r["tree_cpu"] / r["elapsed"], 1) if r["tree_cpu"] is not None else None,
        "cpu_pct_first_10pct": _mean_pct(head, "tree_cpu_pct"),
        "cpu_pct_last_10pct": _mean_pct(tail, "tree_cpu_pct"),
    }


def measure(clients: int, seconds: float, server_args: list[str], seed: int = 0) -> dict[str, Any]:
    """Run the load; returns the figures (see the module docstring)."""
    if clients < 1 or clients > 200:
        raise ValueError(f"--clients {clients}: choose 1 to 200")
    if not 1 <= seconds <= 3600:
        raise ValueError(f"--seconds {seconds}: choose 1 to 3600")
    info = machine()
    server = ServerProcess(server_args)
    try:
        r = _drive(clients, seconds, server, seed)
    finally:
        server.stop()
    stats, samples = r["stats"], r["samples"]
    all_lat = [x for s in stats for v in s.latency_ms.values() for x in v]
    errors = [e for s in stats for e in s.errors]
    result = {
        "clients": clients, "seconds": seconds, "server_args": server_args, "connect_s": round(r["connect_s"], 1),
        "actions": sum(s.actions for s in stats), "moves_made": sum(s.moves_made for s in stats),
        "refusals": sum(s.refusals for s in stats), "new_games": sum(s.new_games for s in stats),
        "latency_ms": {"all": _lat(all_lat), **{k: _lat([x for s in stats for x in s.latency_ms[k]])
                                              for k in ("legal", "forbidden", "agent")},
                       "agent_move_starts": _lat([x for s in stats for x in s.agent_move_starts_ms])},
        "server": _server_figures(r),
        "tree": _tree_figures(r),
        "errors": {"timeouts": sum(s.timeouts for s in stats), "busy_refusals": sum(s.busy for s in stats),
                   "tab_errors": len(errors), "tab_error_lines": sorted(set(errors))[:10]},
        "memory_over_time": [{"t": s["t"], "rss_mb": round(s["rss_mb"], 1), "tree_pss_mb": s["tree_pss_mb"],
                              "processes": s["processes"], "cpu_pct": round(s["cpu_pct"], 1),
                              "tree_cpu_pct": round(s["tree_cpu_pct"], 1)}
                             for s in samples[:: max(1, len(samples) // 12)]],
        "machine": info,
    }
    lat99 = result["latency_ms"]["all"]["p99"]
    result["goals"] = {
        "p99_le_250ms": lat99 is not None and lat99 <= 250,
        # Memory of everything the server runs: its own and its physics processes' (PSS).
        "memory_growth_le_10pct": result["tree"]["pss_growth_pct"] is not None
        and result["tree"]["pss_growth_pct"] <= 10,
        "zero_server_exceptions": r["alive"] and not r["tracebacks"],
    }
    return result


def run(args: argparse.Namespace) -> int:
    server_args = ["--levels", str(args.levels), "--physics", args.physics, "--physics-cap", str(args.physics_cap)]
    if args.train:
        server_args += ["--train", "--train-physics", args.train_physics]
    r = measure(args.clients, args.seconds, server_args, args.seed)
    if args.json:
        print(json.dumps(r))
        return 0
    lat, srv, err = r["latency_ms"], r["server"], r["errors"]
    print(f"jenga-viz bench load: {r['clients']} tabs for {r['seconds']:.0f} s on {r['machine']['nproc']} cores "
          f"({r['machine']['cpu_model']}), server {' '.join(r['server_args'])}")
    print(f"  actions {r['actions']} (moves {r['moves_made']}, refusals {r['refusals']}, new games {r['new_games']})")
    for k in ("all", "legal", "forbidden", "agent"):
        v = lat[k]
        print(f"  click -> update {k:>9}: p50 {v['p50']} ms  p99 {v['p99']} ms  max {v['max']} ms  (n={v['n']})")
    v = lat["agent_move_starts"]
    print(f"  Agent move -> its first block pose: p50 {v['p50']} ms  p99 {v['p99']} ms  max {v['max']} ms  (n={v['n']})")
    print(f"  server CPU {srv['cpu_pct_mean']}% of a core (first 10% {srv['cpu_pct_first_10pct']}%, "
          f"last 10% {srv['cpu_pct_last_10pct']}%); RSS {srv['rss_mb_start']} -> {srv['rss_mb_end']} MB "
          f"({srv['rss_growth_pct']}%); threads {srv['threads_start']} -> {srv['threads_end']}")
    tree = r["tree"]
    print(f"  with its child processes ({tree['processes_start']} in all: the server, multiprocessing's forkserver "
          f"and resource tracker, the physics games): CPU {tree['cpu_pct_mean']}% of a core; "
          f"PSS {tree['pss_mb_start']} -> {tree['pss_mb_end']} MB ({tree['pss_growth_pct']}%)")
    print(f"  server exceptions {srv['server_exceptions']}; timeouts {err['timeouts']}; tab errors {err['tab_errors']}")
    print(f"  goals: {r['goals']}")
    return 0
