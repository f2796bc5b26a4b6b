"""``jenga-viz bench TARGET``: dispatch to ``jenga_viz.benchmarks.<target>``."""

from __future__ import annotations

import argparse
import importlib

TARGETS = {
    "rules": "single-environment steps/s and batched moves/s",
    "physics": "pybullet move timings and rules-vs-physics agreement",
    "recipes": "every candidate physics recipe against every physics verdict",
    "train": "wall seconds from scratch to an optimal checkpoint",
    "serve": "click-to-update latency, frame rate and overlay latency of the web app",
    "load": "many concurrent websocket clients against the web app",
    "soak": "Watch-mode games with the trainer running, memory over time",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="target", metavar="TARGET")
    sub.required = True
    for name, help_text in TARGETS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        try:
            module = importlib.import_module(f"jenga_viz.benchmarks.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"jenga_viz.benchmarks.{name}":
                raise
            continue
        module.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    try:
        module = importlib.import_module(f"jenga_viz.benchmarks.{args.target}")
    except ModuleNotFoundError as exc:
        if exc.name != f"jenga_viz.benchmarks.{args.target}":
            raise
        raise ValueError(f"benchmark {args.target!r} is not built yet") from None
    return int(module.run(args) or 0)
