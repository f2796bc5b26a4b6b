"""``jenga-viz play``: single-player Jenga in the terminal, with typed moves.

Type ``LEVEL SLOT`` (e.g. ``3 1``) to pull that block, ``u`` to undo, ``h`` for help,
``q`` to quit. Bad input is refused with a one-line reason and the game goes on. Reads
plain lines from stdin, so it can be driven by a pipe. The tower is drawn by
:class:`jenga_viz.envs.JengaEnv`'s ``ansi`` rendering; the rules are :class:`Tower`'s.
"""

from __future__ import annotations

import argparse
import sys
from typing import TextIO

from jenga_viz.commands.args import levels_type
from jenga_viz.envs import JengaEnv
from jenga_viz.tower import STABILITY_MODELS, Tower, action_index

HELP = """\
Commands:
  LEVEL SLOT   pull the block at LEVEL (0 = bottom) and SLOT (0, 1 or 2), e.g. "3 1";
               it goes on top. You may pull from any level below the highest full one.
  u            undo the last move
  h            this help
  q            quit
The game ends when the tower falls or when no move would keep it standing."""


#: A terminal can show this many levels; the solver answers at once up to here.
MAX_PLAY_LEVELS = 60


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--levels", type=levels_type(2, MAX_PLAY_LEVELS), default=5,
                        help=f"starting height, 2 to {MAX_PLAY_LEVELS} (default 5; a standard tower is 18)")
    parser.add_argument("--stability", choices=STABILITY_MODELS, default="zwick",
                        help="stability model: zwick (one side block or an empty level topples) "
                             "or com (centre of mass over the support)")
    parser.add_argument("--layout", default=None,
                        help='start from this position, top level first, e.g. "001 111 011 010 101"')


def _parse_move(text: str) -> tuple[int, int] | str:
    """``"3 1"`` / ``"3,1"`` -> (3, 1); otherwise the reason it is not a move."""
    parts = text.replace(",", " ").split()
    if len(parts) != 2:
        return f"{text!r} is not a command: type LEVEL SLOT (e.g. '3 1'), u, h or q"
    try:
        return int(parts[0]), int(parts[1])
    except ValueError:
        return f"{text!r}: level and slot must be whole numbers, e.g. '3 1'"


def _optimum(tower: Tower) -> int | None:
    """The solver's most moves from ``tower``, when the solver is there and models this game."""
    try:
        from jenga_viz.solver import max_moves
        return int(max_moves(tower))
    except (ImportError, AttributeError, ValueError):
        return None


def play(levels: int, stability: str, layout: str | None, stdin: TextIO, out: TextIO) -> int:
    """Run one game reading commands from ``stdin``; returns the number of moves made."""
    env = JengaEnv(levels=levels, stability=stability, render_mode="ansi")
    env.reset(options={"layout": layout} if layout is not None else None)
    start = env.tower
    history: list[tuple[int, int]] = []
    positions: list[Tower] = [start]
    best = _optimum(start)
    out.write(f"Jenga, {len(start.levels)} levels, {stability} model. Type LEVEL SLOT to pull a block, "
              "h for help.\n")
    if best is not None:
        out.write(f"The best possible from here is {best} moves.\n")
    ending = "you quit"
    while True:
        out.write("\n" + env.render())
        out.write("moves: " + (", ".join(f"{k} {s}" for k, s in history) or "none yet") + "\n")
        out.write("move> ")
        out.flush()
        line = stdin.readline()
        if not line:  # end of input: stop as if quitting
            out.write("\n")
            ending = "input ended"
            break
        text = line.strip().lower()
        if not text:
            continue
        if text in ("q", "quit", "exit"):
            break
        if text in ("h", "help", "?"):
            out.write(HELP + "\n")
            continue
        if text in ("u", "undo"):
            if not history:
                out.write("refused: nothing to undo\n")
                continue
            history.pop()
            positions.pop()
            env.reset(options={"layout": positions[-1].layout(), "moves": len(history)})
            out.write("undone\n")
            continue
        move = _parse_move(text)
        if isinstance(move, str):
            out.write(f"refused: {move}\n")
            continue
        why = env.tower.forbidden_reason(move)
        if why is not None:
            out.write(f"refused: {why}\n")
            continue
        _, _, terminated, _, info = env.step(action_index(move, env.h_max))
        history.append(move)
        positions.append(env.tower)
        if terminated:
            out.write("\n" + env.render())
            if info["fell"]:
                ending = f"the tower fell on move {len(history)} ({move[0]} {move[1]}): {info['reason']}"
            else:
                ending = "no move is left that keeps the tower standing"
            break
    out.write(f"Game over: {ending}.\n")
    standing = len(history) - (1 if env.tower.collapsed else 0)
    summary = f"You made {standing} standing move{'s' if standing != 1 else ''}"
    if best is not None:
        summary += f" (the best possible was {best})"
    out.write(summary + ".\n")
    if history:
        out.write("Your moves: " + ", ".join(f"{k} {s}" for k, s in history) + "\n")
    out.flush()
    return len(history)


def run(args: argparse.Namespace) -> int:
    levels = args.levels
    if args.layout is not None:
        given = len(args.layout.split())
        if given > MAX_PLAY_LEVELS:
            raise ValueError(f"--layout has {given} levels: play shows at most {MAX_PLAY_LEVELS}")
        levels = max(levels, given)  # room for the position and the blocks it will grow by
    play(levels, args.stability, args.layout, sys.stdin, sys.stdout)
    return 0
