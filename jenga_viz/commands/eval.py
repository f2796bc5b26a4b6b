"""``jenga-viz eval``: play an agent greedily and measure it with the exact solver.

Solo (default): the agent's greedy game against the solver's optimum; without
``--checkpoint`` the shipped checkpoint for the height; ``--levels`` takes one height or a
list/range (``3-18``) to evaluate each shipped agent in turn.

Versus: the two-player agent against ``--opponent`` (``random``, ``random_safe``,
``solver`` from positions it calls winning for the agent, ``dqn``): games won and the
value kept; ``--report`` prints the per-height table of ``docs/versus.md``; with
``--physics pybullet`` pybullet decides every fall.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from jenga_viz.commands.args import EXTRACT_METAVAR, check_careful, extract_type, seed_type


#: More games than this is a typo (greedy rules games repeat; a pybullet game takes seconds).
MAX_GAMES = 10_000

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mode", choices=("solo", "versus"), default="solo",
                        help="solo: the agent vs the optimum (default); versus: the two-player agent vs an opponent")
    parser.add_argument("--opponent", choices=("random", "random_safe", "solver", "dqn"), default=None,
                        help="versus: the opponent (default random; solver games start from positions it calls "
                             "winning for the agent)")
    parser.add_argument("--games", type=int, default=None, help="versus: games to play (default 100; per height "
                                                                 "with --report or --physics pybullet)")
    parser.add_argument("--start", choices=("initial", "random", "winning"), default=None,
                        help="solo: initial (the fresh tower, default) or random (random reachable positions, each "
                             "against the solver's optimum from there); versus: starting positions (default: winning "
                             "against the solver, random against dqn, else the fresh tower)")
    parser.add_argument("--report", action="store_true",
                        help="versus: the per-height table (value kept, games won against random and the solver)")
    parser.add_argument("--positions", type=int, default=None,
                        help="solo --start random: positions per height (default 500); versus --report: positions per "
                             "height (default 100)")
    parser.add_argument("--levels", required=True, help="tower height, or a range such as 3-18")
    parser.add_argument("--checkpoint", type=Path, default=None, help="checkpoint (default: the shipped one)")
    parser.add_argument("--physics", choices=("rules", "pybullet"), default="rules")
    parser.add_argument("--extract", type=extract_type, metavar=EXTRACT_METAVAR, default=None,
                        help="solo, pybullet: how blocks come out (default teleport; push: a slow push, careful "
                             "unless --no-careful; tap: a quick push at 2 m/s; feel: a careful push, and a tap when it "
                             "stops)")
    parser.add_argument("--careful", action=argparse.BooleanOptionalAction, default=None,
                        help="solo, push: stop a push when the tower answers, and try the next choice (default on)")
    parser.add_argument("--checked", action="store_true",
                        help="solo, pybullet: play the best move that the physics preview says stands")
    parser.add_argument("--episodes", type=int, default=None,
                        help="solo: games to play (default 1; greedy play on the rules is deterministic; pybullet "
                             "varies by seed)")
    parser.add_argument("--seed", type=seed_type(), default=0, help="first pybullet seed (solo), evaluator seed (versus)")
    parser.add_argument("--json", action="store_true", help="print JSON")


def _versus(args: argparse.Namespace, heights: list[int]) -> int:
    from jenga_viz.agent.api import Agent
    from jenga_viz.agent.matches import (
        check_levels,
        evaluate_versus,
        evaluate_versus_physics,
        versus_table,
        versus_table_markdown,
    )

    check_levels(heights)
    agent = Agent.load(args.checkpoint, kind="versus") if args.checkpoint else Agent.load(kind="versus")
    if args.report:
        table = versus_table(games=args.games, positions=args.positions, levels=heights, seed=args.seed, agent=agent)
        print(json.dumps(table) if args.json else versus_table_markdown(table))
        return 0
    if args.physics == "pybullet":
        res = evaluate_versus_physics(heights, args.opponent, games=args.games, seed=args.seed, agent=agent)
        print(json.dumps(res) if args.json else
              f"versus {args.opponent} on pybullet, levels {heights[0]}-{heights[-1]}: won {res['wins']}/{res['games']}")
        return 0
    res = evaluate_versus(heights, args.opponent, games=args.games, seed=args.seed, start=args.start, agent=agent)
    if args.json:
        print(json.dumps(res))
    else:
        vk = res["value_kept_rate"]
        print(f"versus {args.opponent} ({res['start']} positions, levels {heights[0]}-{heights[-1]}): "
              f"won {res['wins']}/{res['games']} (agent first in {res['first_player_games']}); value kept "
              f"{'n/a' if vk is None else f'{100 * vk:.1f}%'} over {res['value_positions']} winning positions")
    return 0


def _game_progress(levels: int, episodes: int, extract: str):
    """A per-game progress line on stderr (stdout stays clean for --json): pybullet games take minutes."""
    start = time.perf_counter()

    def report(index: int, seed: int, game: dict) -> None:
        end = "collapsed" if game["collapsed"] else ("stuck" if game.get("stuck") else "stood")
        pushes = f"{game['abandoned']} abandoned pushes, " if extract == "push" else ""
        pushes += f"{game['tapped']} felt tight and tapped, " if extract == "feel" else ""
        print(f"[{levels} levels] game {index + 1}/{episodes} (seed {seed}): {game['moves']} moves, {end}; "
              f"{pushes}{game['overruled']} overruled, largest displacement of "
              f"another block {game['max_displacement_mm']:.1f} mm ({time.perf_counter() - start:.0f} s)",
              file=sys.stderr, flush=True)

    return report


#: Options of one mode only, with their defaults (None on the command line = not given).
SOLO_ONLY = {"extract": "teleport", "careful": None, "checked": False, "episodes": 1}
VERSUS_ONLY = {"opponent": "random", "games": 100, "report": False}
#: Random positions per height that ``--start random`` plays in solo mode by default.
SOLO_POSITIONS = 500


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _check_solo_start(args: argparse.Namespace) -> None:
    """Solo ``--start``: the fresh tower (default) or random reachable positions (rules engine only)."""
    if args.start == "winning":
        raise ValueError("--start winning is a versus notion (positions the solver calls winning for the player to "
                         "move): solo takes --start initial or --start random")
    if args.start != "random":
        if args.positions is not None:
            raise ValueError("--positions is for --start random (solo) or --report (versus): add one, or leave it out")
        return
    stray = [_flag(n) for n in ("extract", "careful", "episodes") if getattr(args, n) is not None]
    stray += ["--checked"] * bool(args.checked) + ["--physics pybullet"] * (args.physics == "pybullet")
    if stray:
        raise ValueError(f"{', '.join(stray)} {'is' if len(stray) == 1 else 'are'} not for --start random (random "
                         "positions are played on the rules engine and judged by the solver): leave "
                         f"{'it' if len(stray) == 1 else 'them'} out")
    if args.positions is None:
        args.positions = SOLO_POSITIONS


def _check_options(args: argparse.Namespace) -> None:
    """Refuse options the chosen mode would ignore, then fill in the defaults of the rest."""
    switches = {"checked", "report"}  # store_true: given when True (--no-careful is a given False)
    given = {name for name in {**SOLO_ONLY, **VERSUS_ONLY}
             if (getattr(args, name) is True if name in switches else getattr(args, name) is not None)}
    other, mine = (VERSUS_ONLY, SOLO_ONLY) if args.mode == "solo" else (SOLO_ONLY, VERSUS_ONLY)
    stray = sorted(_flag(n) for n in given & set(other))
    if stray:
        raise ValueError(f"{', '.join(stray)} {'is' if len(stray) == 1 else 'are'} not for --mode {args.mode}: "
                         f"leave {'it' if len(stray) == 1 else 'them'} out, or use --mode "
                         f"{'versus' if args.mode == 'solo' else 'solo'}")
    if args.mode == "solo":
        _check_solo_start(args)
    if args.mode == "versus":
        if args.positions is None and args.report:
            args.positions = 100
        if args.positions is not None and not args.report:
            raise ValueError("--positions is for --report (the per-height table): add --report or leave it out")
        for name in ("opponent", "start"):
            if args.report and getattr(args, name) is not None:
                raise ValueError(f"{_flag(name)} is not for --report (the table plays random and solver "
                                 "opponents from its own positions): leave it out")
        for name in ("report", "start"):
            if getattr(args, name) not in (None, False) and args.physics == "pybullet":
                raise ValueError(f"{_flag(name)} is for the rules engine: leave it out with --physics pybullet")
    if args.mode == "solo":
        check_careful(args.extract, args.careful)
    for name, default in mine.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    counts = ("games", "positions") if args.mode == "versus" else ("episodes", "positions")
    for name in counts:
        if getattr(args, name) is not None and not 1 <= getattr(args, name) <= MAX_GAMES:
            raise ValueError(f"{_flag(name)} must be from 1 to {MAX_GAMES}, got {getattr(args, name)}")


def _solo_random(args: argparse.Namespace, heights: list[int], paths: list[Path]) -> int:
    """``--start random``: each agent from random reachable positions against the solver."""
    from jenga_viz.agent.api import Agent
    from jenga_viz.agent.evaluate import evaluate_random_starts

    results = []
    for levels, path in zip(heights, paths):
        agent = Agent.load(path, levels=levels, kind="solo")
        res = evaluate_random_starts(agent, levels, args.positions, args.seed)
        res["checkpoint"] = str(path)
        if not args.json:
            print(f"{levels:2d} levels, {res['positions']} random positions (seed {res['seed']}): optimal from "
                  f"{100 * res['optimal_share']:.1f}%, mean shortfall {res['mean_shortfall']:.3f} moves, worst "
                  f"{res['worst_shortfall']}; collapse rate {res['collapse_rate']:.2f} [rules, solver]", flush=True)
        del res["shortfalls"]  # per-position detail is for the API, not the report
        results.append(res)
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results))
    return 0


def run(args: argparse.Namespace) -> int:
    from jenga_viz.commands.solve import parse_levels

    _check_options(args)
    heights = parse_levels(args.levels)
    if args.mode == "versus":
        return _versus(args, heights)
    from jenga_viz.agent.api import Agent, default_checkpoint
    from jenga_viz.agent.evaluate import evaluate

    if args.checkpoint is not None and len(heights) > 1:
        raise ValueError("--checkpoint names one agent: give a single --levels with it")
    paths = [args.checkpoint or default_checkpoint(levels) for levels in heights]  # every height checked first
    if args.start == "random":
        return _solo_random(args, heights, paths)
    results = []
    for levels, path in zip(heights, paths):
        agent = Agent.load(path, levels=levels, kind="solo")
        res = evaluate(agent, levels, episodes=args.episodes, physics=args.physics, seed=args.seed,
                       extract=args.extract, careful=args.careful, checked=args.checked,
                       on_game=_game_progress(levels, args.episodes, args.extract) if args.physics == "pybullet" else None)
        res["checkpoint"] = str(path)
        results.append(res)
        if not args.json:
            print(f"{levels:2d} levels: mean {res['mean_moves']:.1f}, max {res['max_moves']}, min {res['min_moves']} "
                  f"moves (optimum {res['optimum']}); collapse rate {res['collapse_rate']:.2f}; "
                  f"optimal moves {100 * res['optimal_move_rate']:.1f}% [{args.physics}, {args.episodes} games]"
                  + (f"; {res['extract']}{' careful' if res['careful'] else ''}{', checked' if res['checked'] else ''}"
                     + (f": abandoned pushes {res['abandoned']:.1f}/game," if res["extract"] == "push" else
                        f": felt tight and tapped {res['tapped']:.1f}/game," if res["extract"] == "feel" else ":")
                     + f" largest displacement of another block {res['max_displacement_mm']:.1f} mm"
                     if args.physics == "pybullet" else ""))
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results))
    return 0
