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
    """Run an agent's turn to its end: the stopped tries it yielded, and how it ended."""
    tries, stopped = game.agent_turn(role, view), []
    while True:
        try:
            stopped.append(next(tries))
        except StopIteration as end:
            return stopped, end.value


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
