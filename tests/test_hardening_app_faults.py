"""Hardening: faults inside the running web app - an exploding simulation, a trainer that raises.

The app runs in this process (so the test can break its pybullet world, which runs in
a child process, or its trainer on purpose); the tab is a ``Probe`` speaking viser's websocket protocol. What a user
would see go wrong: NaN poses streamed to the page (blocks vanish or the scene
breaks), a tab stuck after the simulation failed, a trainer error that is silent or
takes play down, training that cannot be started again from the page.
"""

from __future__ import annotations

import math
import os
import re
import signal
import time

import pytest

from jenga_viz.app.physics_process import live_games  # noqa: E402
from jenga_viz.app.probe import Probe  # noqa: E402
from jenga_viz.app.server import JengaApp  # noqa: E402

pytestmark = pytest.mark.timeout(180)


def moves(p: Probe) -> int:
    return int(re.search(r"Moves: (\d+)", p.status()).group(1))


def connect(app: JengaApp) -> tuple[Probe, object]:
    before = set(app.sessions)
    p = Probe("127.0.0.1", app.config.port)
    p.wait_until(lambda: "Blocks:" in p.status(), 60)
    # The page shows the game while the session is still being registered: wait for both.
    p.wait_until(lambda: len(set(app.sessions) - before) == 1, 10)
    (cid,) = set(app.sessions) - before
    p.set_value("GuiSliderMessage", "Speed", 4.0)
    return p, app.sessions[cid]


def _finite_poses(p: Probe, since: int) -> list[str]:
    bad = []
    for r in p.received[since:]:
        m = r.message
        for key in ("position", "wxyz"):
            v = m.get(key)
            if v is not None and not all(math.isfinite(float(x)) for x in v):
                bad.append(f"{m['type']} {m.get('name')} {key}={v}")
    return bad


def agent_move_fails_and_is_rebuilt(p: Probe, session, backend) -> dict:
    """Press Agent move, expect "The simulation failed", wait for the fresh world; the note's props."""
    mark = p.mark()
    p.press("Agent move")
    _, r = p.wait_for(lambda r: r.message["type"] == "NotificationShowMessage", 30, mark)
    note = r.message["props"]
    assert "simulation failed" in note["title"].lower(), note
    assert "rebuilt" in note["body"].lower(), note
    # The rebuild happens inside the failed move: wait until that move has let go of the tab.
    p.wait_until(lambda: session.backend is not backend and not session.busy.locked(), 20)
    return note


def test_an_exploding_simulation_is_caught_rebuilt_and_never_streamed(app_factory) -> None:
    app = app_factory(physics="pybullet", levels=4)
    p, session = connect(app)
    try:
        assert session.backend.name == "pybullet"
        backend = session.backend
        old_pid = backend.pid
        # Blow up one block that the move does not touch: its pose becomes NaN (in the game's
        # own physics process).
        backend.set_body_pose(len(backend.block_slots()) - 1, [math.nan] * 3, [0, 0, 0, 1])
        mark = p.mark()
        agent_move_fails_and_is_rebuilt(p, session, backend)
        assert _finite_poses(p, mark) == []          # nothing non-finite reached the page
        assert session.backend.pid != old_pid        # a fresh world...
        p.wait_until(lambda: "Blocks: 12" in p.status(), 20)
        assert moves(p) == 0                         # ...rebuilt from the rules state before the move
        mark = p.mark()
        p.press("Agent move")                        # and the game goes on
        p.wait_until(lambda: moves(p) == 1, 30)
        assert _finite_poses(p, mark) == []
    finally:
        p.close()


def test_a_killed_physics_process_is_reported_and_the_game_rebuilt(app_factory) -> None:
    """A pybullet game is its own process: if it dies (OOM killer, segfault), the tab says so,
    rebuilds the world from the rules state and plays on; the dead process is reaped."""
    app = app_factory(physics="pybullet", levels=4)
    p, session = connect(app)
    try:
        p.press("Agent move")
        p.wait_until(lambda: moves(p) == 1 and not session.busy.locked(), 30)  # the move is over
        backend = session.backend
        os.kill(backend.pid, signal.SIGKILL)
        note = agent_move_fails_and_is_rebuilt(p, session, backend)
        assert "SIGKILL" in note["body"], note
        assert session.backend.name == "pybullet"
        assert moves(p) == 1                         # the move before the kill is kept
        p.press("Agent move")
        p.wait_until(lambda: moves(p) == 2, 30)
        assert backend._proc.exitcode is not None  # reaped, not a zombie
    finally:
        p.close()


def _training_text(p: Probe) -> str:
    return next((t for t in p.markdown() if "Training" in t), "")


@pytest.fixture
def failing_trainer(monkeypatch):
    from jenga_viz.agent import train as api

    calls = {"n": 0}
    real_run = api.Trainer.run

    def run(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("boom: injected trainer failure")
        return real_run(self, *a, **kw)

    monkeypatch.setattr(api.Trainer, "run", run)
    return calls


def test_a_trainer_that_raises_is_shown_and_play_continues(app_factory, failing_trainer, tmp_path) -> None:
    app = app_factory(physics="rules", levels=4, train=True)
    p, session = connect(app)
    try:
        p.wait_until(lambda: "boom: injected trainer failure" in _training_text(p), 60)
        assert "stopped" in _training_text(p)
        n = moves(p)
        p.press("Agent move")
        p.wait_until(lambda: moves(p) == n + 1, 30)
    finally:
        p.close()


def test_training_can_be_restarted_from_the_page_after_an_error(app_factory, failing_trainer) -> None:
    app = app_factory(physics="rules", levels=4, train=True)
    p, session = connect(app)
    try:
        p.wait_until(lambda: "boom: injected trainer failure" in _training_text(p), 60)
        p.press("Pause training")
        p.press("Resume training")
        # The second run is under way, and the page says so: the error is gone from the line.
        p.wait_until(lambda: failing_trainer["n"] >= 2 and re.search(r"training( \(resumed at step \d+\)| from scratch)|finished: ",
                                                                      _training_text(p)) is not None, 30)
        assert "stopped" not in _training_text(p) and "boom" not in _training_text(p)
    finally:
        p.close()


def _settled(app, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not app.sessions and not app.connecting and app.physics_games == 0 and not live_games():
            return True
        time.sleep(0.1)
    return False


def test_a_tab_closed_while_its_game_is_built_leaves_nothing_behind(app_factory) -> None:
    """viser runs connect and disconnect as separate jobs: a tab that goes away while its
    physics game is still starting must not keep a session, a physics slot or a process.
    Each tab is closed once the server is building its game (a fresh tower settles for
    seconds), and the server must say it closed that game when it was built."""
    app = app_factory(physics="pybullet", levels=4, physics_cap=1)
    for k in range(1, 4):
        p = Probe("127.0.0.1", app.config.port)
        p.wait_until(lambda: app.connecting == 1, 30)  # inside the window: its game is being built
        p.close()
        p.wait_until(lambda: app.closed_while_building == k and not app.connecting, 60)
    assert _settled(app), (list(app.sessions), app.physics_games, live_games())
    p, session = connect(app)  # and the one physics slot is free for the next tab
    try:
        assert session.backend.name == "pybullet"
    finally:
        p.close()


def test_callbacks_that_arrive_after_the_tab_closed_start_nothing(app_factory) -> None:
    """A click or New game viser queued before the tab went away may still run: it must not
    build a game (a physics process nobody owns) or touch the closed one."""
    app = app_factory(physics="pybullet", levels=4)
    p, session = connect(app)
    p.close()
    assert _settled(app)
    for late in (lambda: session._on_block_click(0), session.agent_move,
                 lambda: session.new_game(4, "pybullet", "teleport"), lambda: session.import_layout("111 111 111"),
                 lambda: session.set_engine("rules")):
        late()
        assert app.physics_games == 0 and live_games() == 0


def test_a_physics_process_that_stops_answering_is_killed_and_the_game_rebuilt(app_factory, monkeypatch) -> None:
    from jenga_viz.app import physics_process

    real_limit = physics_process.REPLY_TIMEOUT_S
    monkeypatch.setattr(physics_process, "REPLY_TIMEOUT_S", 2.0)  # the real limit is 30 s
    app = app_factory(physics="pybullet", levels=4)
    p, session = connect(app)
    try:
        backend = session.backend
        os.kill(backend.pid, signal.SIGSTOP)  # alive, but never answers
        note = agent_move_fails_and_is_rebuilt(p, session, backend)
        # The agent's physics check (a preview of its first choices) is what meets the silence first.
        assert re.search(r"did not (play|preview) (the|a) move within 2 s; it was stopped", note["body"]), note
        assert backend._proc.exitcode is not None  # killed and reaped
        assert moves(p) == 0
        # The real limit again: the rebuilt game's start and checked move may be slow on a busy machine.
        monkeypatch.setattr(physics_process, "REPLY_TIMEOUT_S", real_limit)
        p.press("Agent move")
        p.wait_until(lambda: moves(p) == 1, 30)
    finally:
        p.close()
