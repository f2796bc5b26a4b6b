"""The web app seen from a tab: viser's own websocket protocol, spoken by ``Probe``.

Each test starts a real server on a free port (the rules view unless the test is
about physics, so they stay quick) and acts the way a page does: it clicks
scene nodes, presses buttons, and reads the status panel and notifications it is sent.
"""

from __future__ import annotations

import random
import socket

import pytest
from loadproof import SETUP_WAIT, TRAIN_AT_NORMAL_PRIORITY, latency_limit

from jenga_viz.app.probe import Probe
from jenga_viz.app.server import AppConfig, JengaApp, free_port
from jenga_viz.cli import main
from jenga_viz.tower import Tower

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def make_app(app_factory):
    """Servers for these tests: the rules view and 6 levels unless a test says otherwise (quick)."""

    def make(**kw) -> JengaApp:
        kw.setdefault("physics", "rules")
        kw.setdefault("levels", 6)
        return app_factory(**kw)

    return make


def connect(app: JengaApp, fast: bool = True) -> tuple[Probe, object]:
    """A tab on ``app``, waited on until its tower is shown; returns (probe, its session)."""
    before = set(app.sessions)
    p = Probe("127.0.0.1", app.config.port)
    p.wait_until(lambda: "Blocks:" in p.status() and len(set(app.sessions) - before) == 1, 20)
    new = set(app.sessions) - before
    session = app.sessions[new.pop()]
    if fast:
        p.set_value("GuiSliderMessage", "Speed", 4.0)
        p.wait_until(lambda: session.speed == 4.0, SETUP_WAIT)
    return p, session


def idle(p: Probe, session, condition=lambda: True, timeout: float = 10.0) -> None:
    """Wait until ``condition`` holds and the tab's last action has let go of the tab.

    An action sends its status (and notifications) from inside, while it still holds the
    session's ``busy`` lock: the page can show "Moves: 1" a moment before the click that
    made it has finished, and a press in that moment is refused ("Please wait"). A test
    that acts on what it sees must wait for both, as a person's next click always does."""
    p.wait_until(lambda: condition() and not session.busy.locked(), timeout)


def barrier(p: Probe) -> int:
    """Press Export and wait for its notification; returns its index in ``p.received``.

    The server sends a tab's messages in order, so whatever the server sent this tab
    before it handled the press arrived before the answer: the absence of a message
    before the barrier is known, not hoped for after a sleep."""
    mark = p.mark()
    p.press("Export")
    i, _ = p.wait_for(lambda r: r.message["type"] == "NotificationShowMessage"
                      and r.message["props"]["title"] == "Position exported", 10, mark)
    return i


def block_name(session, move) -> str:
    return f"/tower/block_{session.backend.block_slots().index(move)}"


def notifications(p: Probe, since: int = 0) -> list[dict]:
    return [r.message["props"] for r in p.received[since:] if r.message["type"] == "NotificationShowMessage"]


def wait_notification(p: Probe, text: str, since: int = 0, timeout: float = 10.0) -> dict:
    _, r = p.wait_for(lambda r: r.message["type"] == "NotificationShowMessage"
                      and text in r.message["props"]["title"] + r.message["props"]["body"], timeout, since)
    return r.message["props"]


# --- serve command -------------------------------------------------------------------

def test_default_host_is_localhost_not_everyone():
    assert AppConfig().host == "127.0.0.1"


def test_taken_port_is_one_clear_line_and_exit_2(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["serve", "--port", str(port), "--physics", "rules"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"port {port}" in err and "already in use" in err


def test_a_port_taken_after_it_was_found_free_is_retried(monkeypatch):
    """The race free_port() cannot close: another program binds the port before the server does.
    Staged by handing out a port that is already taken (and listening) first."""
    from jenga_viz.app import server as server_module
    from jenga_viz.benchmarks.load import ServerProcess

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        real = server_module.free_port
        for starter in ("in process", "subprocess"):
            handed: list[int] = []

            def racy_free_port(host: str = "127.0.0.1") -> int:
                handed.append(taken.getsockname()[1] if not handed else real(host))
                return handed[-1]

            if starter == "in process":
                monkeypatch.setattr(server_module, "free_port", racy_free_port)
                app = server_module.start_on_free_port(physics="rules", levels=5)
                try:
                    assert app.config.port == handed[-1] != handed[0] and len(handed) == 2
                finally:
                    app.stop()
            else:
                from jenga_viz.benchmarks import load

                monkeypatch.setattr(load, "free_port", racy_free_port)
                proc = ServerProcess(["--physics", "rules", "--levels", "5"])
                try:
                    assert proc.port == handed[-1] != handed[0] and len(handed) == 2 and proc.alive()
                finally:
                    proc.stop()


def test_a_refresh_keeps_a_layout_being_typed_and_a_move_replaces_it(make_app):
    """The tab refreshes its status on many events (the mode or the opponent changed, a checkpoint
    loaded). It used to put the tower's layout back into the Layout box each time, so a layout typed
    meanwhile was lost and Import imported the old position (the suite's race: a layout typed just
    after an Opponent change). Only a changed tower writes the box now."""
    app = make_app(levels=3)
    p, session = connect(app)
    with p:
        typed = "011 111 111"
        p.set_value("GuiTextMessage", "Layout", typed)
        p.wait_until(lambda: session.panels.layout.value == typed, SETUP_WAIT)
        session.set_mode("Versus")  # a refresh, the tower unchanged (called here: it has ended on return)
        session.set_strength("random")
        assert session.panels.layout.value == typed
        mark = p.mark()
        p.press("Import")
        wait_notification(p, "Position imported", mark)
        idle(p, session)
        assert session.tower == Tower.from_layout(typed) and session.panels.layout.value == typed
        safe = next(m for m in session.tower.legal_moves() if not session.tower.play(m).collapsed)
        p.click_node(block_name(session, safe))  # your move (then the opponent's): the box follows the tower
        idle(p, session, lambda: len(session.moves) >= 1 and not session.turns.running)
        assert session.panels.layout.value == session.tower.layout() != typed


def test_bad_checkpoint_at_start_is_one_clear_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "damaged.safetensors"
    bad.write_bytes(b"this is not a checkpoint")
    assert main(["serve", "--port", str(free_port()), "--physics", "rules", "--checkpoint", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "damaged.safetensors" in err
    assert main(["serve", "--port", str(free_port()), "--checkpoint", str(tmp_path / "missing.pt")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_levels_out_of_range_is_refused():
    with pytest.raises(ValueError, match="--levels 40"):
        JengaApp(AppConfig(levels=40, physics="rules"))


# --- playing ---------------------------------------------------------------------

def test_click_a_block_plays_it_and_the_status_says_so(make_app):
    app = make_app()
    with connect(app)[0] as p:
        session = app.live_sessions()[0]
        assert "Moves: 0" in p.status() and "Blocks: 18" in p.status()
        p.click_node(block_name(session, (1, 0)))
        p.wait_until(lambda: "Moves: 1" in p.status(), 10)
        assert session.tower.levels[1] == 0b110
        assert session.tower.levels[-1] == 0b001  # the pulled block went on top
        assert "Blocks: 18" in p.status() and "Height: 7" in p.status()


def test_forbidden_click_says_why_and_changes_nothing(make_app):
    app = make_app()
    p, session = connect(app)
    with p:
        before = session.tower
        mark = p.mark()
        p.click_node(block_name(session, (5, 1)))  # the top level
        props = wait_notification(p, "top level", mark)
        assert "can't take" in props["title"]
        idle(p, session)  # the click has been handled to the end
        assert session.tower == before and "Moves: 0" in p.status()


def test_clicks_during_an_animation_are_refused_not_interleaved(make_app):
    app = make_app()
    p, session = connect(app, fast=False)
    with p:
        mark = p.mark()
        p.click_node(block_name(session, (1, 0)))
        p.wait_for(lambda r: r.message["type"] == "SetPositionMessage", 5, mark)
        p.click_node(block_name(session, (2, 0)))   # while the first still plays out
        wait_notification(p, "still playing out", mark)
        idle(p, session, lambda: "Moves: 1" in p.status())
        barrier(p)
        assert len(session.moves) == 1 and session.tower.levels[2] == 0b111
        assert "Moves: 1" in p.status()


def test_blocks_at_rest_are_not_sent_and_a_move_streams_frames(make_app):
    app = make_app()
    p, session = connect(app, fast=False)
    with p:
        moved = block_name(session, (2, 1))
        mark = p.mark()
        p.click_node(moved)
        idle(p, session, lambda: "Moves: 1" in p.status())
        poses = [r.message for r in p.received[mark:]
                 if r.message["type"] in ("SetPositionMessage", "SetOrientationMessage")]
        assert {m["name"] for m in poses} == {moved}, "blocks at rest were sent"
        # A one-second move at 30 frames/s; the first sub-0.25 mm nudges of a pull are not sent.
        assert len(session.timing.frame_times) >= 30
        frames = [m for m in poses if m["type"] == "SetPositionMessage"]
        assert len(frames) >= 25, f"a one-second move streamed only {len(frames)} frames"
        mark = p.mark()
        end = barrier(p)  # nothing moves once the move is over
        assert not [r for r in p.received[mark:end] if r.message["type"] == "SetPositionMessage"]


def test_agent_move_button_plays_the_shipped_agents_best_move_labelled(make_app):
    app = make_app()
    p, session = connect(app)
    with p:
        start = session.tower
        p.press("Agent move")
        p.wait_until(lambda: "Moves: 1" in p.status(), 10)
        agent = app.agents.get()
        assert not agent.is_fallback, "checkpoints/ ships a 6-level agent"
        assert session.moves[0][1] == "the agent (DQN)"
        assert session.moves[0][0] == tuple(agent.agent.best_move(start))


def test_agent_move_without_a_trained_agent_plays_a_random_move_and_says_so(make_app, tmp_path, monkeypatch):
    monkeypatch.setenv("JENGA_VIZ_CHECKPOINTS", str(tmp_path))  # a checkpoint folder with nothing in it
    app = make_app()
    p, session = connect(app)
    with p:
        assert app.agents.get().is_fallback
        p.press("Agent move")
        p.wait_until(lambda: "Moves: 1" in p.status(), 10)
        who = session.moves[0][1]
        assert "random" in who and "no trained agent" in who
        assert session.moves[0][0] in Tower.initial(6).legal_moves()
        assert any("random legal moves (fallback)" in t for t in p.markdown())


def test_undo_restores_the_position(make_app):
    app = make_app()
    p, session = connect(app)
    with p:
        start = session.tower
        p.click_node(block_name(session, (0, 0)))
        idle(p, session, lambda: "Moves: 1" in p.status())
        p.press("Undo")
        p.wait_until(lambda: "Moves: 0" in p.status(), 10)
        assert session.tower == start
        assert session.backend.poses()[0].shape == (18, 3)


def test_new_game_and_layout_import_export(make_app):
    app = make_app()
    p, session = connect(app)
    with p:
        p.set_value("GuiSliderMessage", "Levels", 4)
        p.wait_until(lambda: session.panels.levels.value == 4, SETUP_WAIT)
        p.press("New game")
        # New game shows the tower, then puts its layout in the Layout box and frames the
        # camera: a layout typed (or Import pressed) before it lets go would be overwritten
        # (or refused). This was the cause of the test's one timeout (issue #15).
        idle(p, session, lambda: "Blocks: 12" in p.status())
        # A bad layout: a notification saying what is wrong, and nothing changes.
        before = session.tower
        for bad in ("111 121 111", "../../etc/passwd", "__import__('os')"):
            mark = p.mark()
            p.set_value("GuiTextMessage", "Layout", bad)
            p.wait_until(lambda: session.panels.layout.value == bad, SETUP_WAIT)
            p.press("Import")
            wait_notification(p, "not imported", mark)
            idle(p, session)
            assert session.tower == before
        p.set_value("GuiTextMessage", "Layout", "011 111 111")
        p.wait_until(lambda: session.panels.layout.value == "011 111 111", SETUP_WAIT)
        p.press("Import")
        idle(p, session, lambda: "Blocks: 8" in p.status())
        assert session.tower == Tower.from_layout("011 111 111")
        mark = p.mark()
        p.press("Export")
        props = wait_notification(p, "exported", mark)
        assert "011 111 111" in props["body"]


def test_no_page_input_can_name_a_file():
    # The panel offers buttons, fixed choices, bounded numbers and layout text only.
    import inspect

    from jenga_viz.app import panels

    src = inspect.getsource(panels)
    assert "add_upload_button" not in src and "open(" not in src


def test_two_tabs_play_separate_games_and_a_new_tab_gets_a_fresh_one(make_app):
    app = make_app()
    a, sa = connect(app)
    b, sb = connect(app)
    with a, b:
        a.click_node(block_name(sa, (1, 0)))
        idle(a, sa, lambda: "Moves: 1" in a.status())
        barrier(b)  # anything A's move sent to B has arrived by now
        assert "Moves: 0" in b.status() and sb.tower == Tower.initial(6)
        # B's click on the same body name acts on B's game only.
        b.click_node(block_name(sb, (2, 2)))
        b.wait_until(lambda: "Moves: 1" in b.status(), 10)
        assert sa.tower.levels[2] == 0b111 and sb.tower.levels[1] == 0b111
    c, sc = connect(app)   # like a reloaded tab
    with c:
        assert "Moves: 0" in c.status()
        c.press("Agent move")
        c.wait_until(lambda: "Moves: 1" in c.status(), 10)


def versus(p: Probe, session, opponent: str) -> None:
    """Switch the tab to Versus against ``opponent`` and wait until the session has both."""
    p.set_value("GuiDropdownMessage", "Mode", "Versus")
    p.set_value("GuiDropdownMessage", "Opponent", opponent)
    p.wait_until(lambda: session.mode == "Versus" and session.strength == opponent, SETUP_WAIT)


def test_page_players_never_retry_a_block_that_stopped():
    """A tight block is not tried twice in one position: the solver used to push its one best
    block six times over, and random play could pick the same block again."""
    from jenga_viz.app import players

    tower = Tower.initial(6)
    info = players.AgentSlot().for_levels(6)
    rng = random.Random(0)
    best, _ = players.perfect_move(tower, rng)
    again, _ = players.perfect_move(tower, rng, exclude={best})
    assert again is not None and again != best
    greedy, who = players.agent_move(info, tower, rng)
    assert who == "DQN" and greedy == tuple(info.agent.best_move(tower))
    second, _ = players.agent_move(info, tower, rng, exclude={greedy})
    assert second == info.agent.ranked_moves(tower)[1][0]
    legal = set(tower.legal_moves())
    tried = set(list(legal)[:-1])
    assert {players.random_move(tower, random.Random(i), tried) for i in range(20)} == legal - tried
    for strength in ("random", "perfect", "DQN"):  # every legal block tried: nothing is left
        assert players.opponent_move(strength, info, tower, rng, exclude=legal)[0] is None


def test_versus_the_agent_replies_and_a_topple_decides(make_app):
    app = make_app()
    p, session = connect(app)
    with p:
        versus(p, session, "perfect")
        p.click_node(block_name(session, (0, 1)))
        idle(p, session, lambda: "Moves: 2" in p.status(), 15)
        assert "agent (perfect" in session.moves[1][1]
        # A pull the rules say topples the tower: you lose.
        level, slot = next(m for m in session.tower.legal_moves() if session.tower.play(m).collapsed)
        p.click_node(block_name(session, (level, slot)))
        p.wait_until(lambda: "the agent wins" in p.status(), 15)


def test_versus_dqn_is_the_self_play_agent_and_the_status_says_if_it_kept_the_win(make_app):
    app = make_app(levels=7)
    p, session = connect(app)
    with p:
        versus(p, session, "DQN")
        p.click_node(block_name(session, (0, 0)))
        # "Moves: 2" is shown as soon as the agent's move is played, the solver's note a moment later
        # (the tab lets go once the note is sent; the page may receive it a moment after that).
        idle(p, session, lambda: "Moves: 2" in p.status(), 20)
        assert "versus DQN" in session.moves[1][1]
        p.wait_until(lambda: "By the solver, the agent" in p.status(), 10)


def test_value_kept_note_follows_the_solver():
    from jenga_viz.app.players import value_kept_note
    from jenga_viz.solver import analyse

    lost = Tower.initial(6)  # n = 0 (mod 3): the player to move loses under perfect play
    assert "losing position" in value_kept_note(lost, lost.play(lost.safe_moves()[0]))
    # A position with both winning and losing safe moves, found by walking a seeded game.
    rng = random.Random(0)
    won = Tower.initial(7)
    while True:
        a = analyse(won)
        if a.mover_wins and set(a.safe_moves) - set(a.winning_moves):
            break
        won = won.play(rng.choice(a.safe_moves))
    good = a.winning_moves[0]
    bad = next(m for m in a.safe_moves if m not in a.winning_moves)
    assert "kept its winning position" in value_kept_note(won, won.play(good))
    assert "gave away a winning position" in value_kept_note(won, won.play(bad))
    risky = Tower.initial(4).play((1, 1))  # level 1 is [1,0,1]: pulling a side topples
    assert "toppled" in value_kept_note(risky, risky.play((1, 0)))


def test_watch_mode_plays_on_its_own(make_app):
    app = make_app()
    p, session = connect(app)
    with p:
        p.set_value("GuiDropdownMessage", "Mode", "Watch")
        p.wait_until(lambda: "Moves: 2" in p.status(), 20)
        p.set_value("GuiDropdownMessage", "Mode", "Solo")


def _expected_q_paint(session) -> tuple[list[tuple[int, int, int]], list[str], list[tuple[int, str]]]:
    """What the overlay must show for the session's position, worked out from the loaded agent: each
    block's colour (a legal move that stands: by its rank among those, best green to worst orange; one
    the rules say topples: red; else grey), the top three listed, and the labels 1, 2, 3 on their blocks."""
    from jenga_viz.app.overlays import Q_TOPPLES, q_colour
    from jenga_viz.app.scene import GREY
    from jenga_viz.app.session import fmt_move

    tower = session.tower
    q = session.app.agents.get().agent.q_values(tower)
    stands = {m: v for m, v in q.items() if not tower.play(m).collapsed}
    rank = {m: 1 + sum(w > v for w in stands.values()) for m, v in stands.items()}
    worst = max(rank.values())
    slots = [tuple(s) for s in session.backend.block_slots()]
    colours = [q_colour(1 - (rank[s] - 1) / (worst - 1)) if s in rank else Q_TOPPLES if s in q else GREY
               for s in slots]
    top = sorted(q.items(), key=lambda kv: -kv[1])[:3]
    return (colours, [f"{i + 1}. {fmt_move(m)}: {v:.3f}" for i, (m, v) in enumerate(top)],
            [(slots.index(m), str(i + 1)) for i, (m, _) in enumerate(top)])


def _labels_sent(p: Probe, since: int = 0) -> dict[str, tuple[str, list[float]]]:
    """The labels the tab was sent and shows (node name -> its text and position)."""
    labels: dict[str, dict] = {}
    for r in p.received[since:]:
        m = r.message
        if m["type"] == "LabelMessage":
            labels[m["name"]] = {"text": m["props"]["text"], "position": None, "visible": True}
        elif m.get("name") in labels:
            label = labels[m["name"]]
            if m["type"] == "SceneNodeUpdateMessage" and "text" in m["updates"]:
                label["text"] = m["updates"]["text"]
            elif m["type"] == "SetPositionMessage":
                label["position"] = list(m["position"])
            elif m["type"] == "SetSceneNodeVisibilityMessage":
                label["visible"] = m["visible"]
    return {k: (v["text"], v["position"]) for k, v in labels.items() if v["visible"]}


def test_q_overlay_paints_by_rank_marks_the_top_three_and_greys_forbidden(make_app):
    from jenga_viz.app.overlays import Q_TOPPLES
    from jenga_viz.app.scene import GREY

    app = make_app()  # the shipped 6-level agent
    p, session = connect(app)
    with p:
        assert not app.agents.get().is_fallback
        p.set_value("GuiCheckboxMessage", "Q-values", True)
        p.wait_until(lambda: any("Top moves (Q)" in t for t in p.markdown()), 10)
        colours, top, labels = _expected_q_paint(session)
        shown = next(t for t in p.markdown() if "Top moves (Q)" in t)
        assert all(line in shown for line in top), (top, shown)
        # The list is sent before the blocks are painted: wait for the paint, not for a fast machine.
        p.wait_until(lambda: [session.scene.colour_of(i) for i in range(len(colours))] == colours, 10)
        assert len(set(colours)) >= 6  # a rank scale: the 15 legal blocks do not share a colour
        slots = session.backend.block_slots()
        assert session.scene.colour_of(slots.index((5, 0))) == GREY       # the top level: forbidden
        assert "rank among the 15 moves that stand" in session.panels.q_legend.content
        # The labels 1, 2, 3 sit on the agent's top three blocks, the ones the panel lists.
        p.wait_until(lambda: sorted(t for t, _ in _labels_sent(p).values()) == ["1", "2", "3"], 5)
        assert session.scene.labels_shown == labels
        pos, _ = session.backend.poses()
        for k, (body, text) in enumerate(labels):
            assert _labels_sent(p)[f"/labels/{k}"] == (text, pytest.approx(list(pos[body]), abs=1e-3))
        # After a move the top is unfinished, so the level under it turns grey too; level 0 is 101
        # now, and its side blocks topple the tower: red, off the scale.
        p.click_node(block_name(session, (0, 1)))
        idle(p, session, lambda: "Moves: 1" in p.status())  # the overlay is repainted after the status
        colours, top, labels = _expected_q_paint(session)
        p.wait_until(lambda: [session.scene.colour_of(i) for i in range(len(colours))] == colours, 10)
        slots = session.backend.block_slots()
        assert session.scene.colour_of(slots.index((5, 0))) == GREY       # under the unfinished top
        assert session.scene.colour_of(slots.index((6, 0))) == GREY       # the new top
        assert session.scene.colour_of(slots.index((0, 0))) == Q_TOPPLES  # by the rules
        p.wait_until(lambda: all(line in next((t for t in p.markdown() if "Top moves (Q)" in t), "")
                                 for line in top), 10)
        p.wait_until(lambda: session.scene.labels_shown == labels, 10)
        p.set_value("GuiCheckboxMessage", "Q-values", False)
        p.wait_until(lambda: [session.scene.colour_of(i) for i in range(len(colours))] != colours, 5)
        p.wait_until(lambda: not any("Top moves (Q)" in t for t in p.markdown()), 5)  # the list goes too
        p.wait_until(lambda: _labels_sent(p) == {}, 5)  # and the labels
        assert session.scene.labels_shown == []


def test_inspect_shows_a_blocks_q_value_and_rank_and_pulls_nothing(make_app):
    app = make_app()
    p, session = connect(app)
    with p:
        start = session.tower
        q = app.agents.get().agent.q_values(start)
        # The best move below the top value (equal values share a rank: the agent may tie its best).
        second = max((m for m in q if q[m] < max(q.values())), key=lambda m: q[m])
        rank = 1 + sum(v > q[second] for v in q.values())
        p.set_value("GuiCheckboxMessage", "Inspect", True)
        p.wait_until(lambda: session.overlays.inspect_on, 5)
        p.click_node(block_name(session, second))
        want = f"Q-value {q[second]:.3f} · rank {rank} of {len(q)} legal moves"
        p.wait_until(lambda: any(want in t for t in p.markdown()), 10)
        p.click_node(block_name(session, (5, 1)))  # the top level: no Q-value, and still nothing pulled
        p.wait_until(lambda: any("Not a legal move: level 5 is the top level." in t for t in p.markdown()), 10)
        barrier(p)
        assert session.tower == start and session.moves == [] and "Moves: 0" in p.status()
        p.set_value("GuiCheckboxMessage", "Inspect", False)
        p.wait_until(lambda: not any("**Inspect:" in t for t in p.markdown()), 5)
        p.click_node(block_name(session, second))  # Inspect off: a click pulls again
        p.wait_until(lambda: "Moves: 1" in p.status(), 10)


def test_without_a_trained_agent_the_page_says_so_instead_of_showing_q_values(make_app):
    app = make_app()
    app.agents = type(app.agents)(use_shipped=False)  # no agent, whatever is on disk
    p, session = connect(app)
    with p:
        p.set_value("GuiCheckboxMessage", "Q-values", True)
        p.wait_until(lambda: any("no trained agent is loaded" in t for t in p.markdown()), 10)


def test_damaged_checkpoint_from_the_trainer_keeps_the_agent_and_says_why(make_app, tmp_path):
    app = make_app()
    before = app.agents.get()
    p, session = connect(app)
    with p:
        bad = tmp_path / "step_000100.safetensors"
        bad.write_bytes(b"\x00garbage")
        mark = p.mark()
        app.new_checkpoint(bad, {})
        props = wait_notification(p, "could not be loaded", mark)
        assert "step_000100" in props["body"]
        assert app.agents.get() is before
        p.press("Agent move")   # the page still works with the previous agent
        p.wait_until(lambda: "Moves: 1" in p.status(), 10)
        assert session.moves[0][1] == "the agent (DQN)"


def test_physics_cap_sends_later_tabs_to_the_rules_engine(make_app):
    app = make_app(physics="pybullet", physics_cap=1, levels=4)
    a, sa = connect(app)
    b, sb = connect(app)
    with a, b:
        assert sa.backend.name == "pybullet"
        assert sb.backend.name == "rules"
        wait_notification(b, "rules engine")
        assert "rules engine" in b.status()
        b.click_node(block_name(sb, (0, 0)))
        b.wait_until(lambda: "Moves: 1" in b.status(), 10)
    # The first tab's slot is freed when it goes away.
    a.wait_until(lambda: app.physics_games == 0, 20)


def test_a_physics_move_streams_and_settles(make_app):
    app = make_app(physics="pybullet", levels=4)
    p, session = connect(app, fast=False)
    with p:
        mark = p.mark()
        p.click_node(block_name(session, (1, 0)))
        p.wait_until(lambda: "Moves: 1" in p.status(), 20)
        assert session.tower.levels[1] == 0b110
        # Real time at 30 frames/s: a teleport move is a few tenths of a second of simulation.
        assert len(session.timing.frame_times) >= 4, "the simulation's frames were not streamed"
        moved = {r.message["name"] for r in p.received[mark:] if r.message["type"] == "SetPositionMessage"}
        assert block_name(session, (session.tower.top, 0)) in moved  # the pulled block, now on top


def test_background_training_feeds_the_page_and_can_pause(make_app, tmp_path):
    from jenga_viz.agent.checkpoint import read_metadata

    app = make_app(levels=4, train=True, train_dir=tmp_path,
                   train_options=TRAIN_AT_NORMAL_PRIORITY + (("eval_every", 128), ("learning_starts", 64), ("num_envs", 8)))
    p, session = connect(app)
    with p:
        assert app.trainer.wait_for_checkpoints(2, 60), app.trainer.text()
        # The page keeps playing the best agent (the shipped 14-of-14 one: a trainer checkpoint
        # replaces it only by validating better) and shows the trainer's latest beside it.
        p.wait_until(lambda: any("Latest trainer checkpoint: step" in t for t in p.markdown()), 10)
        best, latest = app.agents.get(), app.agents.latest()
        assert "shipped" in best.label and best.metadata["validation_score"] == 14
        assert latest is not None and "trainer" in latest.label and latest.metadata["levels"] == 4
        assert session.agent_info() is best
        p.wait_until(lambda: any("Training" in t and "checkpoints" in t for t in p.markdown()), 10)
        # (The probe does not decode the plot's binary arrays: read what the tab's plot holds.)
        p.wait_until(lambda: len(session.panels.plot.data[0]) >= 1, 10)  # the validation plot got data
        # The person can choose the latest checkpoint instead.
        p.set_value("GuiDropdownMessage", "Play with", "latest")
        p.wait_until(lambda: any("(playing it)" in t for t in p.markdown()), 10)
        assert "trainer" in session.agent_info().label
        p.press("Agent move")
        p.wait_until(lambda: "Moves: 1" in p.status(), 10)
        assert session.moves[0][1] == "the agent (DQN)"
        p.press("Pause training")
        p.wait_until(lambda: app.trainer.paused and not app.trainer.running, 20)
        n, paused_at = app.trainer.checkpoints, read_metadata(app.trainer.out)["step"]
        p.press("Resume training")
        assert app.trainer.wait_for_checkpoints(n + 1, 60)
        # The resumed run started where the pause left the checkpoint: nothing trained meanwhile.
        assert f"resumed at step {paused_at})" in app.trainer.text(), (paused_at, app.trainer.text())
        # A damaged file where the trainer writes: the page keeps the agents it has.
        p.press("Pause training")
        p.wait_until(lambda: app.trainer.paused and not app.trainer.running, 20)
        before, before_latest = app.agents.get(), app.agents.latest()
        app.trainer.out.write_bytes(b"damaged")
        app.new_checkpoint(app.trainer.out, {})
        assert app.agents.get() is before and app.agents.latest() is before_latest


def test_the_agent_panel_says_how_the_shipped_agent_plays_from_random_positions(make_app):
    """The shipped agent's line names its check on 500 random positions (from its checkpoint's metadata)."""
    app = make_app(levels=6)
    p, session = connect(app)
    with p:
        md = session.agent_info().metadata["random_starts"]
        want = f"optimal from {100 * md['optimal_share']:.1f} % of {md['positions']} random positions (checked by the solver)"
        assert md["positions"] == 500 and md["optimal_share"] >= 0.99
        p.wait_until(lambda: any(want in t for t in p.markdown()), 10)


def test_training_starts_from_the_page_of_a_server_started_without_train(make_app, tmp_path):
    """Start training in the Training panel: the server's one trainer learns the tab's height on the
    world chosen; the curve and the checkpoint line follow as with --train; a second start, or a
    world the page does not offer, is refused with a notification and nothing changes."""
    app = make_app(levels=4, train_dir=tmp_path,
                   train_options=TRAIN_AT_NORMAL_PRIORITY + (("eval_every", 128), ("learning_starts", 64), ("num_envs", 8)))
    p, session = connect(app)
    with p:
        assert app.trainer is None
        p.wait_until(lambda: any("not running" in t and "Start training" in t for t in p.markdown()), 10)
        since = p.mark()
        p.set_value("GuiDropdownMessage", "Train on", "nonsense")  # not one the page offers
        p.press("Start training")
        wait_notification(p, "Train on not changed", since)
        assert app.trainer is None
        p.set_value("GuiDropdownMessage", "Train on", "rules")
        p.press("Start training")
        p.wait_until(lambda: app.trainer is not None, 10)
        trainer = app.trainer
        assert (trainer.levels, trainer.physics) == (4, "rules") and trainer.out.parent == tmp_path
        assert trainer.wait_for_checkpoints(2, 60), trainer.text()
        p.wait_until(lambda: any("Latest trainer checkpoint: step" in t for t in p.markdown()), 10)
        p.wait_until(lambda: len(session.panels.plot.data[0]) >= 1, 10)
        assert session.panels.start_training.disabled and not session.panels.pause.disabled
        # A second start (another tab, or this one's request on the wire) is refused; the trainer stays.
        since = p.mark()
        session.training.start("pybullet")
        wait_notification(p, "Training not started", since)
        assert app.trainer is trainer and trainer.physics == "rules"
        p.press("Pause training")
        p.wait_until(lambda: trainer.paused and not trainer.running, 20)
        # A tab that connects now sees the trainer's line and its paused buttons.
        q, later = connect(app)
        with q:
            q.wait_until(lambda: any("Training" in t and "checkpoints" in t for t in q.markdown()), 10)
            assert later.panels.start_training.disabled and not later.panels.resume.disabled


def test_the_page_keeps_the_best_validated_agent(tmp_path):
    """AgentSlot.offer with real checkpoint files: a trainer checkpoint is always the latest,
    and the best only when it validates strictly better than the best so far."""
    from jenga_viz.agent.checkpoint import save_checkpoint
    from jenga_viz.agent.network import NetConfig, QNetwork
    from jenga_viz.app.players import AgentSlot

    def checkpoint(name: str, score: int):
        return save_checkpoint(tmp_path / name, QNetwork(NetConfig.for_levels(4)), {"validation_score": score})

    from jenga_viz.agent.api import default_checkpoint

    slot = AgentSlot()
    shipped = slot.load(default_checkpoint(4), "shipped", levels=4)   # what the server does at start
    assert shipped.metadata["validation_score"] == 14 and slot.latest() is None
    worse = checkpoint("worse.safetensors", 9)
    latest, became_best = slot.offer(worse, "trainer")
    assert not became_best and slot.get() is shipped and slot.latest() is latest
    assert slot.for_levels(4) is shipped and slot.for_levels(4, "latest") is latest
    assert slot.for_levels(5, "latest").metadata["levels"] == 5   # the latest is for 4 levels only
    latest, became_best = slot.offer(checkpoint("tie.safetensors", 14), "trainer")
    assert not became_best and slot.get() is shipped      # a tie keeps the incumbent

    empty = AgentSlot(use_shipped=False)
    first, became_best = empty.offer(worse, "trainer")    # no agent yet: the first checkpoint is the best
    assert became_best and empty.get().metadata["validation_score"] == 9
    _, became_best = empty.offer(checkpoint("better.safetensors", 12), "trainer")
    assert became_best and empty.get().metadata["validation_score"] == 12
    with pytest.raises(ValueError):
        empty.offer(tmp_path / "missing.safetensors", "trainer")
    assert empty.get().metadata["validation_score"] == 12


def test_a_checkpoint_write_that_fails_is_a_warning_and_training_goes_on(make_app, tmp_path):
    # A folder where the checkpoint file should go: every write fails (as root, chmod would not).
    (tmp_path / "serve-levels-04.safetensors").mkdir()
    app = make_app(levels=4, train=True, train_dir=tmp_path,
                   train_options=TRAIN_AT_NORMAL_PRIORITY + (("eval_every", 128), ("learning_starts", 64), ("num_envs", 8)))
    p, session = connect(app)
    with p:
        # The training panel says so (a tab open when the write fails also gets a notification).
        p.wait_until(lambda: any("warning: checkpoint" in t and "could not be written" in t
                                 for t in p.markdown()), 60)
        assert app.trainer.running and app.trainer.error is None
        p.press("Agent move")
        # (30 s, not 10: the trainer shares this process; with the machine's two cores busy beside it
        # this test failed once, which of its waits was not recorded)
        p.wait_until(lambda: "Moves: 1" in p.status(), 30)


def test_switching_engine_mid_game_keeps_the_position(make_app):
    app = make_app(levels=4)
    p, session = connect(app)
    with p:
        p.click_node(block_name(session, (0, 1)))
        idle(p, session, lambda: "Moves: 1" in p.status())
        position = session.tower
        p.set_value("GuiDropdownMessage", "Physics", "pybullet")
        idle(p, session, lambda: session.backend.name == "pybullet" and "Engine: pybullet" in p.status(), 20)
        assert session.tower == position and "Moves: 1" in p.status()
        p.press("Undo")   # undo rebuilds the physics from the rules state
        p.wait_until(lambda: "Moves: 0" in p.status(), 20)
        assert session.tower == Tower.initial(4) and session.backend.name == "pybullet"


def test_hint_shows_the_solvers_moves_beside_the_agents_choice(make_app):
    from jenga_viz.solver import analyse

    app = make_app()
    app.agents = type(app.agents)(use_shipped=False)
    p, session = connect(app)
    with p:
        p.press("Hint")
        p.wait_until(lambda: any(t.startswith("**Hint**") for t in p.markdown()), 10)
        text = next(t for t in p.markdown() if t.startswith("**Hint**"))
        a = analyse(session.tower)
        assert f"({a.max_moves} more)" in text
        assert ", ".join(f"({m[0]}, {m[1]})" for m in a.longest_moves[:3]) in text
        assert "Agent's choice (random (no trained agent))" in text


def test_checkpoint_for_another_height_is_refused_at_start(capsys):
    from jenga_viz.agent.api import default_checkpoint

    path = default_checkpoint(4)
    assert path.is_file(), f"the shipped 4-level agent is missing: {path}"
    assert main(["serve", "--levels", "6", "--physics", "rules", "--port", str(free_port()),
                 "--checkpoint", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "4 levels, not 6" in err


def test_a_train_dir_that_is_not_a_folder_is_refused_in_one_line(capsys, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    for train in (["--train"], []):  # without --train it is where the page's Start training writes
        assert main(["serve", "--physics", "rules", "--port", str(free_port()), *train,
                     "--train-dir", str(blocker / "sub")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "cannot use" in err and "training output" in err
        assert blocker.read_text() == "not a folder"


def test_two_training_servers_never_share_a_checkpoint_file(make_app):
    """Without --train-dir each server trains into a folder of its own."""
    a = make_app(levels=4, physics="rules", train=True, train_options=TRAIN_AT_NORMAL_PRIORITY + (("eval_every", 128),))
    b = make_app(levels=4, physics="rules", train=True, train_options=TRAIN_AT_NORMAL_PRIORITY + (("eval_every", 128),))
    assert a.trainer.out != b.trainer.out
    assert a.trainer.out.parent.is_dir() and b.trainer.out.parent.is_dir()


def test_pybullet_games_play_the_shipped_pybullet_agent_and_say_so(tmp_path, monkeypatch):
    """In a pybullet game the agent trained on pybullet plays where one is shipped; else the rules agent."""
    import shutil

    from jenga_viz.agent.api import checkpoint_dir
    from jenga_viz.agent.checkpoint import read_checkpoint, save_checkpoint
    from jenga_viz.app.players import AgentSlot

    for name in ("dqn-levels-04.safetensors", "dqn-levels-05.safetensors"):
        shutil.copy(checkpoint_dir() / name, tmp_path / name)
    ck = read_checkpoint(tmp_path / "dqn-levels-04.safetensors")
    # As the shipped pybullet agents are: fine-tuned from the rules agent (the label reads it from the metadata).
    save_checkpoint(tmp_path / "dqn-pybullet-levels-04.safetensors", ck.net,
                    dict(ck.metadata, trained_on="pybullet", validated_on="pybullet", validation_score=14.0,
                         init="none"))
    monkeypatch.setenv("JENGA_VIZ_CHECKPOINTS", str(tmp_path))
    slot = AgentSlot()
    rules = slot.load(tmp_path / "dqn-levels-04.safetensors", "shipped dqn-levels-04.safetensors", levels=4,
                      shipped=True)
    physical = slot.for_levels(4, physics=True)
    assert physical is not rules and "dqn-pybullet-levels-04" in physical.label
    assert "trained on pybullet from scratch, validated on pybullet" in physical.label
    assert slot.for_levels(4) is rules and "dqn-pybullet" not in rules.label
    # No pybullet agent shipped for 5 levels: the rules agent plays the pybullet game.
    assert "dqn-levels-05" in slot.for_levels(5, physics=True).label
    # A trainer checkpoint validated on pybullet with the same score takes over (judged in the world shown) ...
    trained = save_checkpoint(tmp_path / "t.safetensors", ck.net,
                              dict(ck.metadata, trained_on="pybullet", validated_on="pybullet"))
    latest, became_best = slot.offer(trained, "trainer (t.safetensors)", levels=4)
    assert became_best and slot.for_levels(4, physics=True).label == latest.label
    assert "trained on pybullet" in latest.label


def test_the_training_line_says_what_the_trainer_learns_on():
    from jenga_viz.app.training import TrainerService

    assert "on the rules" in TrainerService(4).text()
    line = TrainerService(4, physics="pybullet").text()
    assert "on pybullet, in a child process" in line
    with pytest.raises(ValueError, match="rules or pybullet"):
        TrainerService(4, physics="gazebo")


def test_mode_stops_watch_within_a_second_and_says_so(make_app):
    import time

    app = make_app()
    p, session = connect(app, fast=False)  # speed 1: a move plays out for a second
    with p:
        p.set_value("GuiDropdownMessage", "Mode", "Watch")
        p.wait_until(lambda: session.turns.running and len(session.moves) >= 1, 20)  # a move in flight
        t0 = time.perf_counter()
        p.set_value("GuiDropdownMessage", "Mode", "Solo")
        p.wait_until(lambda: "Watch stopped." in p.status(), 5)
        p.wait_until(lambda: not session.turns.running and not session.watch.thread.is_alive(), 5)
        took = time.perf_counter() - t0
        assert took <= latency_limit(1.0), f"Watch took {took:.2f} s to stop"
        n = len(session.moves)
        assert "**Solo**" in p.status()
        barrier(p)
        assert len(session.moves) == n  # and it makes no more moves


def test_watch_plays_a_game_to_the_rules_end_and_starts_another(make_app):
    """Watch plays by the game driver: the shipped 3-level agent plays the optimum (8 moves), the
    rules end the game there (no safe move is left), and a new game starts."""
    app = make_app(levels=3)
    p, session = connect(app)
    with p:
        p.set_value("GuiDropdownMessage", "Mode", "Watch")
        p.wait_until(lambda: "No safe move is left after 8 moves (optimum 8)" in p.status(), 60)
        assert not session.tower.collapsed and session.tower.is_terminal() and len(session.moves) == 8
        p.wait_until(lambda: "Moves: 0" in p.status(), 30)  # a new game
        p.set_value("GuiDropdownMessage", "Mode", "Solo")
        idle(p, session, lambda: "Watch stopped." in p.status())
