"""The tab's game without a page (``jenga_viz.app.game``), tested as played games (pgx style):
after each move, the tower, whose turn it is and the verdict. No viser server, no browser:
the rules view and real pybullet worlds in this process, the shipped agents."""

from __future__ import annotations

import random

import numpy as np
import pytest

from jenga_viz.app import game as game_module
from jenga_viz.app.backends import PHYSICS, RULES, PhysicsBackend, RulesBackend
from jenga_viz.app.game import ALL_STOPPED, TRIES_RAN_OUT, Mode, MoveSinks, Role, TabGame, Turn
from jenga_viz.app.players import AgentSlot
from jenga_viz.extraction import Extraction
from jenga_viz.solver import analyse
from jenga_viz.tower import Tower

pytestmark = pytest.mark.timeout(300)


class Agents:
    """The game's agents, as a tab gets them from the server's shared slot."""

    def __init__(self, slot: AgentSlot, levels: int) -> None:
        self.slot, self.levels = slot, levels

    def agent_info(self):
        return self.slot.for_levels(self.levels)

    def versus_agent(self):
        return self.slot.versus()


class Shown:
    """Records what the page would be shown: frames per move, and the moves that ended."""

    def __init__(self) -> None:
        self.frames: list[int] = []
        self.ended: list = []
        self.checks = 0

    def sinks(self) -> MoveSinks:
        self.frames.append(0)

        def frame(pos: np.ndarray, quat: np.ndarray) -> None:
            self.frames[-1] += 1

        return MoveSinks(frame, lambda at, q, force: None, 120.0)

    def checking(self) -> None:
        self.checks += 1

    def moved(self, result) -> None:
        self.ended.append(result)


def in_process(kind: str, tower: Tower, extraction: Extraction, seed: int):
    """The page's backends, pybullet in this process (the page runs the same one in a child)."""
    return PhysicsBackend(tower, extraction, seed) if kind == PHYSICS else RulesBackend(tower, extraction=extraction)


def new_game(tower: Tower, kind: str = RULES, extraction: Extraction = Extraction.TELEPORT,
             shipped: bool = True) -> TabGame:
    game = TabGame(Agents(AgentSlot(use_shipped=shipped), tower.initial_levels), random.Random(0),
                   tower.initial_levels, extraction, in_process)
    assert game.restart(tower, kind) is None
    return game


def play_turn(game: TabGame, role: Role, view: Shown) -> tuple[list, object]:
    """Run an agent's turn to its end: the stopped tries it yielded, and how it ended. Each try
    first yields the move it chose, before the move is played (a point where it may be stopped)."""
    tries, stopped, chosen = game.agent_turn(role, view), [], None
    while True:
        try:
            step = next(tries)
        except StopIteration as end:
            return stopped, end.value
        if isinstance(step, tuple):
            assert chosen is None and game.tower.is_legal(step), "one choice per try, a legal one"
            chosen = step
        else:
            assert step.move == chosen and step.stopped
            stopped.append(step)
            chosen = None


def test_a_solo_game_is_recorded_ends_when_the_tower_falls_and_undoes() -> None:
    view = Shown()
    game = new_game(Tower.initial(3))
    assert (game.start_optimum, game.over, game.history) == (analyse(Tower.initial(3)).max_moves, None, [])
    first = game.play((0, 1), "you", view)
    assert first.made and game.tower.layout() == "100 111 111 101"
    assert game.moves == [((0, 1), "you")] and game.over is None and view.frames[-1] > 0
    second = game.play((1, 0), "you", view)
    assert second.made and game.tower.layout() == "110 111 011 101" and len(game.history) == 2
    # Level 0 is 101: pulling a side leaves one side block, and the tower falls.
    fell = game.play((0, 0), "you", view)
    assert fell.made and fell.outcome.collapsed and game.tower.collapsed
    assert game.over is not None and game.over.winner is None
    assert game.over.text == f"The tower fell after 3 moves (optimum {game.start_optimum}) (level 0 holds one side block (001))"
    assert view.ended == [first, second, fell]
    assert game.undo_plies() == 1 and game.undo()
    assert game.over is None and game.tower.layout() == "110 111 011 101" and len(game.moves) == 2
    assert "Moves: 2" in game.status_text() and "**Solo**" in game.status_text()


def test_a_versus_game_the_verdicts_and_undo_takes_back_both_moves() -> None:
    view = Shown()
    game = new_game(Tower.initial(4))
    game.mode, game.strength = Mode.VERSUS, "perfect"
    assert "Your turn (opponent: perfect)" in game.status_text()
    assert game.play((0, 1), "you", view).made and game.over is None
    stopped, turn = play_turn(game, Role.OPPONENT, view)
    a = analyse(game.history[-1])  # 4 levels after one move: the agent cannot win, so it plays longest
    assert not a.winning_moves and stopped == [] and turn.end is Turn.MOVED and turn.last.move == a.longest_moves[0]
    game.conclude(turn, Role.OPPONENT, game.history[-1])
    assert [who for _, who in game.moves] == ["you", "the agent (perfect (solver))"] and game.over is None
    assert "By the solver, the agent was in a losing position" in game.note
    assert game.undo_plies() == 2 and game.undo() and game.tower == Tower.initial(4) and game.moves == []
    # Top first: the only safe move, (0, 0), leaves the other player only toppling moves.
    game.restart(Tower.from_layout("111 010 110"), RULES)
    game.play((0, 0), "you", view)
    assert game.over.text == "The agent is left with only toppling moves: you win" and game.over.winner == "you"
    game.restart(Tower.from_layout("111 010 110"), RULES)
    stopped, turn = play_turn(game, Role.OPPONENT, view)  # the solver takes the winning move
    game.conclude(turn, Role.OPPONENT, Tower.from_layout("111 010 110"))
    assert turn.last.move == (0, 0) and game.over.text == "You are left with only toppling moves: the agent wins"
    game.restart(Tower.from_layout("111 010 110"), RULES)
    game.play((0, 1), "you", view)  # leaves one side block on level 0
    assert game.over.text == "You toppled the tower: the agent wins (level 0 holds one side block (100))"
    assert game.over.winner == "the agent"


def test_agent_turns_end_as_typed_results() -> None:
    view = Shown()
    game = new_game(Tower.initial(5))
    stopped, turn = play_turn(game, Role.HELPER, view)
    best = game.agents.agent_info().agent.best_move(Tower.initial(5))
    assert stopped == [] and turn.end is Turn.MOVED and turn.last.move == tuple(best) and turn.checked == ""
    assert game.moves == [(tuple(best), "the agent (DQN)")]
    game.restart(Tower.from_layout("110 111"), RULES)  # nothing is legal: the top and the level under it
    for role in (Role.HELPER, Role.WATCHER, Role.OPPONENT):
        _, turn = play_turn(game, role, view)
        assert turn.end is Turn.NO_MOVE and turn.last is None
    game.conclude(turn, Role.WATCHER, game.tower)
    assert game.over.text == "No legal move is left"
    game.conclude(turn, Role.OPPONENT, game.tower)
    assert game.over.text == "The agent has no legal move: you win" and game.over.winner == "you"


#: Careful pushes, seed 0: after (4, 1) every push of the mover's stops at a tight block (tests/test_app_physics.py).
TIGHT_LAYOUT = "111 111 011 101 010 010"


def test_in_versus_every_push_of_the_agents_stops_and_it_cannot_pass() -> None:
    view = Shown()
    game = new_game(Tower.from_layout(TIGHT_LAYOUT), PHYSICS, Extraction.CAREFUL_PUSH)
    game.mode, game.strength = Mode.VERSUS, "random"
    tight = game.play((0, 1), "you", view)
    assert tight.stopped and game.moves == [] and game.tried == {(0, 1)} and "Try another" in game.note
    assert game.play((4, 1), "you", view).made and game.tried == set()
    before = game.tower
    stopped, turn = play_turn(game, Role.OPPONENT, view)
    # One try per step: each stopped push is yielded, never tried again, and the turn is not capped.
    assert [len(r.who) > 0 and r.stopped for r in stopped] == [True] * 8
    assert len({r.move for r in stopped}) == 8 and game.tried == {r.move for r in stopped}
    assert turn.end is Turn.STUCK and game.tower == before and [w for _, w in game.moves] == ["you"]
    game.conclude(turn, Role.OPPONENT, before)
    assert game.over.text == f"{ALL_STOPPED} It cannot finish its turn: you win" and game.over.winner == "you"
    assert game.note == "8 careful pushes stopped at tight blocks in this position."


def test_agent_move_gives_up_after_its_tries_and_then_is_stuck(monkeypatch) -> None:
    monkeypatch.setattr(game_module, "MAX_AGENT_TRIES", 5)
    view = Shown()
    game = new_game(Tower.from_layout(TIGHT_LAYOUT), PHYSICS, Extraction.CAREFUL_PUSH, shipped=False)
    assert game.play((4, 1), "you", view).made
    stopped, turn = play_turn(game, Role.HELPER, view)  # the random fallback: 5 tries, each stopped
    assert len(stopped) == 5 and turn.end is Turn.TRIES_RAN_OUT and turn.last.stopped and len(game.tried) == 5
    game.conclude(turn, Role.HELPER, game.tower)
    assert game.note.endswith(TRIES_RAN_OUT) and game.over is None
    stopped, turn = play_turn(game, Role.HELPER, view)  # the 3 left stop too: nothing is left to try
    assert len(stopped) == 3 and turn.end is Turn.STUCK and len(game.tried) == 8
    game.conclude(turn, Role.HELPER, game.tower)
    assert game.note == ALL_STOPPED and game.over is None and len(game.moves) == 1
    game.set_extraction(Extraction.TAP)  # a tap may take a block a careful push stopped at
    assert game.tried == set() and game.backend.extraction is Extraction.TAP


def test_the_q_paint_ranks_the_moves_that_stand_and_keeps_topples_apart() -> None:
    from jenga_viz.app.overlays import GREY, Q_BEST, Q_TOPPLES, Q_WORST, inspect_text, q_paint, q_ranks
    from jenga_viz.physics_preview import MovePreview

    tower = Tower.from_layout("111 111 101 111")   # top first: level 1 is 101, its side blocks topple
    q = {m: float(i) for i, m in enumerate(tower.legal_moves())}  # Q rises with the move's index
    q[(0, 0)] = q[(0, 1)]                           # a tie shares its rank
    assert q_ranks(q) == {(2, 2): 1, (2, 1): 2, (2, 0): 3, (1, 2): 4, (1, 0): 5, (0, 2): 6, (0, 0): 7, (0, 1): 7}
    slots = [(k, s) for k in range(4) for s in range(3) if tower.levels[k] >> s & 1]
    toppling = {m for m in tower.legal_moves() if tower.play(m).collapsed}
    assert toppling == {(1, 0), (1, 2)}
    paint = q_paint(q, "", slots, toppling)
    colour = dict(zip(slots, paint.colours))
    assert colour[(1, 0)] == colour[(1, 2)] == Q_TOPPLES and colour[(3, 0)] == colour[(3, 2)] == GREY
    # Five ranks among the six that stand: best green, the tied worst orange, the rest between, each its own.
    assert colour[(2, 2)] == Q_BEST and colour[(0, 0)] == colour[(0, 1)] == Q_WORST
    assert len({colour[m] for m in [(2, 2), (2, 1), (2, 0), (0, 2), (0, 0)]}) == 5
    assert paint.labels == [(slots.index(m), str(i + 1)) for i, m in enumerate([(2, 2), (2, 1), (2, 0)])]
    assert "rank among the 6 moves that stand" in paint.legend and "topples the tower (by the rules): 2" in paint.legend
    assert q_paint(None, "no agent", slots).text == "Q-values: no agent." and q_paint(None, "", slots).labels == []
    # Inspect: Q and rank, the preview's verdict with Risk on, and why a block cannot be taken.
    stands = MovePreview(False, 0.4, 0.0, None)
    assert inspect_text((0, 2), tower, q, "", stands, True) == (
        "**Inspect: level 0, slot 2**\n\nQ-value 2.000 · rank 6 of 8 legal moves (by Q; 1 is the agent's choice)"
        "\n\nPreview: stands; the tower moves 0.4 mm.")
    assert "Preview: topples the tower." in inspect_text((1, 0), tower, q, "", MovePreview(True, 9.0, 0, "x"), True)
    assert "Preview" not in inspect_text((1, 0), tower, q, "", None, False)
    assert inspect_text((3, 1), tower, q, "", None, True).endswith("Not a legal move: level 3 is the top level.")
    assert "Q-value: none (no agent)." in inspect_text((0, 0), tower, None, "no agent", None, False)


def test_a_turn_stopped_at_its_choice_plays_nothing_and_gives_the_tab_back() -> None:
    """The tab's lock is held for each step of a turn and given back between steps; a stop asked
    meanwhile (New game does it from another thread: set the flag, wait for the turn, take the
    lock) ends the turn there, with nothing played. AgentTurns, with real threads."""
    import threading
    import time

    from jenga_viz.app.turns import AgentTurns, TabLock

    view = Shown()
    game = new_game(Tower.initial(5))
    lock = TabLock()
    turns = AgentTurns(lock)
    chosen = threading.Event()

    def steps():
        inner = game.agent_turn(Role.HELPER, view)
        move = next(inner)  # the agent's choice, not played yet
        chosen.set()
        while not turns.stopping:  # hold the step until the other thread has asked (no race)
            time.sleep(0.005)
        yield move
        yield from inner

    got: list = []

    def new_game_press() -> None:
        chosen.wait(30)
        got.append(turns.stop(30))           # asks, and waits for the turn to end
        got.append(lock.acquire(timeout=5))  # then the tab is free

    lock.acquire()
    presser = threading.Thread(target=new_game_press)
    presser.start()
    with turns.turn() as stop:
        assert turns.running and not turns.stopping
        result = turns.play(steps(), stop)
    presser.join(30)
    assert result is None and got == [True, True]
    assert game.moves == [] and game.tower == Tower.initial(5) and view.ended == []
    assert not turns.running and turns.stop(0.1)  # nothing runs: stop answers at once
    lock.release()
