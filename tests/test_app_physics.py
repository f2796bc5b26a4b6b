"""The page's physical game (issues 11 and 12), seen from a tab over viser's websocket protocol.

What a user would see go wrong: the Risk overlay paints nothing, or paints the position
before the last move; a click waits behind a preview; a push drags the tower with no word
about the force; a tight block is pushed through; the agent plays the move the physics
says topples; the tower grows out of the picture.
"""

from __future__ import annotations

import json
import re

import pytest
from loadproof import SETUP_WAIT, latency_limit

from jenga_viz.app.overlays import RISK_FALLS, RISK_PENDING
from jenga_viz.app.scene import GREY
from test_app import block_name, connect, idle, wait_notification

pytestmark = pytest.mark.timeout(240)


def risk_line(p) -> str:
    return next((t for t in p.markdown() if t.startswith("Preview:")), "")


def test_risk_paints_every_legal_block_by_its_preview(app_factory):
    app = app_factory(physics="pybullet", levels=6)
    p, session = connect(app)
    with p:
        p.click_node(block_name(session, (2, 1)))  # level 2 is now 101: pulling a side topples
        p.wait_until(lambda: "Moves: 1" in p.status(), 20)
        idle(p, session)
        p.set_value("GuiCheckboxMessage", "Risk", True)
        p.wait_until(lambda: re.fullmatch(r"Preview: \d+ of \d+ moves topple", risk_line(p)) is not None, 180)
        legal = session.tower.legal_moves()
        falls = {m for m in legal if session.tower.play(m).collapsed}
        assert risk_line(p) == f"Preview: {len(falls)} of {len(legal)} moves topple"
        assert falls == {(2, 0), (2, 2)}
        for i, slot in enumerate(session.backend.block_slots()):
            colour = session.scene.colour_of(i)
            if slot in falls:
                assert colour == RISK_FALLS, slot
            elif slot in legal:
                assert colour not in (RISK_FALLS, RISK_PENDING), slot
                assert colour[1] > colour[0]  # green to yellow: stands
        assert "topples the tower" in session.panels.risk_legend.content and session.panels.risk_legend.visible


def test_clicks_during_a_preview_still_play_and_no_stale_preview_is_shown(app_factory):
    app = app_factory(physics="pybullet", levels=12)
    p, session = connect(app)
    with p:
        p.set_value("GuiCheckboxMessage", "Risk", True)
        p.wait_until(lambda: "previewed" in risk_line(p), 30)  # the preview of 33 moves is under way
        mark = p.mark()
        p.click_node(block_name(session, (1, 0)))
        p.wait_until(lambda: "Moves: 1" in p.status(), 20)
        assert not any(r.message["type"] == "NotificationShowMessage" and "wait" in r.message["props"]["title"].lower()
                       for r in p.received[mark:])
        idle(p, session)
        legal = session.tower.legal_moves()
        falls = {m for m in legal if session.tower.play(m).collapsed}  # (1, 1) now leaves level 1 on one block
        p.wait_until(lambda: risk_line(p) == f"Preview: {len(falls)} of {len(legal)} moves topple", 90)
        # Every block is painted for the new position: the pulled block's level now has two,
        # and its blocks (like every legal one) show this position's verdict; the rest are grey.
        assert session.tower.levels[1] == 0b110 and (1, 1) in falls
        for i, slot in enumerate(session.backend.block_slots()):
            colour = session.scene.colour_of(i)
            if slot in falls:
                assert colour == RISK_FALLS, slot
            elif slot in legal:
                assert colour not in (RISK_FALLS, RISK_PENDING) and colour[1] > colour[0], slot
            else:
                assert colour == GREY, slot


def test_a_push_shows_the_force_and_a_tight_block_is_stopped(app_factory):
    # 12 levels, seed 0 (a fresh game): block (6, 0) is tight; a plain push drags the tower.
    app = app_factory(physics="pybullet", levels=12, extract="push")
    p, session = connect(app)
    with p:
        assert session.careful
        p.click_node(block_name(session, (6, 0)))
        p.wait_until(lambda: "Tight block" in p.status(), 30)
        idle(p, session)
        assert "Moves: 0" in p.status()
        assert re.search(r"stopped after \d+ mm at \d+\.\d N", p.status())
        assert any(re.fullmatch(r"Peak force: \d+\.\d\d N", t) for t in p.markdown())
        assert session.tower.levels[6] == 0b111  # the rules state is unchanged
        p.click_node(block_name(session, (6, 2)))  # tight too in this tower: stopped, the force shown again
        p.wait_until(lambda: "Tight block level 6, slot 2" in p.status(), 30)
        idle(p, session)
        assert "Moves: 0" in p.status() and session.tower.levels[6] == 0b111
        assert any(re.fullmatch(r"Peak force: \d+\.\d\d N", t) for t in p.markdown())


def test_a_tight_block_a_careful_push_stopped_at_comes_out_with_a_tap(app_factory):
    # 8 levels, seed 0: (6, 0) is tight and the shipped agent's first choice.
    app = app_factory(physics="pybullet", levels=8, extract="push")
    p, session = connect(app)
    with p:
        p.click_node(block_name(session, (6, 0)))
        p.wait_until(lambda: "Tight block" in p.status(), 30)
        idle(p, session)
        assert "or tap it (Extraction: tap)" in p.status() and not session.panels.careful.disabled
        p.set_value("GuiDropdownMessage", "Extraction", "tap")
        p.wait_until(lambda: session.extract == "tap", SETUP_WAIT)
        idle(p, session, lambda: session.panels.careful.disabled)  # a tap cannot stop halfway
        # The agent, checking taps now, takes the block the push stopped at: a tap gets it out.
        p.press("Agent move")
        p.wait_until(lambda: "Moves: 1" in p.status(), 120)
        idle(p, session)
        assert session.moves[-1][0] == (6, 0) and "physics-checked" in session.moves[-1][1]
        assert "overruled" not in p.status() and session.tower.levels[6] == 0b110
        # (6, 2), tapped by hand, comes out too.
        p.click_node(block_name(session, (6, 2)))
        p.wait_until(lambda: "Moves: 2" in p.status(), 30)
        idle(p, session)
        assert session.tower.levels[6] == 0b010 and not session.game_over and "pybullet (tap)" in p.status()
        assert any(re.fullmatch(r"Peak force: \d+\.\d\d N", t) for t in p.markdown())
        p.set_value("GuiCheckboxMessage", "Risk", True)
        p.wait_until(lambda: re.fullmatch(r"Preview: \d+ of \d+ moves topple", risk_line(p)) is not None, 180)
        assert "would stop" not in session.panels.risk_legend.content  # a tap never stops


def test_feel_extraction_taps_out_a_block_its_careful_push_stopped_at(app_factory):
    # 12 levels, seed 0: (6, 0) is tight (above). With Extraction: feel one click does what the
    # test above does by hand: the careful push stops, the block goes back, and it is tapped out.
    app = app_factory(physics="pybullet", levels=12, extract="feel")
    p, session = connect(app)
    with p:
        assert session.panels.careful.disabled  # feel is careful already
        p.click_node(block_name(session, (6, 0)))
        p.wait_until(lambda: "Moves: 1" in p.status(), 60)
        idle(p, session)
        assert "Tight block: the careful push stopped, so it was tapped out." in p.status()
        assert "pybullet (feel)" in p.status() and session.tower.levels[6] == 0b110
        assert any(re.fullmatch(r"Peak force: \d+\.\d\d N", t) for t in p.markdown())
        p.click_node(block_name(session, (1, 0)))  # loose: the careful push runs through, no tap
        p.wait_until(lambda: "Moves: 2" in p.status(), 60)
        idle(p, session)
        assert "tapped out" not in p.status() and session.tower.levels[1] == 0b110


def test_the_agent_skips_a_move_the_physics_check_rejects(app_factory):
    # The shipped 8-level agent's first choice is (6, 0): tight in this tower (seed 0).
    app = app_factory(physics="pybullet", levels=8, extract="push")
    p, session = connect(app)
    with p:
        first = max(session.agent_info().agent.q_values(session.tower).items(), key=lambda kv: kv[1])[0]
        assert first == (6, 0)
        mark = p.mark()
        p.press("Agent move")
        # The click is answered at once: the status says what the agent is doing meanwhile.
        p.wait_for(lambda r: r.message.get("type") == "GuiUpdateMessage"
                   and "checking its top choices in the physics" in str(r.message), 10, mark)
        p.wait_until(lambda: "Moves: 1" in p.status(), 120)
        # The note comes in the status update after the move's own: wait for it, not just the lock.
        idle(p, session, lambda: "overruled the network" in p.status())
        assert "(6, 0)" in p.status()
        assert "checking its top choices" not in p.status()
        assert session.moves[-1][0] != (6, 0) and "physics-checked" in session.moves[-1][1]
        assert session.tower.levels[6] == 0b111


def test_watch_and_versus_play_the_physics_checked_agent(app_factory):
    """Watch and the Versus DQN take the same checked move as Agent move (not the raw network's)."""
    from test_app import versus

    app = app_factory(physics="pybullet", levels=8, extract="push")
    p, session = connect(app)
    with p:
        p.set_value("GuiDropdownMessage", "Mode", "Watch")
        p.wait_until(lambda: len(session.moves) >= 1, 120)
        p.set_value("GuiDropdownMessage", "Mode", "Solo")
        idle(p, session)
        # The network's first choice (6, 0) is tight in this tower (seed 0): Watch played another.
        assert session.moves[0][0] != (6, 0) and "physics-checked" in session.moves[0][1]
    app = app_factory(physics="pybullet", levels=6)
    p, session = connect(app)
    with p:
        versus(p, session, "DQN")
        p.click_node(block_name(session, (0, 1)))
        idle(p, session, lambda: "Moves: 2" in p.status(), 120)
        assert session.moves[0][1] == "you" and "DQN, physics-checked" in session.moves[1][1]


def test_a_stuck_checked_agent_tries_tight_blocks_and_then_says_so(app_factory):
    """Careful pushes, seed 0: after (4, 1) of :data:`TIGHT_LAYOUT` no push stands (the position
    the checked agent reaches from the fresh 4-level tower in 7 moves). Agent move then tries the
    pushes its preview says would only stop (six a press), never one that topples; none comes
    out, and it says it is stuck. Watch ends the game with that line (then starts anew)."""
    from jenga_viz.app.session import ALL_STOPPED

    p, session = on_layout(app_factory, TIGHT_LAYOUT)
    with p:
        p.click_node(block_name(session, (4, 1)))
        idle(p, session, lambda: "Moves: 1" in p.status(), 60)
        tower = session.tower
        p.press("Agent move")  # six tight blocks tried, none came out
        idle(p, session, lambda: "careful pushes all stopped" in p.status(), 120)
        assert len(session.game.tried) == 6
        mark = p.mark()
        p.press("Agent move")  # the rest
        notice = wait_notification(p, "The agent is stuck", mark, 120)
        idle(p, session)
        assert "stopped at a tight block" in notice["body"] and len(session.game.tried) == 8
        assert ALL_STOPPED in p.status() and "Moves: 1" in p.status() and len(session.moves) == 1
        assert session.tower == tower and not tower.collapsed
        p.set_value("GuiDropdownMessage", "Mode", "Watch")
        shown: list[str] = []  # the status as the tab saw it (Watch starts a new game soon after)

        def stuck_shown() -> bool:
            shown.append(p.status())
            return f"**{ALL_STOPPED}" in shown[-1]

        p.wait_until(stuck_shown, 60)
        assert "Moves: 1" in shown[-1] and "fell" not in shown[-1]


#: Careful pushes, seed 0: after (4, 1) every push of the mover's would stop at a tight block.
TIGHT_LAYOUT = "111 111 011 101 010 010"


def on_layout(app_factory, layout: str, opponent: str | None = None):
    """A tab playing from ``layout`` (pybullet, careful pushes): Solo, or Versus against ``opponent``."""
    from test_app import versus

    app = app_factory(physics="pybullet", levels=4, extract="push")
    p, session = connect(app)
    if opponent is not None:
        versus(p, session, opponent)
    p.set_value("GuiTextMessage", "Layout", layout)
    p.wait_until(lambda: session.panels.layout.value == layout, SETUP_WAIT)
    mark = p.mark()
    p.press("Import")  # the same 12 blocks as the 4-level tower: wait for the import's own word
    wait_notification(p, "Position imported", mark, 30)
    idle(p, session)
    assert session.tower.layout() == layout
    return p, session


@pytest.mark.slow  # 30-90 s: eight physics-checked tries; the default suite has the random opponent's turn
def test_in_versus_a_stuck_agent_loses_and_a_tight_block_keeps_your_turn(app_factory):
    """Versus on careful pushes: a push of yours that stops at a tight block is no move (the agent
    used to take its turn all the same); when every push the agent tries stops, it cannot finish
    its turn and you win (this layout, seed 0: after you pull (4, 1), all 8 stop; the agent's
    turn is not capped at Agent move's six tries, so it is played out). The default suite shows
    the same with the random opponent (below) and the checked agent's stuck turn in Solo."""
    from jenga_viz.app import game as game_module, session as session_module

    assert game_module.MAX_AGENT_TRIES < 8  # the cap that Agent move has and the turn must not
    p, session = on_layout(app_factory, TIGHT_LAYOUT, "DQN")
    with p:
        p.click_node(block_name(session, (0, 1)))  # tight: stops, and it is still your turn
        idle(p, session, lambda: "Tight block level 0, slot 1" in p.status(), 60)
        assert session.moves == [] and session.game_over is None
        p.click_node(block_name(session, (4, 1)))
        idle(p, session, lambda: "you win" in p.status(), 180)  # what the tab shows, not just the session
        assert [who for _, who in session.moves] == ["you"] and not session.tower.collapsed
        assert session.game_over == f"{session_module.ALL_STOPPED} It cannot finish its turn: you win"
        assert len(session.game.tried) == 8  # it tried every one


def test_in_versus_an_opponent_whose_pushes_all_stop_cannot_pass_the_turn(app_factory, monkeypatch):
    """The same position for the random opponent (no physics check): a push of yours that stops at
    a tight block keeps your turn; after you pull (4, 1) every
    push it could try stops at a tight block. There is no pass in Jenga: even with Agent move's
    cap at one try, the opponent's turn goes on through all 8 and, stuck, it loses (it used to
    pass the turn back after six stopped pushes: "Your turn again")."""
    from jenga_viz.app import game as game_module, session as session_module

    monkeypatch.setattr(game_module, "MAX_AGENT_TRIES", 1)
    p, session = on_layout(app_factory, TIGHT_LAYOUT, "random")
    with p:
        p.click_node(block_name(session, (0, 1)))  # tight: your push stops, and it is still your turn
        idle(p, session, lambda: "Tight block level 0, slot 1" in p.status(), 60)
        assert session.moves == [] and session.game_over is None
        mark = p.mark()
        p.click_node(block_name(session, (4, 1)))
        idle(p, session, lambda: "you win" in p.status(), 120)
        # Every status the tab was sent while it tried said how far it had got (not "Try another" to you).
        sent = [json.dumps(r.message) for r in p.received[mark:] if r.message["type"] == "GuiUpdateMessage"]
        tries = [int(n) for text in sent for n in re.findall(r"for the agent \(random\): .*? It tries another "
                                                                 r"\((\d+) stopped", text)]
        # (viser may drop a status the next one overwrites at once, as the game's end does the 8th)
        seen = sorted(set(tries))
        assert seen[0] == 1 and len(seen) >= 4 and seen[-1] <= 8, tries
        assert not any("Try another" in text for text in sent)
        assert "Your turn again" not in p.status() and [who for _, who in session.moves] == ["you"]
        assert session.game_over == f"{session_module.ALL_STOPPED} It cannot finish its turn: you win"
        assert len(session.game.tried) == 8 and not session.tower.collapsed
        assert "8 careful pushes stopped at tight blocks in this position." in p.status()


def _status_sent(p, text: str, since: int) -> float | None:
    """When the tab was first sent a status holding ``text`` (perf_counter), or None."""
    for r in p.received[since:]:
        if r.message["type"] == "GuiUpdateMessage" and text in json.dumps(r.message):
            return r.at
    return None


def test_new_game_and_undo_stop_a_stuck_versus_turn_at_once(app_factory):
    """The agent's turn that tries every tight block (each try checked in the physics) no longer
    holds the tab: New game is answered within a second, the turn stops between two tries, and a
    fresh game starts; a click meanwhile is refused and changes nothing. Undo does the same and
    takes your move back."""
    import time

    from jenga_viz.tower import Tower

    p, session = on_layout(app_factory, TIGHT_LAYOUT, "DQN")
    with p:
        p.click_node(block_name(session, (4, 1)))  # after it, every push of the agent's stops
        p.wait_until(lambda: "It tries another (1 stopped" in p.status(), 120)
        assert session.turns.running
        mark, pressed = p.mark(), time.perf_counter()
        p.press("New game")
        p.wait_until(lambda: _status_sent(p, "Stopping the agent's turn for New game", mark) is not None, 5)
        assert _status_sent(p, "Stopping the agent's turn for New game", mark) - pressed <= latency_limit(1.0)
        # While the turn stops (it ends between two tries, each a physics check): a click is refused,
        # nothing pulled. (Sent once the page says it is stopping: a click sent with the press can
        # reach the server first on a busy machine.)
        p.click_node(block_name(session, (0, 1)))
        refused = wait_notification(p, "turn is stopping", mark, 10)
        assert refused["title"] == "Please wait"
        idle(p, session, lambda: "The agent's turn was stopped." in p.status(), 60)
        assert session.tower == Tower.initial(4) and session.moves == [] and not session.turns.running
        assert "Moves: 0" in p.status() and session.game.tried == set() and session.game_over is None
        # Undo, the same way: the turn stops, and your move is taken back.
        p.set_value("GuiTextMessage", "Layout", TIGHT_LAYOUT)
        p.wait_until(lambda: session.panels.layout.value == TIGHT_LAYOUT, SETUP_WAIT)
        mark = p.mark()
        p.press("Import")
        wait_notification(p, "Position imported", mark, 30)
        idle(p, session)
        p.click_node(block_name(session, (4, 1)))
        p.wait_until(lambda: "It tries another (1 stopped" in p.status(), 120)
        mark, pressed = p.mark(), time.perf_counter()
        p.press("Undo")
        p.wait_until(lambda: _status_sent(p, "Stopping the agent's turn for Undo", mark) is not None, 5)
        assert _status_sent(p, "Stopping the agent's turn for Undo", mark) - pressed <= latency_limit(1.0)
        idle(p, session, lambda: "The agent's turn was stopped." in p.status() and "Moves: 0" in p.status(), 60)
        assert session.tower.layout() == TIGHT_LAYOUT and session.moves == []
