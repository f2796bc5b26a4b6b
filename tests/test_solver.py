"""The exact solver: Zwick's theorem, the known optima, and agreement with a brute-force
search over real ``Tower`` objects (the oracle) from fresh, played and arbitrary positions."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from functools import lru_cache

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jenga_viz import cli
from jenga_viz.solver import (DEAD, abstract_state, analyse, max_moves, mover_wins, pattern_classes,
                              solve_levels, successors)
from jenga_viz.tower import Tower, digits_to_pattern, format_layout


# --- the oracle: plain game-tree search over Towers, using only legal_moves and play ---

@lru_cache(maxsize=None)
def brute(levels: tuple[int, ...]) -> tuple[int, bool]:
    """(max moves, mover wins) by exhaustive search over every legal move of the real tower."""
    tower = Tower(levels, "zwick")
    children = [c for c in (tower.play(m) for m in tower.legal_moves()) if not c.collapsed]
    if not children:
        return 0, False
    values = [brute(c.levels) for c in children]
    return 1 + max(v[0] for v in values), any(not v[1] for v in values)


def zwick_theorem(n: int) -> bool:
    """Zwick (2005): the first player wins iff n == 2, or n = 1, 2 (mod 3) and n >= 4."""
    return n == 2 or (n % 3 in (1, 2) and n >= 4)


def random_game(levels: int, rng: random.Random) -> list[Tower]:
    """Every position of one game of random safe moves, from a fresh tower to the end."""
    tower = Tower.initial(levels)
    positions = [tower]
    while True:
        safe = [m for m in tower.legal_moves() if not tower.play(m).collapsed]
        if not safe:
            return positions
        tower = tower.play(rng.choice(safe))
        positions.append(tower)


def live_levels(tower: Tower) -> int:
    """Takeable levels or the level under the top that still offer a safe removal."""
    return sum(1 for p in tower.levels[:-1] if p in (0b111, 0b011, 0b110))


# --- the headline results --------------------------------------------------------------

def test_zwick_theorem_for_2_to_30_levels() -> None:
    for n in range(2, 31):
        assert solve_levels(n)["first_player_wins"] is zwick_theorem(n), n


@pytest.mark.parametrize("levels, optimum", [(5, 20), (10, 50), (18, 98)])
def test_single_player_optimum(levels: int, optimum: int) -> None:
    assert solve_levels(levels)["max_moves"] == optimum
    assert max_moves(Tower.initial(levels)) == optimum


@pytest.mark.parametrize("levels", [1, 2, 3, 4, 5])
def test_fresh_towers_agree_with_brute_force(levels: int) -> None:
    tower = Tower.initial(levels)
    assert (max_moves(tower), mover_wins(tower)) == brute(tower.levels)


def test_brute_force_itself_matches_the_known_small_optima() -> None:
    # 2 -> 2, 3 -> 8, 4 -> 14, 5 -> 20: the oracle is not trivially agreeing with anything.
    assert [brute(Tower.initial(n).levels)[0] for n in (2, 3, 4, 5)] == [2, 8, 14, 20]


def test_tall_tower_does_not_overflow_the_stack() -> None:
    result = solve_levels(150)
    assert result["first_player_wins"] is zwick_theorem(150)
    assert result["max_moves"] > solve_levels(149)["max_moves"]


# --- played positions -------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(6))
def test_played_positions_agree_with_brute_force(seed: int) -> None:
    rng = random.Random(seed)
    levels = 6 + seed % 3  # 6, 7, 8: too tall to brute-force from the start
    positions = random_game(levels, rng)
    # Brute force becomes cheap once few levels can still be played.
    checked = [t for t in positions if live_levels(t) <= 4]
    assert checked, "the game never got small enough to check"
    for tower in checked:
        assert (max_moves(tower), mover_wins(tower)) == brute(tower.levels), tower.layout()


# --- arbitrary standing positions (layouts) --------------------------------------------

STANDING_BELOW_TOP = ["111", "011", "110", "101", "010"]


@st.composite
def layouts(draw: st.DrawFn) -> str:
    below = draw(st.lists(st.sampled_from(STANDING_BELOW_TOP), min_size=0, max_size=4))
    top = draw(st.sampled_from(["100", "010", "001", "110", "101", "011", "111"]))
    return " ".join([top] + below)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layouts())
def test_any_layout_agrees_with_brute_force(layout: str) -> None:
    tower = Tower.from_layout(layout)
    assert (max_moves(tower), mover_wins(tower)) == brute(tower.levels)


@settings(max_examples=150, deadline=None)
@given(layouts())
def test_abstract_moves_are_exactly_the_towers_safe_moves(layout: str) -> None:
    """The solver's state transitions match what Tower.play does, move for move."""
    tower = Tower.from_layout(layout)
    from_tower = {abstract_state(c) for c in (tower.play(m) for m in tower.legal_moves()) if not c.collapsed}
    assert set(successors(abstract_state(tower))) == from_tower


def test_abstract_moves_match_tower_along_played_games() -> None:
    rng = random.Random(7)
    for levels in (3, 9, 18):
        for tower in random_game(levels, rng):
            from_tower = {abstract_state(c) for c in (tower.play(m) for m in tower.legal_moves())
                          if not c.collapsed}
            assert set(successors(abstract_state(tower))) == from_tower, tower.layout()


def test_pattern_classes_learned_from_tower() -> None:
    """What Tower's zwick rules imply: 101 and 010 are dead; 110 and 011 play alike; 111 differs."""
    classes = pattern_classes()
    of = {d: classes.of_pattern[digits_to_pattern(d)] for d in ("111", "110", "011", "101", "010")}
    assert of["101"] == of["010"] == DEAD
    assert of["110"] == of["011"] != DEAD
    assert of["111"] not in (DEAD, of["110"])


# --- analyse: which moves achieve what --------------------------------------------------

def sample_positions() -> list[Tower]:
    rng = random.Random(3)
    towers = [Tower.initial(n) for n in (1, 2, 3, 4, 7, 18)]
    for levels in (4, 6, 10):
        game = random_game(levels, rng)
        towers += game[:: max(1, len(game) // 8)]
    towers.append(Tower.from_layout("001 111 011 010 101"))
    towers.append(Tower.from_layout("110 101 111 011 111"))
    return towers


@pytest.mark.parametrize("tower", sample_positions(), ids=lambda t: t.layout()[:40])
def test_analysis_moves_do_what_they_claim(tower: Tower) -> None:
    a = analyse(tower)
    assert a.max_moves == max_moves(tower) and a.mover_wins == mover_wins(tower)
    assert sorted(a.safe_moves) == sorted(m for m in tower.legal_moves() if not tower.play(m).collapsed)
    assert a.mover_wins == bool(a.winning_moves)
    if a.safe_moves:
        assert a.longest_moves, "a position with safe moves must have an optimal one"
    for m in a.safe_moves:
        after = tower.play(m)
        if m in a.longest_moves:
            assert max_moves(after) == a.max_moves - 1, m
        else:
            assert max_moves(after) < a.max_moves - 1, m
        # winning moves are exactly those that leave the opponent lost
        assert (m in a.winning_moves) == (not mover_wins(after)), m


@pytest.mark.parametrize("layout", ["111 111 111 111", "010 111 011 111 110 111", "111 011 101 111 111"])
def test_analysis_agrees_with_brute_force_move_by_move(layout: str) -> None:
    tower = Tower.from_layout(layout)
    a = analyse(tower)
    safe = [m for m in tower.legal_moves() if not tower.play(m).collapsed]
    values = {m: brute(tower.play(m).levels) for m in safe}
    best = brute(tower.levels)[0]
    assert a.longest_moves == [m for m in safe if values[m][0] == best - 1]
    assert a.winning_moves == [m for m in safe if not values[m][1]]


def test_seed_figure_1_position() -> None:
    # "001 111 011 010 101": only level 2 (011) still offers a safe block, slot 2.
    a = analyse(Tower.from_layout("001 111 011 010 101"))
    assert (a.max_moves, a.mover_wins) == (1, True)
    assert a.safe_moves == a.longest_moves == a.winning_moves == [(2, 2)]


def test_no_safe_move_means_the_mover_loses() -> None:
    tower = Tower.from_layout("111 101 010 101")
    a = analyse(tower)
    assert (a.max_moves, a.mover_wins, a.safe_moves, a.winning_moves) == (0, False, [], [])


# --- refusals ---------------------------------------------------------------------------

def test_com_model_is_refused() -> None:
    with pytest.raises(ValueError, match="zwick"):
        max_moves(Tower.initial(5, stability="com"))
    with pytest.raises(ValueError, match="zwick"):
        analyse(Tower.initial(5, stability="com"))


def test_collapsed_tower_is_refused() -> None:
    fallen = Tower.initial(3).play((0, 1)).play((0, 0))
    assert fallen.collapsed
    with pytest.raises(ValueError, match="collapsed"):
        mover_wins(fallen)


# --- the CLI ----------------------------------------------------------------------------

def solve_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    rc = cli.main(["solve", *args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_levels_range_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = solve_cli(capsys, "--levels", "2-30", "--json")
    assert rc == 0 and err == ""
    data = json.loads(out)
    assert list(data) == [str(n) for n in range(2, 31)]
    for n in range(2, 31):
        assert data[str(n)]["first_player_wins"] is zwick_theorem(n)
    assert data["18"] == {"first_player_wins": False, "max_moves": 98}


@pytest.mark.parametrize("spec, expected", [("18", {"18": 98}), ("5,10,18", {"5": 20, "10": 50, "18": 98}),
                                            ("2-3,5", {"2": 2, "3": 8, "5": 20})])
def test_cli_levels_single_and_list(capsys: pytest.CaptureFixture[str], spec: str, expected: dict) -> None:
    rc, out, _ = solve_cli(capsys, "--levels", spec, "--json")
    assert rc == 0
    assert {k: v["max_moves"] for k, v in json.loads(out).items()} == expected


def test_cli_levels_table(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = solve_cli(capsys, "--levels", "17-18")
    assert rc == 0
    rows = [line.split() for line in out.splitlines()[1:]]
    assert rows == [["17", "92", "wins"], ["18", "98", "loses"]]


def test_cli_layout_json(capsys: pytest.CaptureFixture[str]) -> None:
    layout = "111 111 111 111"
    rc, out, _ = solve_cli(capsys, "--layout", layout, "--json")
    assert rc == 0
    data = json.loads(out)
    a = analyse(Tower.from_layout(layout))
    assert data == {"max_moves": 14, "mover_wins": True,
                    "safe_moves": [list(m) for m in a.safe_moves],
                    "longest_moves": [list(m) for m in a.longest_moves],
                    "winning_moves": [list(m) for m in a.winning_moves]}
    assert all(len(m) == 2 for m in data["winning_moves"]) and data["winning_moves"]


def test_cli_layout_summary(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = solve_cli(capsys, "--layout", "001 111 011 010 101")
    assert rc == 0
    assert "max moves:      1" in out and "wins" in out and "(2,2)" in out


@pytest.mark.parametrize("args, fragment", [
    (["--levels", "30-2"], "backwards"),
    (["--levels", "abc"], "'abc'"),
    (["--levels", "0-5"], "at least 1"),
    (["--levels", "2-100000"], "limit"),
    (["--levels", "5,,6"], "''"),
    (["--layout", "111 001 111"], "could not stand"),
    (["--layout", "111 121"], "not 0 or 1"),
    (["--layout", "11 111"], "not 3"),
])
def test_cli_bad_input_is_one_line_exit_2(capsys: pytest.CaptureFixture[str], args: list[str], fragment: str) -> None:
    rc, out, err = solve_cli(capsys, *args)
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and fragment in err and "Traceback" not in err


def test_console_script_end_to_end() -> None:
    proc = subprocess.run([sys.executable, "-m", "jenga_viz.cli", "solve", "--levels", "2-30", "--json"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["18"] == {"first_player_wins": False, "max_moves": 98}
    bad = subprocess.run([sys.executable, "-m", "jenga_viz.cli", "solve", "--layout", "111 000 111"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "Traceback" not in bad.stderr


# --- slow: bigger oracle runs (RUN_SLOW=1 or -m slow) ----------------------------------

@pytest.mark.slow
def test_six_levels_agree_with_brute_force() -> None:
    tower = Tower.initial(6)
    assert brute(tower.levels) == (26, False)
    assert (max_moves(tower), mover_wins(tower)) == brute(tower.levels)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(20))
def test_more_played_positions_agree_with_brute_force(seed: int) -> None:
    rng = random.Random(1000 + seed)
    for tower in random_game(8 + seed % 8, rng):
        if live_levels(tower) <= 5:
            assert (max_moves(tower), mover_wins(tower)) == brute(tower.levels), tower.layout()
