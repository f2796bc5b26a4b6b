"""``jenga-viz bench serve``: how the web app feels from a tab.

Starts ``jenga-viz serve`` as its own process (so its CPU time is its own) and drives
it with :class:`jenga_viz.app.probe.Probe`, a client speaking viser's websocket
protocol the way the page does. Figures:

* ``click_to_first_pose_ms``: from sending a block click to the arrival of the first
  pose update of that move (goal <= 100 ms), over ``--moves`` safe moves;
* ``fps``: pose-update windows received per second while blocks move (the page
  draws each window as one frame; goal >= 30). The headline is the fall's, when
  every block moves; during an ordinary move a frame in which nothing moved by more
  than 0.05 mm sends nothing, so ``move_fps`` counts only frames with motion;
* ``fall``: a toppling move: frames streamed, their rate, and the server's CPU time
  (user + system, from /proc, with its physics processes') per frame while the fall
  plays out;
* ``q_overlay_ms``: from ticking "Q-values" to the first repaint (or, without a
  trained agent, to the panel saying so);
* ``blocks_per_frame``: pose messages per frame (blocks at rest are not sent).

Medians are reported, with every sample. Tracks which body is where by replaying the
rules' placement, as the server does.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

from jenga_viz.benchmarks.load import ServerProcess
from jenga_viz.benchmarks.procfs import tree_cpu_seconds
from jenga_viz.commands.args import EXTRACT_METAVAR, seed_type, extract_type

POSE = ("SetPositionMessage", "SetOrientationMessage")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--levels", type=int, default=18, help="tower levels (default 18)")
    parser.add_argument("--physics", choices=("pybullet", "rules"), default="pybullet",
                        help="engine the served game uses (default pybullet)")
    parser.add_argument("--extract", type=extract_type, metavar=EXTRACT_METAVAR, default="teleport")
    parser.add_argument("--moves", type=int, default=8, help="safe moves to time (default 8)")
    parser.add_argument("--seed", type=seed_type(), default=0, help="seed for choosing moves (default 0)")


def _median(xs: list[float]) -> float | None:
    return round(statistics.median(xs), 2) if xs else None


def _windows(received, since: int, until: int | None = None) -> list[tuple[float, int]]:
    """(arrival time, blocks updated) of each received window carrying pose updates."""
    by_time: dict[float, set] = {}
    for r in received[since:until]:
        if r.message["type"] in POSE:
            by_time.setdefault(r.at, set()).add(r.message["name"])
    return sorted((t, len(names)) for t, names in by_time.items())


def _stream_fps(windows: list[tuple[float, int]]) -> float | None:
    """Frame rate from the median gap between consecutive pose windows (robust to the
    pauses where nothing moved, so nothing was sent)."""
    if len(windows) < 3:
        return None
    gaps = [b[0] - a[0] for a, b in zip(windows, windows[1:])]
    gap = statistics.median(gaps)
    return 1.0 / gap if gap > 0 else None


class _Tab:
    """A Probe tab on the benchmark's server that plays moves and times what comes back."""

    def __init__(self, p: Any, server: Any, levels: int) -> None:
        from jenga_viz.app.geometry import tower_slots
        from jenga_viz.tower import Tower

        self.p, self.server, self.levels = p, server, levels
        self.tower = Tower.initial(levels)
        self.slots = tower_slots(self.tower)  # body i -> (level, slot), as the server's backends number them
        self.moves = 0

    def new_game(self) -> None:
        from jenga_viz.app.geometry import tower_slots
        from jenga_viz.tower import Tower

        self.p.press("New game")
        self.p.wait_until(lambda: "Moves: 0" in self.p.status(), 30)
        self.tower, self.moves = Tower.initial(self.levels), 0
        self.slots = tower_slots(self.tower)

    def play(self, move) -> tuple[float, list[tuple[float, int]], float, bool]:
        """Click ``move``'s block: (ms to the first pose update, the pose windows, the server tree's
        CPU seconds, whether the page says the tower fell)."""
        from jenga_viz.app.backends import placement

        p = self.p
        body = self.slots.index(move)
        mark = p.mark()
        cpu0 = tree_cpu_seconds(self.server.pid)
        t0 = time.perf_counter()
        p.click_node(f"/tower/block_{body}")
        _, first = p.wait_for(lambda r: r.message["type"] in POSE, 20, mark)
        latency = (first.at - t0) * 1e3
        p.wait_until(lambda: f"Moves: {self.moves + 1}" in p.status(), 60)
        end = p.mark()
        # Quiet: no pose update for 0.5 s (a fall may go on after the status says so).
        while True:
            time.sleep(0.5)
            if not any(r.message["type"] in POSE for r in p.received[end:]):
                break
            end = p.mark()
        cpu = tree_cpu_seconds(self.server.pid) - cpu0
        self.moves += 1
        self.slots[body] = placement(self.tower)
        self.tower = self.tower.play(move)
        return latency, _windows(p.received, mark, end), cpu, "fell" in p.status() or "toppled" in p.status()

    def q_overlay_ms(self) -> tuple[float, str]:
        """Tick Q-values and wait for the first repaint (or the "no agent" text): (ms, which it was)."""
        p = self.p
        mark = p.mark()
        t0 = time.perf_counter()
        p.set_value("GuiCheckboxMessage", "Q-values", True)
        _, r = p.wait_for(lambda r: (r.message["type"] == "SceneNodeUpdateMessage" and "color" in r.message["updates"])
                          or (r.message["type"] == "GuiUpdateMessage" and "Q-values:" in str(r.message["updates"])),
                          20, mark)
        p.set_value("GuiCheckboxMessage", "Q-values", False)
        time.sleep(0.3)
        return (r.at - t0) * 1e3, "repaint" if r.message["type"] == "SceneNodeUpdateMessage" else "no-agent notice"


def _safe_moves(tab: _Tab, moves: int, rng: Any) -> tuple[list[float], list[float], list[int]]:
    """``moves`` random safe moves (above level 0): click latencies, frame rates, blocks per frame."""
    latencies, fps, per_frame = [], [], []
    for _ in range(moves):
        safe = [m for m in tab.tower.safe_moves() if m[0] >= 1]
        if not safe:
            break
        lat, wins, _, fell = tab.play(rng.choice(safe))
        latencies.append(lat)
        f = _stream_fps(wins)
        if f is not None:
            fps.append(f)
        per_frame += [n for _, n in wins]
        if fell:  # the simulation disagreed with the rules model; start again
            tab.new_game()
    return latencies, fps, per_frame


def _fall(tab: _Tab, rng: Any) -> dict[str, Any]:
    """A pull the rules say topples the tower: its frames, frame rate and CPU per frame."""
    toppling = [m for m in tab.tower.legal_moves() if tab.tower.play(m).collapsed and m[0] >= 1]
    if not toppling:
        return {}
    lat, wins, cpu, fell = tab.play(rng.choice(toppling))
    frames = len(wins)
    return {"move_latency_ms": round(lat, 2), "frames": frames, "fps": _rounded(_stream_fps(wins)),
            "server_cpu_ms_per_frame": round(cpu * 1e3 / frames, 2) if frames else None,
            "server_cpu_s": round(cpu, 3), "toppled_in_page": fell}


def run(args: argparse.Namespace) -> int:
    import random

    from jenga_viz.app.probe import Probe
    from jenga_viz.benchmarks.rules import machine

    if args.moves < 1:
        raise ValueError("--moves must be >= 1")
    server = ServerProcess(["--levels", str(args.levels), "--physics", args.physics, "--extract", args.extract],
                           start_timeout=60)
    rng = random.Random(args.seed)
    try:
        with Probe("127.0.0.1", server.port) as p:
            p.wait_until(lambda: "Blocks:" in p.status(), 60)
            agent = next((t for t in p.markdown() if t.startswith("**Agent:**")), "")
            tab = _Tab(p, server, args.levels)
            latencies, fps, per_frame = _safe_moves(tab, args.moves, rng)
            q_ms, q_kind = tab.q_overlay_ms()
            fall = _fall(tab, rng)
    finally:
        server.stop()

    result = {
        "benchmark": "serve",
        "physics": args.physics, "extract": args.extract, "levels": args.levels,
        "agent": agent.replace("**Agent:** ", "").split("\n")[0],
        "client": "jenga_viz.app.probe (viser websocket protocol), same machine",
        "click_to_first_pose_ms": {"median": _median(latencies), "max": _rounded(max(latencies, default=None)),
                                   "samples": [round(x, 2) for x in latencies], "goal": 100},
        "fps": {"fall": fall.get("fps"), "goal": 30},
        "move_fps": {"median": _median(fps), "samples": [round(x, 1) for x in fps],
                     "note": "windows with motion per second; frames without motion send nothing"},
        "blocks_per_frame": {"median": _median([float(n) for n in per_frame]),
                             "of": args.levels * 3},
        "q_overlay_ms": {"value": round(q_ms, 2), "kind": q_kind},
        "fall": fall,
        "machine": machine(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print(result, args.levels)
    return 0


def _print(result: dict[str, Any], levels: int) -> None:
    c, f, fall = result["click_to_first_pose_ms"], result["move_fps"], result["fall"]
    print(f"click -> first pose update: median {c['median']} ms (max {c['max']}; goal <= 100)")
    print(f"frames/s with motion during ordinary moves: median {f['median']}")
    print(f"blocks sent per frame: median {result['blocks_per_frame']['median']} of {levels * 3}")
    print(f"Q overlay: {result['q_overlay_ms']['value']} ms ({result['q_overlay_ms']['kind']})")
    if fall:
        print(f"fall: {fall['frames']} frames at {fall['fps']} fps, server CPU {fall['server_cpu_ms_per_frame']} ms/frame")


def _rounded(x: float | None) -> float | None:
    return None if x is None else round(x, 2)
