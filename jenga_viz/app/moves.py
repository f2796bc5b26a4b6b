"""A tab's moves: yours (a click on a block), Agent move, the agent's Versus reply and Watch's games.

Each takes the tab's lock (``turns.py``), plays through the game (``game.py``) and lets the
tab show the result. An agent's turn runs one step at a time under the lock and lets go
between steps, so New game, Undo and Mode can stop it (:class:`~jenga_viz.app.turns.AgentTurns`).
Watch plays whole games with the project's one game driver (``agent/driver.py``), each of
its moves an agent turn of the same kind. (Agent move and the Versus reply are one move of a
game the person plays too, so they are turns of their own, not driver games.)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from jenga_viz.agent.driver import Choice, Played, play_game
from jenga_viz.app.display import MoveDisplay
from jenga_viz.app.game import Mode, Role, TabGame, Turn, TurnResult
from jenga_viz.app.turns import Tab
from jenga_viz.tower import Move, Tower

Notify = Callable[..., None]


class TabMoves:
    """See the module docstring. ``refresh()`` shows the game afresh after a turn; ``rebuild(exc,
    before)`` says the simulation failed and rebuilds the world from ``before``."""

    def __init__(self, game: TabGame, tab: Tab, display: MoveDisplay, notify: Notify, refresh: Callable[[], None],
                 rebuild: Callable[[Exception, Tower], None]) -> None:
        self.game, self.tab, self.display = game, tab, display
        self._notify, self._refresh, self._rebuild = notify, refresh, rebuild

    def _begin(self, in_watch: str) -> bool:
        """Take the lock for a move, or refuse (busy, game over, Watch mode) and return False."""
        self.display.timing.started = time.perf_counter()
        if not self.tab.take():
            return False
        if self.game.over is not None:
            self._notify("Game over", f"{self.game.over.text}. Press New game or Undo.", "yellow")
        elif self.game.mode == Mode.WATCH:
            self._notify("Watch mode", in_watch)
        else:
            return True
        self.tab.lock.release()
        return False

    def click(self, body: int) -> None:
        """A click on block ``body``: your move (in Versus, then the agent's turn)."""
        if not self._begin("The agent is playing; switch Mode to Solo or Versus to play yourself."):
            return
        try:
            slots = self.game.tower_slots()
            if not 0 <= body < len(slots):
                return
            why = self.game.tower.forbidden_reason(slots[body])
            if why is not None:
                self._notify("You can't take that block", f"{why[0].upper()}{why[1:]}.", "red", 5)
                return
            if self.game.mode != Mode.VERSUS:
                self._yours(slots[body])
                return
            with self.tab.turns.turn() as stop:  # your move, then the agent's turn: New game etc. stop it
                # A push that stopped at a tight block is no move: it is still your turn.
                if self._yours(slots[body]) and self.game.over is None and not stop.is_set():
                    self.agent_turn(Role.OPPONENT, stop)
        finally:
            self.tab.lock.release_if_mine()

    def _yours(self, move: Move) -> bool:
        """Your move; True when the block came out (the tower stood or fell)."""
        result = self.game.play(move, "you", self.display)
        if result.error is not None:
            self._rebuild(result.error, result.before)
        return result.made

    def agent_move(self) -> None:
        """The "Agent move" button: the agent's greedy move (random legal for the fallback)."""
        if not self._begin("The agent is already playing on its own."):
            return
        try:
            with self.tab.turns.turn() as stop:
                turn = self.agent_turn(Role.HELPER, stop)
                if turn is None:
                    return
                if turn.end is Turn.NO_MOVE:
                    self._notify("No move", "There is no legal move left.")
                elif turn.end is Turn.STUCK:
                    self._notify("The agent is stuck", "Every block it could pull has stopped at a tight block or "
                                 "would topple the tower. Try a block yourself.")
                elif turn.end is Turn.MOVED and self.game.mode == Mode.VERSUS and self.game.over is None \
                        and not stop.is_set():
                    self.agent_turn(Role.OPPONENT, stop)  # the agent moved for you; now it is its own turn
        finally:
            self.tab.lock.release_if_mine()

    def agent_turn(self, role: Role, stop: threading.Event) -> TurnResult | None:
        """The agent's turn, try by try (the lock given back between tries); None when it was stopped."""
        before = self.game.tower
        turn = self.tab.turns.play(self.game.agent_turn(role, self.display), stop)
        if turn is None:
            return None
        if turn.end is Turn.FAILED:  # a move or the physics check failed: the world is broken
            assert turn.error is not None and turn.rebuild_from is not None
            self._rebuild(turn.error, turn.rebuild_from)
            return turn
        self.game.conclude(turn, role, before)
        self._refresh()
        return turn

    def watch_game(self, stop: threading.Event, pause: Callable[[], float]) -> bool:
        """Watch: the agent plays the game on from where it stands, by the game driver
        (``agent/driver.py``), ``pause()`` seconds before each move. True when the game ended;
        False when Watch stopped, or New game, Undo or a rebuild started another game meanwhile."""
        game = self.game
        start = game.restarts
        world = _WatchedGame(self, lambda: stop.is_set() or game.restarts != start)
        try:
            record = play_game(world, world.choose, "solo", stop=lambda: stop.wait(pause()) or world.left())
        except _Left:
            return False
        finally:
            world.let_go()
        with self.tab.lock:
            if record.stopped or world.left():
                return False
            game.watched_game_ended(record.stuck)
            self._refresh()
        return True


class _Left(Exception):
    """The watched game is left: Watch stopped, another game started, or the world was rebuilt."""


class _WatchedGame:
    """The page's game as the driver's world and policy: each move is chosen and played under the
    tab's lock, as one agent turn (New game, Undo and Mode stop it between the two)."""

    def __init__(self, moves: TabMoves, left: Callable[[], bool]) -> None:
        self.m, self.left = moves, left
        self._turn: threading.Event | None = None
        self._who, self._checked = "", ""

    @property
    def tower(self) -> Tower:
        return self.m.game.tower

    def _take(self) -> None:
        tab = self.m.tab
        while not tab.lock.acquire(timeout=0.5):
            if self.left():
                raise _Left
        self._turn = tab.turns.begin()
        if self.left():
            raise _Left

    def let_go(self) -> None:
        if self._turn is not None:
            self._turn = None
            self.m.tab.turns.end()
        self.m.tab.lock.release_if_mine()

    def choose(self, tower: Tower, tried: frozenset[Move]) -> Choice:
        """The agent's move (``tried``: the driver's; the game keeps the same record of them)."""
        self._take()
        chosen = self.m.game.choose(Role.WATCHER, self.m.display)
        if isinstance(chosen, TurnResult):
            if chosen.end is Turn.FAILED:
                self.m._rebuild(chosen.error, chosen.rebuild_from)
                raise _Left
            return Choice(None)  # stuck: nothing is left to try
        self._who, self._checked = chosen.who, chosen.checked
        return Choice(chosen.move, chosen.overruled)

    def play(self, move: Move) -> Played:
        assert self._turn is not None
        if self._turn.is_set():  # stopped between its choice and its move: nothing is played
            raise _Left
        game = self.m.game
        result = game.play(move, f"the agent ({self._who})", self.m.display)
        if result.error is not None:
            self.m._rebuild(result.error, result.before)
            raise _Left
        if result.made and self._checked:
            game.note = " ".join(filter(None, [game.note, self._checked]))
            self.m._refresh()
        self.let_go()
        out = result.outcome
        return Played(out.tower, out.collapsed, result.stopped, out.tapped)
