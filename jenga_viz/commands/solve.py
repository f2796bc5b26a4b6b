"""``jenga-viz solve``: the exact solver from the command line (zwick model).

``--levels 2-30`` (or ``18``, or ``5,10,18``, or a mix such as ``2-5,18``) solves fresh
towers; ``--layout "<layout>"`` solves one position. ``--json`` prints JSON for scripts.
"""

from __future__ import annotations

import argparse
import json
import re

from jenga_viz.solver import analyse, solve_levels
from jenga_viz.tower import Tower

#: Above this the search takes seconds and its memo hundreds of megabytes.
MAX_LEVELS = 300

_RANGE = re.compile(r"^(\d+)(?:-(\d+))?$")


def parse_levels(text: str) -> list[int]:
    """``"2-30"``, ``"18"``, ``"5,10,18"`` or ``"2-5,18"`` -> sorted distinct level counts."""
    found: set[int] = set()
    parts = [p.strip() for p in str(text).split(",")]
    for part in parts:
        m = _RANGE.match(part)
        if not m:
            raise ValueError(f"--levels: {part!r} is not a level count or range: "
                             f"write e.g. 18, 2-30 or 5,10,18")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if lo > hi:
            raise ValueError(f"--levels: range {part!r} runs backwards: write the smaller count first, e.g. {hi}-{lo}")
        if lo < 1:
            raise ValueError(f"--levels: {part!r} includes {lo}: a tower has at least 1 level")
        if hi > MAX_LEVELS:
            raise ValueError(f"--levels: {part!r} goes up to {hi}: the limit is {MAX_LEVELS} levels")
        found.update(range(lo, hi + 1))
    return sorted(found)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--levels", metavar="N|A-B|N,M,...",
                      help="fresh towers to solve: a count (18), a range (2-30) or a comma list (5,10,18)")
    what.add_argument("--layout", metavar="LAYOUT",
                      help="one position in layout notation, top level first, e.g. \"001 111 011 010 101\"")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _fmt_moves(moves: list[tuple[int, int]]) -> str:
    return " ".join(f"({k},{s})" for k, s in moves) if moves else "none"


def run(args: argparse.Namespace) -> int:
    if args.levels is not None:
        results = {n: solve_levels(n) for n in parse_levels(args.levels)}
        if args.json:
            print(json.dumps({str(n): r for n, r in results.items()}))
        else:
            print("levels  max moves  first player")
            for n, r in results.items():
                print(f"{n:>6}  {r['max_moves']:>9}  {'wins' if r['first_player_wins'] else 'loses'}")
        return 0
    if len(args.layout.split()) > MAX_LEVELS:  # a typo, or minutes of solving: refused like --levels
        raise ValueError(f"--layout has {len(args.layout.split())} levels: the solver takes at most {MAX_LEVELS}")
    tower = Tower.from_layout(args.layout, stability="zwick")
    result = analyse(tower)
    if args.json:
        print(json.dumps(result.to_json()))
    else:
        print(f"position:       {tower.layout()}")
        print(f"max moves:      {result.max_moves}")
        print(f"player to move: {'wins' if result.mover_wins else 'loses'}")
        print(f"safe moves:     {_fmt_moves(result.safe_moves)}")
        print(f"longest moves:  {_fmt_moves(result.longest_moves)}")
        print(f"winning moves:  {_fmt_moves(result.winning_moves)}")
    return 0
