"""Hardening: property tests (hypothesis) over the values a tab's controls can deliver.

The page offers only valid values, but anyone can hand-craft a websocket message, and
viser then coerces it to the control's type (``int("8")``, ``str(None)``, ``float("nan")``)
or hands over whatever it holds. Every handler a control calls (``panels.py`` wires
them) is therefore given arbitrary values here, in a running app whose tab is a
``Probe`` client: a valid value takes effect; any other is refused with a
notification to that tab and changes nothing (the game, the session's settings, and
the control shows the old value again). The websocket path itself, with hand-made
frames, is covered by ``test_hardening_app.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jenga_viz.app.panels import MAX_LEVELS, MIN_LEVELS, MODES  # noqa: E402
from jenga_viz.app.players import STRENGTHS  # noqa: E402
from jenga_viz.app.probe import Probe  # noqa: E402
from jenga_viz.app.server import start_on_free_port  # noqa: E402
from jenga_viz.app.session import SPEED_MAX, SPEED_MIN  # noqa: E402
from jenga_viz.extraction import EXTRACT_MODES  # noqa: E402
from jenga_viz.tower import Tower  # noqa: E402

pytestmark = pytest.mark.timeout(300)
SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

numbers = st.one_of(st.integers(-10**30, 10**30), st.integers(-5, 25), st.floats(allow_nan=True, allow_infinity=True),
                    st.floats(-1, 20), st.sampled_from([np.int64(7), np.float32(2.0), np.float64("nan")]))
junk = st.one_of(st.none(), st.booleans(), st.text(max_size=12), st.binary(max_size=6),
                 st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
                 st.just(np.array([1, 2])), st.just(float("nan")))
anything = st.one_of(numbers, junk)


@pytest.fixture(scope="module")
def live():
    """One app (rules engine, 5 levels) and one tab, shared by every example."""
    app = start_on_free_port(physics="rules", levels=5)
    p = Probe("127.0.0.1", app.config.port)
    try:
        p.wait_until(lambda: "Blocks:" in p.status() and len(app.sessions) == 1, 60)
        (sid,) = app.sessions
        yield p, app.sessions[sid]
    finally:
        p.close()
        app.stop()


def refusal_seen(p: Probe, mark: int) -> dict:
    """The notification the handler sent since ``mark`` (the tab really got told)."""
    _, r = p.wait_for(lambda r: r.message["type"] == "NotificationShowMessage", 10, mark)
    return r.message["props"]


def state(session) -> tuple:
    return (session.tower, len(session.moves), session.mode, session.strength, session.speed, session.extract,
            session.backend.name)


#: The state ``fresh`` left each session in (by id): an example whose value was refused changed
#: nothing, so the next one starts from it as it is (the move's animation costs 0.27 s).
_FRESH: dict[int, tuple] = {}


def fresh(session, levels: int = 5) -> None:
    """A known starting point for one example: Solo, speed 1, 5 levels, one move made."""
    if _FRESH.get(id(session)) == (state(session), session.new_game_levels):
        return
    session.set_mode("Solo")
    session.set_speed(1.0)
    session.new_game(levels, "rules", "teleport")
    session.speed = 4.0
    session._on_block_click(0)  # body 0 is a level-0 block: always legal
    session.speed = 1.0
    assert len(session.moves) == 1
    _FRESH[id(session)] = (state(session), session.new_game_levels)


def is_valid_number(v: object, lo: float, hi: float, integral: bool = False) -> bool:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        return False
    if isinstance(v, (float, np.floating)) and not math.isfinite(v):
        return False
    return lo <= v <= hi and (not integral or v == int(v))


@SETTINGS
@given(value=anything)
def test_speed_takes_a_number_in_range_and_refuses_the_rest(live, value) -> None:
    p, session = live
    fresh(session)
    before = state(session)
    mark = p.mark()
    session.set_speed(value)
    if is_valid_number(value, SPEED_MIN, SPEED_MAX):
        assert session.speed == float(value)
    else:
        note = refusal_seen(p, mark)
        assert note["title"] == "Speed not changed", note
        assert state(session) == before
        assert session.panels.speed.value == before[4]  # the control shows the speed in use


@SETTINGS
@given(value=st.one_of(anything, st.sampled_from(MODES + STRENGTHS + ("rules", "pybullet", "push", "teleport"))))
def test_dropdowns_take_one_of_their_options_and_refuse_the_rest(live, value) -> None:
    p, session = live
    fresh(session)
    for label, handler, attr, options, control in (
            ("Mode", session.set_mode, "mode", MODES, session.panels.mode),
            ("Opponent", session.set_strength, "strength", STRENGTHS, session.panels.strength),
            ("Extraction", session.set_extract, "extract", ("teleport", "push"), session.panels.extract),
            ("Physics", session.set_engine, None, ("pybullet", "rules"), session.panels.physics)):
        before = state(session)
        mark = p.mark()
        handler(value)
        if isinstance(value, str) and value in options:
            if attr is not None:
                assert getattr(session, attr) == value
            else:
                assert session.backend.name == value  # the engine switched (same position)
                assert session.tower == before[0]
            if label == "Mode" and value != "Solo":
                session.set_mode("Solo")  # Watch would start playing on its own
                if session.watch.thread is not None:
                    session.watch.thread.join(10)
        else:
            note = refusal_seen(p, mark)
            assert note["title"] == f"{label} not changed", note
            assert state(session) == before
            assert control.value == (getattr(session, attr) if attr else session.backend.name)


@SETTINGS
@given(levels=st.one_of(anything, st.integers(MIN_LEVELS - 2, MAX_LEVELS + 2)),
       physics=st.one_of(st.just("rules"), anything), extract=st.one_of(st.just("teleport"), anything))
def test_new_game_starts_only_a_valid_game(live, levels, physics, extract) -> None:
    p, session = live
    fresh(session)
    before = state(session)
    mark = p.mark()
    session.new_game(levels, physics, extract)
    ok_levels = is_valid_number(levels, MIN_LEVELS, MAX_LEVELS, integral=True)
    ok_engine = isinstance(physics, str) and physics == "rules" and isinstance(extract, str) and \
        extract in EXTRACT_MODES
    if ok_levels and ok_engine:
        assert session.tower == Tower.initial(int(levels)) and session.moves == []
        assert session.new_game_levels == int(levels)
    else:
        note = refusal_seen(p, mark)
        assert note["title"] in ("Bad level count", "No new game"), note
        assert state(session) == before
        assert session.panels.levels.value == session.new_game_levels  # the control is put back


@SETTINGS
@given(value=st.one_of(anything, st.integers(MIN_LEVELS - 2, MAX_LEVELS + 2)))
def test_the_levels_control_takes_a_level_count_and_refuses_the_rest(live, value) -> None:
    """The height of the next game, Watch mode's restarts included."""
    p, session = live
    fresh(session)
    session.set_levels(5)
    before = state(session)
    mark = p.mark()
    session.set_levels(value)
    if is_valid_number(value, MIN_LEVELS, MAX_LEVELS, integral=True):
        assert session.new_game_levels == int(value)
    else:
        note = refusal_seen(p, mark)
        assert note["title"] == "Levels not changed", note
        assert session.new_game_levels == 5 and session.panels.levels.value == 5
    assert state(session) == before  # moving the slider starts nothing by itself


@SETTINGS
@given(text=st.one_of(anything, st.text(alphabet="01 |\n", max_size=30),
                      st.lists(st.sampled_from(["111", "110", "011", "101", "010", "100", "001"]),
                               min_size=1, max_size=8).map(" ".join)))
def test_import_takes_a_standing_layout_and_refuses_the_rest(live, text) -> None:
    p, session = live
    fresh(session)
    before = state(session)
    try:
        expected = Tower.from_layout(text) if isinstance(text, str) and len(text) <= 400 else None
    except ValueError:
        expected = None
    mark = p.mark()
    session.import_layout(text)
    note = refusal_seen(p, mark)
    if expected is not None:
        assert note["title"] == "Position imported", note
        assert session.tower == expected and session.moves == []
    else:
        assert note["title"] == "Layout not imported", note
        assert state(session) == before
