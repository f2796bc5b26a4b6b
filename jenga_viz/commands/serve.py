"""``jenga-viz serve``: the web app - a live 3D tower to play, with the agent beside you."""

from __future__ import annotations

import argparse
import ctypes
import sys
import threading
from pathlib import Path

from jenga_viz.commands.args import EXTRACT_METAVAR, bounded_int, extract_type

#: glibc's mallopt(M_ARENA_MAX, 2): viser's and pybullet's many threads otherwise each keep a
#: malloc arena, and a server under load grew 36-72 % in memory over a minute (bench load);
#: with two arenas the growth stayed under 10 %.
_M_ARENA_MAX = -8
SWITCH_INTERVAL_S = 0.0005


def _limit_malloc_arenas() -> None:
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL("libc.so.6").mallopt(_M_ARENA_MAX, 2)
        except (OSError, AttributeError):
            pass  # not glibc: nothing to tune


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--levels", type=int, default=18, help="starting levels of a new game, 3-18 (default 18)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 for everyone)")
    parser.add_argument("--port", type=bounded_int("port", 1, 65535), default=8080, help="port to listen on (default 8080)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="agent checkpoint to load (default: the shipped one for --levels, if any)")
    parser.add_argument("--train", action=argparse.BooleanOptionalAction, default=False,
                        help="train a DQN in the background and load each new checkpoint (default: off)")
    parser.add_argument("--train-physics", choices=("rules", "pybullet"), default=None,
                        help="what --train learns on (and the page's first choice for Start training): the rules "
                             "engine, in a thread (default), or pybullet, in a child process, validated on pybullet games")
    parser.add_argument("--train-dir", type=Path, default=None,
                        help="folder for the trainer's checkpoint and metrics, with --train or the page's Start "
                             "training (default: a new temporary folder)")
    parser.add_argument("--physics", choices=("pybullet", "rules"), default="pybullet",
                        help="pybullet simulates the tower; rules shows the rules engine's view (default pybullet)")
    parser.add_argument("--extract", type=extract_type, metavar=EXTRACT_METAVAR, default="teleport",
                        help="how a pulled block leaves the tower in the simulation (default teleport)")
    parser.add_argument("--physics-cap", type=bounded_int("physics-cap", 0, 64), default=4,
                        help="most tabs with a pybullet game at once; later tabs get the rules engine (default 4)")


def run(args: argparse.Namespace) -> int:
    from jenga_viz.app.server import AppConfig, JengaApp

    if args.train_dir is not None:  # checked now, not when the page's Start training is pressed
        from jenga_viz.app.training import prepare_out_dir

        prepare_out_dir(args.train_dir)
    _limit_malloc_arenas()
    # Hand the interpreter lock round every 0.5 ms, not 5: pybullet stepping and scene updates
    # in physics tabs otherwise keep the websocket loop waiting. bench load, 20 tabs, same quiet
    # machine: click -> update p50/p99 169/1432 ms at 5 ms, 57/437 ms at 0.5 ms.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    app = JengaApp(AppConfig(levels=args.levels, host=args.host, port=args.port, checkpoint=args.checkpoint,
                             train=args.train, train_dir=args.train_dir,
                             train_physics=args.train_physics or "rules", physics=args.physics, extract=args.extract,
                             physics_cap=args.physics_cap))
    app.start()
    print(f"jenga-viz serve: open {app.url} in a browser (Ctrl-C to stop)", flush=True)
    print(f"jenga-viz serve: agent: {app.agents.get().label}", flush=True)
    if app.trainer is not None:
        print(f"jenga-viz serve: training writes {app.trainer.out}", flush=True)
    try:
        threading.Event().wait()
    finally:
        app.stop()
    return 0
