"""The ``jenga-viz`` command.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; they are imported only when chosen, so ``jenga-viz solve`` does
not pay for torch or pybullet. Errors meant for people (``ValueError``, ``OSError``)
become one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("jenga_viz.commands.serve", "run the web app (viser)"),
    "play": ("jenga_viz.commands.play", "play in the terminal with typed moves"),
    "solve": ("jenga_viz.commands.solve", "exact solver: optimum and winner"),
    "train": ("jenga_viz.commands.train", "train a DQN agent headless"),
    "eval": ("jenga_viz.commands.eval", "evaluate an agent against the optimum"),
    "ablate": ("jenga_viz.commands.ablate", "reproduce the seed's Table 1 and Figures 6/7"),
    "bench": ("jenga_viz.commands.bench", "benchmarks: rules, physics, train, serve, load, soak"),
}


class UsageError(ValueError):
    """A command line argparse refused; printed as one line."""


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad command line raises instead of printing a usage block."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{message} (see {self.prog} --help)")


def _build_parser(chosen: str | None) -> argparse.ArgumentParser:
    parser = _Parser(prog="jenga-viz", description="A Jenga AI playground.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    chosen = chosen if chosen in COMMANDS else None
    prefix = f"jenga-viz {chosen}" if chosen else "jenga-viz"
    try:
        parser = _build_parser(chosen)
        try:
            args = parser.parse_args(argv)
        except UsageError as exc:
            # Extra words are refused by the top-level parser: point at the subcommand's help.
            if chosen and str(exc).startswith("unrecognized arguments"):
                raise UsageError(str(exc).replace("(see jenga-viz --help)", f"(see jenga-viz {chosen} --help)")) from None
            raise
        if getattr(args, "target", None):  # bench: name the benchmark too
            prefix = f"{prefix} {args.target}"
        module = importlib.import_module(COMMANDS[args.command][0])
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("jenga-viz: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:
        message = " ".join(str(exc).split())  # one line, whatever the exception held
        print(f"{prefix}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
