"""``jenga-viz play`` driven through a pipe, as a user (or a script) would."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

from jenga_viz.tower import Tower


def play(stdin: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "jenga_viz.cli", "play", *args], input=stdin,
                          capture_output=True, text=True, timeout=60)


def test_game_to_the_end_with_refusals_and_undo() -> None:
    done = play("0 1\n9 9\n2 0\nfoo\nh\nu\nu\n0 1\n1 1\n", "--levels", "3")
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert "refused: slot 9 is out of range" in out
    assert "refused: level 2 is under the unfinished top level" in out
    assert "refused: 'foo' is not a command" in out
    assert "LEVEL SLOT" in out  # the help
    assert "undone" in out and "refused: nothing to undo" in out
    assert "   0 [=====][     ][=====] 101" in out  # the tower drawn with level numbers
    end = out.split("Game over: ", 1)[1]
    assert end.startswith("no move is left that keeps the tower standing")
    assert "You made 2 standing moves" in end and "Your moves: 0 1, 1 1" in end
    if importlib.util.find_spec("jenga_viz.solver") is not None:  # the optimum comes from the solver
        from jenga_viz.solver import max_moves
        assert f"(the best possible was {max_moves(Tower.initial(3))})" in end


def test_game_that_topples() -> None:
    done = play("0 0\n0 1\n", "--levels", "3")
    assert done.returncode == 0, done.stderr
    assert "COLLAPSED: level 0 holds one side block (001)" in done.stdout
    assert "Game over: the tower fell on move 2 (0 1)" in done.stdout
    assert "You made 1 standing move" in done.stdout


def test_quit_and_end_of_input() -> None:
    done = play("q\n", "--levels", "4", "--stability", "com")
    assert done.returncode == 0 and "Game over: you quit." in done.stdout and "com model" in done.stdout
    done = play("1 1\n", "--levels", "4")
    assert done.returncode == 0 and "Game over: input ended." in done.stdout
    assert "moves: 1 1" in done.stdout


def test_bad_arguments_are_one_line_errors() -> None:
    done = play("", "--levels", "1")
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "levels must be from 2 to 60, got 1" in done.stderr
    done = play("", "--levels", "3", "--layout", "111 000 111")
    assert done.returncode == 2 and "could not stand" in done.stderr and "Traceback" not in done.stderr
    done = play("", "--layout", " ".join(["111"] * 61))
    assert done.returncode == 2 and "--layout has 61 levels: play shows at most 60" in done.stderr


def test_a_layout_taller_than_levels_is_played_at_its_own_height() -> None:
    done = play("q\n", "--levels", "3", "--layout", " ".join(["111"] * 6))
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("Jenga, 6 levels,") and "Jenga: 6 levels," in done.stdout
    done = play("q\n", "--layout", "111 111")  # shorter than the default 5: the banner says 2
    assert done.stdout.startswith("Jenga, 2 levels,") and "The best possible from here is 2 moves" in done.stdout
