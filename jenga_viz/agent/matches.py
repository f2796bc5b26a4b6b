"""Two-player matches: the versus agent against an opponent, on the rules or on pybullet.

Every game ends where :func:`jenga_viz.tower.versus_outcome` says (whoever topples the
tower loses, and so does a player left with only toppling moves); on pybullet the
physics decides whether a move toppled the tower. The solver only *measures*:

* :func:`evaluate_versus` -- games from fresh, random or winning positions against
  ``random`` (uniform legal moves), ``random_safe``, ``solver`` (perfect play) or
  ``dqn`` (the agent itself or another checkpoint); counts wins and the **value kept**:
  over every position the agent faced while winning by the solver's verdict, the share
  of its moves that kept it winning (the move is among ``solver.analyse``'s
  ``winning_moves``);
* :func:`value_kept_on_random_positions` -- the value kept over positions from random games;
* :func:`versus_table` -- both, per starting height (the table in ``docs/versus.md``);
* :func:`evaluate_versus_physics` -- games on pybullet (teleport extraction).
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import torch

from jenga_viz.agent.api import VERSUS_LEVELS, Agent
from jenga_viz.agent.validate import validation_positions
from jenga_viz.tower import Move, Tower, versus_outcome

__all__ = ["OPPONENTS", "STARTS", "check_levels", "evaluate_versus", "value_kept_on_random_positions", "versus_table",
           "play_physics_game", "evaluate_versus_physics", "start_position", "opponent_moves"]

#: Opponents the evaluator knows.
OPPONENTS: tuple[str, ...] = ("random", "random_safe", "solver", "dqn")
#: Starts the evaluator knows.
STARTS: tuple[str, ...] = ("initial", "random", "winning")
#: The starting heights the shipped model was trained on.
TRAINED_LEVELS: tuple[int, ...] = tuple(range(6, 19))


@contextmanager
def _one_torch_thread() -> Iterator[None]:
    """One torch thread while the games are played (small batches; a shared machine), then as before."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def check_levels(levels: int | Iterable[int]) -> list[int]:
    """``levels`` as a list of heights the versus agent plays; ``ValueError`` naming a bad one."""
    heights = [levels] if isinstance(levels, (int, np.integer)) else list(levels)
    out = []
    for n in heights:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise ValueError(f"levels must be whole numbers, got {n!r}")
        if int(n) not in VERSUS_LEVELS:
            raise ValueError(f"levels {n} is outside what the versus model covers: choose "
                             f"{VERSUS_LEVELS.start} to {VERSUS_LEVELS.stop - 1} (trained on 6 to 18)")
        out.append(int(n))
    if not out:
        raise ValueError("give at least one height (levels)")
    return out


def start_position(levels: int, start: str, rng: np.random.Generator) -> Tower:
    """A starting tower: fresh, or after a random number of uniformly random safe moves
    (``"winning"``: one the solver calls winning for the player to move)."""
    from jenga_viz import solver

    if start == "initial":
        return Tower.initial(levels)
    while True:
        t = Tower.initial(levels)
        for _ in range(int(rng.integers(0, 2 * levels + 1))):
            safe = t.safe_moves()
            if not safe:
                break
            t = t.play(safe[rng.integers(len(safe))])
        if not t.has_safe_move():
            continue
        if start == "winning" and not solver.mover_wins(t):
            continue
        return t


def opponent_moves(opponent: str, towers: Sequence[Tower], rng: np.random.Generator,
                   opp_agent: Agent | None) -> list[Move]:
    """The opponent's move in each tower."""
    from jenga_viz import solver

    out: list[Move] = []
    if opponent == "dqn":
        assert opp_agent is not None
        return [m for m in opp_agent.best_moves(towers) if m is not None]
    for t in towers:
        if opponent == "random":
            pick = t.legal_moves()
        elif opponent == "random_safe":
            pick = t.safe_moves() or t.legal_moves()
        else:  # perfect play: a winning move when there is one, else keep the game as long as possible
            a = solver.analyse(t)
            pick = a.winning_moves or a.longest_moves or a.safe_moves or t.legal_moves()
        out.append(pick[rng.integers(len(pick))])
    return out


def _load(agent: Agent | None, checkpoint: str | os.PathLike | None) -> Agent:
    if agent is not None:
        return agent
    return Agent.load(checkpoint, kind="versus") if checkpoint is not None else Agent.load(kind="versus")


def evaluate_versus(levels: int | Iterable[int], opponent: str = "random", games: int = 100,
                    checkpoint: str | os.PathLike | None = None, seed: int = 0, start: str | None = None,
                    opponent_checkpoint: str | os.PathLike | None = None,
                    agent: Agent | None = None, positions: Sequence[Tower] | None = None) -> dict:
    """Play the versus agent (greedy) against ``opponent`` and count.

    ``levels``: one starting height or several (games cycle through them). ``start``:
    ``"initial"`` (a fresh tower; the agent moves first in every other game), ``"random"``
    (after up to ``2 * levels`` random safe moves; alternating first player) or
    ``"winning"`` (like random, but only positions the solver calls winning for the player
    to move, and the agent moves first); by default ``"winning"`` against the solver,
    ``"random"`` against dqn, ``"initial"`` otherwise. ``positions``: explicit starting
    towers instead (cycled over ``games``; the agent moves first).

    Returns ``{"games", "wins", "losses", "first_player_games", "value_kept_rate",
    "value_positions", "per_height", ...}``; the rate is ``None`` when the agent never faced
    a winning position. ``wins`` counts the games whose last move the verdict gave to the agent.
    """
    heights = check_levels(levels)
    if opponent not in OPPONENTS:
        raise ValueError(f"unknown opponent {opponent!r}: choose one of {', '.join(OPPONENTS)}")
    if isinstance(games, bool) or not isinstance(games, int) or games < 1:
        raise ValueError(f"games must be a whole number >= 1, got {games!r}")
    start = start or {"solver": "winning", "dqn": "random"}.get(opponent, "initial")
    if start not in STARTS:
        raise ValueError(f"unknown start {start!r}: choose one of {', '.join(STARTS)}")
    with _one_torch_thread():
        return _evaluate_versus(heights, opponent, games, _load(agent, checkpoint), seed, start,
                                opponent_checkpoint, positions)


def _evaluate_versus(heights: list[int], opponent: str, games: int, agent: Agent, seed: int, start: str,
                     opponent_checkpoint: str | os.PathLike | None, positions: Sequence[Tower] | None) -> dict:
    from jenga_viz import solver

    opp_agent = None
    if opponent == "dqn":
        opp_agent = agent if opponent_checkpoint is None else Agent.load(opponent_checkpoint, kind="versus")
    rng = np.random.default_rng(seed)

    if positions is not None:
        positions = list(positions)
        if not positions or any(not isinstance(t, Tower) or t.collapsed or not t.has_safe_move()
                                for t in positions):
            raise ValueError("positions must be standing Towers with a safe move left")
        towers = [positions[g % len(positions)] for g in range(games)]
        agent_first = [True] * games
        start_levels = [t.initial_levels for t in towers]
        heights = sorted(set(start_levels))
        start = "given"
    else:
        towers = [start_position(heights[g % len(heights)], start, rng) for g in range(games)]
        agent_first = [start == "winning" or g % 2 == 0 for g in range(games)]
        start_levels = [heights[g % len(heights)] for g in range(games)]
    agent_to_move = list(agent_first)
    agent_won: list[bool | None] = [None] * games
    kept = faced = 0
    live = list(range(games))
    while live:
        mine = [g for g in live if agent_to_move[g]]
        theirs = [g for g in live if not agent_to_move[g]]
        moves: dict[int, Move] = {}
        for g, m in zip(mine, agent.best_moves([towers[g] for g in mine])):
            assert m is not None  # a live game has a safe move, so a legal one
            moves[g] = m
            a = solver.analyse(towers[g])
            if a.mover_wins:
                faced += 1
                kept += m in a.winning_moves
        for g, m in zip(theirs, opponent_moves(opponent, [towers[g] for g in theirs], rng, opp_agent)):
            moves[g] = m
        still = []
        for g in live:
            towers[g] = towers[g].play(moves[g])
            verdict = versus_outcome(towers[g])
            if verdict.over:
                agent_won[g] = agent_to_move[g] != verdict.mover_lost
            else:
                agent_to_move[g] = not agent_to_move[g]
                still.append(g)
        live = still
    per_height: dict[int, dict[str, int]] = {}
    for g in range(games):
        ph = per_height.setdefault(start_levels[g], {"games": 0, "wins": 0})
        ph["games"] += 1
        ph["wins"] += bool(agent_won[g])
    wins = sum(bool(w) for w in agent_won)
    return {
        "games": games,
        "wins": wins,
        "losses": sum(w is False for w in agent_won),
        "first_player_games": sum(agent_first),
        "value_kept_rate": (kept / faced) if faced else None,
        "value_positions": faced,
        "levels": heights,
        "opponent": opponent,
        "start": start,
        "per_height": {str(k): v for k, v in sorted(per_height.items())},
    }


def value_kept_on_random_positions(levels: int | Iterable[int] = TRAINED_LEVELS, positions: int = 200,
                                   checkpoint: str | os.PathLike | None = None, seed: int = 0,
                                   agent: Agent | None = None, safe_only: bool = False) -> dict:
    """Over positions met in games of uniformly random legal moves, at each height: among those
    the solver calls winning for the mover, the share where the agent's move keeps it winning.
    ``safe_only``: games of random *safe* moves instead, which run to the end (late positions).

    Returns ``{"value_kept_rate", "positions", "per_height": {n: {"positions", "kept", "rate"}}}``.
    """
    heights = check_levels(levels)
    agent = _load(agent, checkpoint)
    per: dict[str, dict] = {}
    total_kept = total = 0
    for n in heights:
        towers, winning = validation_positions([n], positions, seed=seed + n, safe_only=safe_only)
        with _one_torch_thread():
            moves = agent.best_moves(towers)
        k = sum(m in w for m, w in zip(moves, winning))
        per[str(n)] = {"positions": len(towers), "kept": k, "rate": k / len(towers) if towers else None}
        total_kept += k
        total += len(towers)
    return {"value_kept_rate": total_kept / total if total else None, "positions": total, "per_height": per}


def versus_table(checkpoint: str | os.PathLike | None = None, games: int = 40, positions: int = 100,
                 levels: Iterable[int] = TRAINED_LEVELS, seed: int = 0, agent: Agent | None = None) -> dict:
    """Per starting height: value kept on random positions and on random safe games, games
    won against the random player, against the solver from winning positions and from the
    fresh tower (by Zwick's result only the side the theory favours can win those)."""
    agent = _load(agent, checkpoint)
    rows = []
    t0 = time.perf_counter()
    for n in levels:
        kept = value_kept_on_random_positions(n, positions, agent=agent, seed=seed)
        late = value_kept_on_random_positions(n, positions, agent=agent, seed=seed, safe_only=True)
        rand = evaluate_versus(n, "random", games, agent=agent, seed=seed)
        solv = evaluate_versus(n, "solver", games, agent=agent, seed=seed)
        fresh = evaluate_versus(n, "solver", games, agent=agent, seed=seed, start="initial")
        rows.append({
            "levels": n,
            "random_positions": kept["positions"], "random_positions_kept": kept["per_height"][str(n)]["kept"],
            "safe_game_positions": late["positions"], "safe_game_positions_kept": late["per_height"][str(n)]["kept"],
            "vs_random_wins": rand["wins"], "vs_random_games": rand["games"],
            "vs_random_value_kept": rand["value_kept_rate"], "vs_random_value_positions": rand["value_positions"],
            "vs_solver_wins": solv["wins"], "vs_solver_games": solv["games"],
            "vs_solver_value_kept": solv["value_kept_rate"], "vs_solver_value_positions": solv["value_positions"],
            "fresh_vs_solver_wins": fresh["wins"], "fresh_vs_solver_games": fresh["games"],
        })

    def total(key: str) -> int:
        return sum(r[key] for r in rows)

    return {
        "checkpoint": str(checkpoint or agent.path or "shipped"),
        "step": agent.metadata.get("step"),
        "rows": rows,
        "value_kept_rate_random_positions": total("random_positions_kept") / max(1, total("random_positions")),
        "value_kept_rate_safe_games": total("safe_game_positions_kept") / max(1, total("safe_game_positions")),
        "vs_random_win_rate": total("vs_random_wins") / max(1, total("vs_random_games")),
        "vs_solver_win_rate_from_winning": total("vs_solver_wins") / max(1, total("vs_solver_games")),
        "wall_seconds": round(time.perf_counter() - t0, 1),
    }


def versus_table_markdown(table: dict) -> str:
    """:func:`versus_table` as markdown."""
    lines = [
        "| levels | value kept, random positions | value kept, random safe games | vs random: won | "
        "value kept vs random | vs solver from winning positions: won | fresh tower vs solver: won |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in table["rows"]:
        vk = r["vs_random_value_kept"]
        lines.append(
            f"| {r['levels']} | {r['random_positions_kept']}/{r['random_positions']} | "
            f"{r['safe_game_positions_kept']}/{r['safe_game_positions']} | "
            f"{r['vs_random_wins']}/{r['vs_random_games']} | "
            f"{'n/a' if vk is None else f'{vk:.1%}'} ({r['vs_random_value_positions']}) | "
            f"{r['vs_solver_wins']}/{r['vs_solver_games']} | "
            f"{r['fresh_vs_solver_wins']}/{r['fresh_vs_solver_games']} |")
    lines.append(
        f"| **all** | **{table['value_kept_rate_random_positions']:.2%}** | "
        f"**{table['value_kept_rate_safe_games']:.2%}** | "
        f"**{table['vs_random_win_rate']:.2%}** | | **{table['vs_solver_win_rate_from_winning']:.2%}** | |")
    return "\n".join(lines)


# --- on pybullet ----------------------------------------------------------------------------

def play_physics_game(agent: Agent, start: Tower, opponent: str, agent_first: bool,
                      rng: np.random.Generator, seed: int = 0) -> dict:
    """One game on pybullet (teleport extraction, block variation): both players choose on the
    rules position the physics keeps in step, pybullet says whether each move toppled the
    tower, :func:`versus_outcome` ends the game. Returns ``{"agent_won", "moves",
    "physics_vs_rules", "physics_fell_rules_stood"}``: the moves on which pybullet and the
    rules disagreed about toppling, and of those the ones where only pybullet fell."""
    from jenga_viz.agent.driver import Choice, PhysicsWorld, play_game
    from jenga_viz.physics import PhysicsTower

    def agent_move(tower: Tower, _tried: frozenset[Move]) -> Choice:
        return Choice(agent.best_move(tower))

    def opponent_move(tower: Tower, _tried: frozenset[Move]) -> Choice:
        return Choice(opponent_moves(opponent, [tower], rng, agent)[0])

    disagree = {"physics_vs_rules": 0, "physics_fell_rules_stood": 0}

    def compare(_move: Move, played: Any, _record: Any) -> None:
        res = played.detail
        disagree["physics_vs_rules"] += res.collapsed != res.rules_collapsed
        disagree["physics_fell_rules_stood"] += res.collapsed and not res.rules_collapsed

    first, second = (agent_move, opponent_move) if agent_first else (opponent_move, agent_move)
    phys = PhysicsTower.from_tower(start, seed=seed, variation=True)
    try:
        record = play_game(PhysicsWorld(phys), lambda player: second if player else first, "versus", on_move=compare)
    finally:
        phys.close()
    plies = record.moves + record.collapsed
    agent_moved_last = agent_first == (plies % 2 == 1)
    return {"agent_won": agent_moved_last != record.mover_lost, "moves": plies, **disagree}


def evaluate_versus_physics(levels: Iterable[int], opponent: str = "random", games: int = 4, seed: int = 0,
                            agent: Agent | None = None, checkpoint: str | os.PathLike | None = None) -> dict:
    """Games per height on pybullet against ``opponent`` ("random": fresh tower, first player
    alternating; "solver": from rules positions the solver calls winning for the agent)."""
    if opponent not in ("random", "random_safe", "solver"):
        raise ValueError(f"on pybullet the opponent is random, random_safe or solver, not {opponent!r}")
    heights = check_levels(levels)
    agent = _load(agent, checkpoint)
    rng = np.random.default_rng(seed)
    start_kind = "winning" if opponent == "solver" else "initial"
    per: dict[str, dict] = {}
    t0 = time.perf_counter()
    for n in heights:
        row = {"games": 0, "wins": 0, "moves": 0, "physics_vs_rules": 0, "physics_fell_rules_stood": 0}
        for g in range(games):
            for _ in range(20):
                start = start_position(n, start_kind, rng)
                try:
                    out = play_physics_game(agent, start, opponent,
                                            agent_first=start_kind == "winning" or g % 2 == 0,
                                            rng=rng, seed=seed + g)
                    break
                except ValueError as exc:  # a random start position that cannot stand in pybullet
                    if "does not stand" not in str(exc):
                        raise
                    row["unstable_starts_redrawn"] = row.get("unstable_starts_redrawn", 0) + 1
            else:
                raise RuntimeError(f"no start position at {n} levels stood in pybullet")
            row["games"] += 1
            row["wins"] += out["agent_won"]
            row["moves"] += out["moves"]
            row["physics_vs_rules"] += out["physics_vs_rules"]
            row["physics_fell_rules_stood"] += out["physics_fell_rules_stood"]
        per[str(n)] = row
    return {"opponent": opponent, "start": start_kind, "per_height": per,
            "games": sum(r["games"] for r in per.values()), "wins": sum(r["wins"] for r in per.values()),
            "wall_seconds": round(time.perf_counter() - t0, 1)}
