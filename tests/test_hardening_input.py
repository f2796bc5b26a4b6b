"""Hardening: bad input of every kind gets one clear error and changes nothing.

Property tests (hypothesis) over layout strings, moves and command-line arguments.
What a user would see go wrong: a traceback instead of a message, a message spread
over several lines, a refused input that still changed the game, a command that
hangs on an absurd number instead of refusing it.
"""

from __future__ import annotations

import importlib.util
import io
import re
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from jenga_viz.cli import COMMANDS, main
from jenga_viz.tower import Tower

pytestmark = pytest.mark.timeout(300)

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --- layout strings ------------------------------------------------------------------

#: Characters a user might type or paste: digits, separators, junk, a non-ASCII digit.
LAYOUT_CHARS = "0011 \t\n2x,-٣"
layout_text = st.text(alphabet=LAYOUT_CHARS, max_size=40)
#: Well-formed groups; most of these towers cannot stand, some can.
group = st.sampled_from(["000", "001", "010", "011", "100", "101", "110", "111"])
wellformed = st.lists(group, min_size=1, max_size=12).map(" ".join)


def one_line(text: str) -> bool:
    return text.strip() != "" and "\n" not in text.strip()


@FAST
@given(text=st.one_of(layout_text, wellformed))
@example(text="")
@example(text="   ")
@example(text="111 111 11")
@example(text="000 111 111")
@example(text="111 ١١١ 111")  # Arabic-Indic digits: str.isdigit() is True, int() accepts them
def test_from_layout_accepts_exactly_round_trippable_text(text: str) -> None:
    """Either a tower whose layout is the text (whitespace normalised), or a one-line ValueError."""
    try:
        tower = Tower.from_layout(text)
    except ValueError as exc:
        assert one_line(str(exc)), repr(str(exc))
        return
    assert tower.layout() == " ".join(text.split())
    assert set(tower.layout()) <= set("01 ")
    assert not tower.collapsed
    assert Tower.from_layout(tower.layout()) == tower  # a position one can play on, and come back to
    assert all(tower.is_legal(m) for m in tower.legal_moves())


@FAST
@given(text=st.text(max_size=30))
def test_from_layout_never_raises_anything_but_valueerror(text: str) -> None:
    """Any text at all (unicode, control characters): a tower or ValueError, never TypeError/IndexError."""
    try:
        Tower.from_layout(text)
    except ValueError as exc:
        assert one_line(str(exc))


@pytest.mark.parametrize("value", [None, 111, b"111 111", ["111"], 1.5])
def test_from_layout_refuses_non_text(value) -> None:
    with pytest.raises(ValueError):
        Tower.from_layout(value)


def run_cli(capsys, argv: list[str], stdin: str = "") -> tuple[int, str, str]:
    """``jenga-viz ARGV`` in-process: (exit status, stdout, stderr). SystemExit counts as a status."""
    old_stdin = sys.stdin
    sys.stdin = io.StringIO(stdin)
    try:
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse's own errors
            rc = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.stdin = old_stdin
    out, err = capsys.readouterr()
    return rc, out, err


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=st.one_of(layout_text, wellformed))
def test_solve_layout_either_solves_or_says_why_in_one_line(capsys, text: str) -> None:
    assume(not text.lstrip().startswith("-"))  # argparse reads "-..." as an option (tested below)
    rc, out, err = run_cli(capsys, ["solve", "--layout", text, "--json"])
    try:
        Tower.from_layout(text)
        valid = True
    except ValueError:
        valid = False
    if valid:
        assert rc == 0, err
        assert err == "" and '"max_moves"' in out
    else:
        assert rc == 2
        assert out == ""
        assert one_line(err) and "Traceback" not in err and err.startswith("jenga-viz solve: error: ")


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=st.one_of(layout_text, wellformed))
def test_play_layout_either_starts_a_game_or_says_why_in_one_line(capsys, text: str) -> None:
    assume(not text.lstrip().startswith("-"))
    assume(text != "")  # tested on its own below
    rc, out, err = run_cli(capsys, ["play", "--levels", "5", "--layout", text], stdin="q\n")
    try:
        t = Tower.from_layout(text)
        playable = t.block_count <= 15 and t.has_safe_move()
    except ValueError:
        playable = False
    if playable:
        assert rc == 0, err
        assert "Game over: you quit." in out
    else:
        assert rc == 2, out
        assert one_line(err) and "Traceback" not in err and err.startswith("jenga-viz play: error: ")


def test_play_empty_layout_is_refused(capsys) -> None:
    rc, out, err = run_cli(capsys, ["play", "--levels", "5", "--layout", ""], stdin="q\n")
    assert rc == 2 and "empty" in err


# --- moves ---------------------------------------------------------------------------

@st.composite
def played_towers(draw) -> Tower:
    """A position reached by legal play from a fresh tower (possibly collapsed)."""
    levels = draw(st.integers(2, 8))
    stability = draw(st.sampled_from(["zwick", "com"]))
    t = Tower.initial(levels, stability)
    for _ in range(draw(st.integers(0, 25))):
        moves = t.legal_moves()
        if not moves:
            break
        t = t.play(draw(st.sampled_from(moves)))
    return t


small_int = st.integers(-3, 30)
odd_moves = st.one_of(
    st.tuples(small_int, small_int),
    st.tuples(small_int, small_int).map(list),
    st.tuples(small_int, small_int).map(lambda m: (np.int64(m[0]), np.int32(m[1]))),
    st.tuples(small_int, small_int, small_int),
    st.tuples(small_int),
    st.just(()),
    st.tuples(st.floats(allow_nan=True), st.floats(allow_nan=True)),
    st.tuples(st.booleans(), st.booleans()),
    st.tuples(small_int, st.sampled_from([None, "1", 1.0, 2.5, True])),
    st.tuples(small_int, small_int).map(lambda m: f"{m[0]} {m[1]}"),
    st.tuples(small_int, small_int).map(lambda m: f"{m[0]}{m[1]}"[:2]),
    st.tuples(small_int, small_int).map(lambda m: iter(m)),
    st.tuples(small_int, small_int).map(lambda m: {m[0]: "a", m[1]: "b"}),
    st.tuples(small_int, small_int).map(lambda m: np.array(m)),
    st.tuples(st.integers(-10**30, 10**30), st.integers(-10**30, 10**30)),
    st.none(),
    small_int,
)


def _is_plain_legal(tower: Tower, move) -> bool:
    """Is ``move`` a (level, slot) pair of whole numbers that ``legal_moves`` lists?"""
    if isinstance(move, (tuple, list)) and len(move) == 2 and all(
            isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in move):
        return (int(move[0]), int(move[1])) in tower.legal_moves()
    if isinstance(move, np.ndarray) and move.shape == (2,) and move.dtype.kind == "i":
        return (int(move[0]), int(move[1])) in tower.legal_moves()
    return False


@settings(max_examples=400, deadline=None)
@given(tower=played_towers(), move=odd_moves)
def test_every_bad_move_is_a_valueerror_and_the_tower_is_unchanged(tower: Tower, move) -> None:
    before = (tower.levels, tower.stability, tower.collapsed, tower.failure, tower.layout())
    legal = _is_plain_legal(tower, move)
    try:
        after = tower.play(move)
    except ValueError as exc:
        assert not legal, f"legal move {move!r} refused on {tower}: {exc}"
        assert one_line(str(exc))
    else:
        assert legal, f"{move!r} accepted on {tower} ({tower.legal_moves()})"
        assert isinstance(after, Tower)
    assert (tower.levels, tower.stability, tower.collapsed, tower.failure, tower.layout()) == before


@pytest.mark.parametrize("make", [iter, set, frozenset, lambda m: (v for v in m), lambda m: dict.fromkeys(m, "x"),
                                  lambda m: bytes(m), lambda m: range(*m)], ids=lambda f: getattr(f, "__name__", "f"))
def test_a_legal_pair_in_a_non_sequence_is_refused_not_a_typeerror(make) -> None:
    """``Tower.play(iter((0, 0)))`` used to raise TypeError after unpacking had consumed the iterator."""
    t = Tower.initial(3)
    with pytest.raises(ValueError, match="a move is a"):
        t.play(make((0, 1)))
    assert t == Tower.initial(3)


@settings(max_examples=200, deadline=None)
@given(tower=played_towers(), move=odd_moves)
def test_is_legal_and_forbidden_reason_never_raise(tower: Tower, move) -> None:
    """The app asks ``forbidden_reason`` of whatever a click maps to: it must answer, not raise, and
    answer right: no reason exactly for the moves ``legal_moves`` lists (judged apart, above), and
    else one line saying why."""
    reason = tower.forbidden_reason(move)
    legal = _is_plain_legal(tower, move)
    assert (reason is None) == legal, (move, reason)
    assert tower.is_legal(move) == legal
    assert legal or (isinstance(reason, str) and one_line(reason))
    assert reason is None or one_line(reason)


# --- command-line arguments ----------------------------------------------------------

def _exists(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


#: Bad argument lists per subcommand. None of them may start real work: each must be
#: refused before anything runs (a server, a training run).
BAD_ARGS: dict[str, list[list[str]]] = {
    "": [[], ["bogus"], ["--nope"], ["Solve"]],
    "solve": [[], ["--levels", "abc"], ["--levels", "0"], ["--levels", "5-2"], ["--levels", "301"],
              ["--levels", "-3"], ["--levels", "3,,4"], ["--layout", "111 2"], ["--layout", ""],
              ["--layout", "000 111 111"], ["--levels", "3", "--layout", "111"], ["--bogus"],
              ["--levels"], ["--levels", "1e3"]],
    "play": [["--levels", "x"], ["--levels", "0"], ["--levels", "1"], ["--levels", "-5"],
             ["--stability", "foo"], ["--layout", "abc"], ["--layout", "111 000 111"],
             ["--layout", " ".join(["111"] * 61)], ["--layout"], ["extra"]],
    "serve": [["--port", "0"], ["--port", "70000"], ["--port", "x"], ["--levels", "2"], ["--levels", "19"],
              ["--levels", "x"], ["--physics", "x"], ["--extract", "x"], ["--checkpoint", "/nonexistent/x.safetensors"],
              ["--physics-cap", "-1"], ["--host", "256.1.1.1"], ["--bogus"], ["--train-dir", "/dev/null/sub"],
              ["--train-physics", "nonsense"]],
    "bench": [[], ["bogus"], ["rules", "--bogus"]],
    "train": [["--levels", "x"], ["--levels", "0"], ["--levels", "-1"], ["--steps", "x"], ["--steps", "-5"],
              ["--physics", "x"], ["--bogus"], ["--levels", "4", "--seed", "x"]],
    "eval": [["--levels", "x"], ["--levels", "0"], ["--episodes", "x"], ["--episodes", "0"],
             ["--physics", "x"], ["--checkpoint", "/nonexistent/x.safetensors"], ["--bogus"]],
    "ablate": [["--levels", "x"], ["--levels", "0"], ["--bogus"], ["--no-dqn"], ["--levels", "3", "3"],
               ["--no-dqn", "--sarsa", "--sarsa-levels", "1"], ["--no-dqn", "--sarsa", "--sarsa-episodes", "0"],
               ["--no-dqn", "--sarsa", "--sarsa-levels", "1000"], ["--no-dqn", "--sarsa", "--out", "/etc/passwd"]],
}
# Added to the lists above: values that used to run for minutes, or fail late with a traceback.
BAD_ARGS["train"] += [["--levels", "5", "--seed", "-1"]]
BAD_ARGS["eval"] += [["--levels", "5", "--seed", "-1"], ["--levels", "5", "--episodes", "100000000"],
                     ["--mode", "versus", "--levels", "6", "--games", "100000000"],
                     # options the chosen mode would ignore
                     ["--levels", "5", "--games", "3"], ["--levels", "5", "--report"],
                     ["--mode", "versus", "--levels", "6", "--checked"],
                     ["--mode", "versus", "--levels", "6", "--extract", "push"],
                     ["--mode", "versus", "--levels", "6", "--episodes", "3"],
                     ["--mode", "versus", "--levels", "6", "--positions", "5"],
                     ["--mode", "versus", "--levels", "6", "--report", "--positions", "0"],
                     ["--mode", "versus", "--levels", "6", "--report", "--opponent", "solver"],
                     ["--mode", "versus", "--levels", "6", "--report", "--start", "winning"],
                     ["--mode", "versus", "--levels", "6", "--report", "--physics", "pybullet"],
                     ["--mode", "versus", "--levels", "6", "--start", "winning", "--physics", "pybullet"]]
BAD_ARGS["solve"] += [["--layout", " ".join(["111"] * 2000)]]
BAD_ARGS["bench"] += [["train", "--latency", "--threads", "0"], ["rules", "--seconds", "inf"],
                      ["rules", "--seed", "-1"], ["soak", "--every", "0"], ["soak", "--every", "-1"],
                      ["physics", "--tall-levels", "3000"], ["physics", "--seed", "-1"],
                      ["physics", "--baseline", "oak"], ["physics", "--recipe", "oak"]]
CASES = [(cmd, args) for cmd, lists in BAD_ARGS.items()
         if cmd == "" or (cmd in COMMANDS and _exists(COMMANDS[cmd][0])) for args in lists]


def _argv(cmd: str, args: list[str]) -> list[str]:
    return ([cmd] if cmd else []) + args


@pytest.mark.parametrize("cmd,args", CASES, ids=lambda v: " ".join(v) if isinstance(v, list) else (v or "-"))
def test_bad_arguments_exit_2_without_traceback(capsys, cmd: str, args: list[str]) -> None:
    rc, out, err = run_cli(capsys, _argv(cmd, args), stdin="q\n")
    assert rc == 2, (rc, out, err)
    assert "Traceback" not in err and err.strip()
    last = err.strip().splitlines()[-1]
    assert re.match(r"^jenga-viz( \w+)*: error: \S", last), err


@pytest.mark.parametrize("cmd,args", CASES, ids=lambda v: " ".join(v) if isinstance(v, list) else (v or "-"))
def test_bad_arguments_are_exactly_one_line(capsys, cmd: str, args: list[str]) -> None:
    rc, out, err = run_cli(capsys, _argv(cmd, args), stdin="q\n")
    assert rc == 2
    assert one_line(err), err


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=st.text(alphabet="0123456789-,x ", min_size=0, max_size=7))
def test_solve_levels_any_text_is_solved_or_refused(capsys, value: str) -> None:
    assume(not value.startswith("-"))
    rc, out, err = run_cli(capsys, ["solve", "--levels", value, "--json"])
    assert rc in (0, 2)
    if rc == 2:
        assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("jenga-viz solve: error: ")
    else:
        assert err == "" and out.startswith("{")


def test_play_absurd_levels_is_refused_quickly() -> None:
    t0 = time.perf_counter()
    try:
        done = subprocess.run([sys.executable, "-m", "jenga_viz.cli", "play", "--levels", "100000"], input="q\n",
                              capture_output=True, text=True, timeout=15)
    except subprocess.TimeoutExpired:
        pytest.fail("jenga-viz play --levels 100000 ran for more than 15 s instead of refusing")
    assert done.returncode == 2 and one_line(done.stderr)
    assert time.perf_counter() - t0 < 15


def test_real_command_bad_input_is_one_line_exit_2() -> None:
    """The installed entry point, not main(): a bad layout and a bad level range."""
    for args in (["solve", "--layout", "111 1x1 111"], ["solve", "--levels", "9-3"]):
        done = subprocess.run([sys.executable, "-m", "jenga_viz.cli", *args], capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 2, done
        assert done.stdout == ""
        assert one_line(done.stderr) and "Traceback" not in done.stderr, done.stderr


def test_an_unknown_argument_points_at_the_subcommands_help(capsys) -> None:
    assert main(["solve", "--levels", "5", "extra"]) == 2
    assert "unrecognized arguments: extra (see jenga-viz solve --help)" in capsys.readouterr().err
