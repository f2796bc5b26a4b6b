"""A tab's moves: yours (a click on a block), Agent move, the agent's Versus reply and Watch's moves.

Each takes the tab's lock (``turns.py``), plays through the game (``game.py``) and lets the
tab show the result. An agent's turn runs one try at a time under the lock and lets go
between tries, so New game, Undo and Mode can stop it (:class:`~jenga_viz.app.turns.AgentTurns`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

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

    def watch_step(self, stop: threading.Event) -> bool:
        """One Watch move (False: the tab was busy; the runner tries again)."""
        lock = self.tab.lock
        if not lock.acquire(timeout=0.5):
            return False
        if self.tab.turns.running:  # a turn still stopping: not ours to play in
            lock.release()
            return stop.wait(0.1) and False
        try:
            with self.tab.turns.turn() as turn_stop:
                if not stop.is_set() and self.game.over is None:
                    self.agent_turn(Role.WATCHER, turn_stop)
        finally:
            lock.release_if_mine()
        return True
