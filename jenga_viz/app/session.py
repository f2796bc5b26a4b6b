"""One browser tab: its game (``game.py``) wired to its scene and panel.

What is left here once the game, the overlays, the settings, the move display and the Watch
runner have rooms of their own: each control wired to the game through ``settings``, and
the tab's lock (``turns.py``). An action that changes the game takes the lock without
waiting and is refused with a notification ("a move is still playing out") when it is held,
so moves never interleave and the backend has one owner; Extraction and Careful push wait
for the move playing out instead; New game, Undo and Mode first stop an agent's turn, which
gives the lock back between its tries. The session sees the server only through
:class:`SessionHost`.
"""

from __future__ import annotations

import random
import threading
import time
from collections.abc import Callable
from typing import Protocol

from jenga_viz.app import players, settings
from jenga_viz.app.backends import PHYSICS, RULES
from jenga_viz.app.config import AppConfig
from jenga_viz.app.display import DISPLAY_FPS, MoveDisplay, MoveTiming  # noqa: F401 - DISPLAY_FPS, MoveTiming: for importers
from jenga_viz.app.game import ALL_STOPPED, MAX_AGENT_TRIES, Mode, TabGame, fmt_move  # noqa: F401
from jenga_viz.app.moves import TabMoves
from jenga_viz.app.overlays import Overlays
from jenga_viz.app.panels import Panels
from jenga_viz.app.scene import TowerScene
from jenga_viz.app.settings import SPEED_MAX, SPEED_MIN, Refused  # noqa: F401 - the speed range, for importers
from jenga_viz.app.training import TrainingState
from jenga_viz.app.training_panel import TrainingControls, TrainingHost
from jenga_viz.app.turns import Tab
from jenga_viz.app.watch import WatchRunner
from jenga_viz.extraction import Extraction
from jenga_viz.tower import Move, Tower

#: What the status says after New game, Undo or Mode stopped the agent's turn.
TURN_STOPPED = "The agent's turn was stopped."


class SessionHost(TrainingHost, Protocol):
    """What a session needs of the server that hosts it (and nothing more)."""

    config: AppConfig
    agents: players.AgentSlot

    def acquire_physics(self, session: "GameSession") -> str | None:
        """Take a physics slot for ``session``; ``None`` on success, else why not."""
    def release_physics(self, session: "GameSession") -> None: ...
    def training_state(self) -> TrainingState | None:
        """The background trainer's state, or None when the server does not train."""


class GameSession:
    """The game in one tab. Created on connect, closed on disconnect."""

    def __init__(self, client, app: SessionHost) -> None:
        self.client, self.app, cfg = client, app, app.config
        self.tab = Tab(self.notify, self._say_meanwhile, lambda: self.closed)
        self.busy, self.turns = self.tab.lock, self.tab.turns
        self.speed = 1.0
        self.extract = cfg.extract     #: the Extraction control's mode name
        self.careful = True            #: the Careful push box (it counts for push only)
        self.new_game_levels = cfg.levels  #: the Levels control's last valid value
        self.agent_choice = "best"
        self.closed = False
        self._agent_shown: players.AgentInfo | None = None
        self._layout_shown: str | None = None  #: the layout the server last put in the Layout box
        self.game = TabGame(self, random.Random(client.client_id), cfg.levels, self._extraction())
        self.scene = TowerScene(client, self._on_block_click)
        training = app.training_state()
        self.panels = Panels(client.gui, levels=cfg.levels, physics=cfg.physics, extract=cfg.extract,
                             training=training is not None,
                             train_physics=training.physics if training is not None else cfg.train_physics)
        name, alive = str(client.client_id), lambda: not self.closed
        self.overlays = Overlays(self.game, self.scene, self.panels, self._q_values, alive, self._untick, name)
        self.display = MoveDisplay(self.game, self.scene, self.panels, lambda: self.speed,
                                   lambda: self.turns.stopping, lambda: self.closed, self._say_meanwhile,
                                   self._after_move)
        self.timing = self.display.timing
        self.play = TabMoves(self.game, self.tab, self.display, self.notify, self._refresh, self._simulation_failed)
        self.watch = WatchRunner(lambda stop: self.play.watch_game(stop, self.watch.pause), self._watch_restart,
                                 lambda: self.speed, alive, name)
        self._wire(self.panels)
        self._start(Tower.initial(cfg.levels), self._claim_engine(cfg.physics))
        try:
            self.scene.frame_camera(cfg.levels)
            self.agent_changed("")
            if training is not None:
                self.show_training(training)
        except BaseException:
            self.close()  # the game's physics process and slot must not outlive a failed start
            raise

    def _wire(self, pn: Panels) -> None:
        """The panel's controls call the session; only the person's changes count (a value the
        session sets itself fires ``on_update`` too), and every value goes through ``settings``."""
        pn.agent_move.on_click(lambda _e: self.agent_move())
        pn.hint.on_click(lambda _e: self.panels.show_hint(self.game.hint_text()))
        pn.undo.on_click(lambda _e: self.undo())
        pn.q_toggle.on_update(lambda _e: self.overlays.set_q(pn.q_toggle.value is True))
        pn.risk_toggle.on_update(lambda _e: self.overlays.set_risk(pn.risk_toggle.value is True))
        pn.inspect_toggle.on_update(lambda _e: self.overlays.set_inspect(pn.inspect_toggle.value is True))
        person = [(pn.careful, self.set_careful), (pn.mode, self.set_mode), (pn.strength, self.set_strength),
                  (pn.speed, self.set_speed), (pn.levels, self.set_levels), (pn.physics, self.set_engine),
                  (pn.extract, self.set_extract)]
        person.append((pn.agent_choice, self.set_agent_choice))
        for control, handler in person:
            control.on_update(lambda e, c=control, h=handler: e.client is not None and h(c.value))
        pn.new_game.on_click(lambda _e: self.new_game(pn.levels.value, pn.physics.value, pn.extract.value))
        pn.export.on_click(lambda _e: self.export_layout())
        pn.import_.on_click(lambda _e: self.import_layout(pn.layout.value))
        self.training = TrainingControls(pn, self.app, self.notify, lambda: self.game.start_levels,
                                         lambda: self.closed)

    # the game, as tests and the benchmark read it
    tower = property(lambda self: self.game.tower)
    backend = property(lambda self: self.game.backend)
    moves = property(lambda self: self.game.moves)
    mode = property(lambda self: self.game.mode)
    strength = property(lambda self: self.game.strength)
    game_over = property(lambda self: None if self.game.over is None else self.game.over.text)

    # helpers --------------------------------------------------------------------
    def notify(self, title: str, body: str, colour: str | None = None, seconds: float = 6.0) -> None:
        if not self.closed:
            self.client.add_notification(title, body, auto_close_seconds=seconds, color=colour)
            # Sent now, not at viser's next message window (~20 ms later): a refusal should
            # feel as quick as a move.
            self.client.flush()

    def _extraction(self) -> Extraction:
        return Extraction.chosen(self.extract, self.careful)

    def _untick(self, which: str) -> None:
        (self.panels.risk_toggle if which == "risk" else self.panels.q_toggle).value = False

    def _q_values(self) -> tuple[dict[Move, float] | None, str]:
        return players.q_values(self.agent_info(), self.tower)

    def _claim_engine(self, wanted: str) -> str:
        """Take a physics slot if ``wanted`` is pybullet and one is free; else fall back to rules."""
        holding = self.game.physics
        if wanted == PHYSICS and not holding:
            why = self.app.acquire_physics(self)
            if why is not None:
                self.notify("Physics unavailable", f"{why} This tab uses the rules engine instead; "
                            "choose Physics → pybullet and New game to try again.", "yellow", 12)
                self.panels.physics.value = RULES
                return RULES
        if wanted != PHYSICS and holding:
            self.app.release_physics(self)
        return wanted

    def _start(self, tower: Tower, kind: str, history: list[Tower] | None = None, moves: list | None = None) -> None:
        """A fresh backend for ``tower`` (the old one closed), shown."""
        failed = self.game.restart(tower, kind, history, moves)
        if failed is not None:  # a broken physics start: the game runs on the rules view
            if kind == PHYSICS:
                self.app.release_physics(self)
            self.notify("Physics failed to start", f"{failed}. Using the rules engine.", "red", 12)
            self.panels.physics.value = RULES
        self._shown()

    def _shown(self) -> None:
        """The game has a new backend: build the scene for it and show everything afresh."""
        self._layout_shown = None  # the Layout box shows the new game's layout, whatever was typed
        self.panels.show_hint("")
        self.panels.show_force("")
        self.scene.build(self.backend.block_dimensions(), *self.backend.poses())
        if self._agent_shown is not None and self.agent_info() is not self._agent_shown:
            self.agent_changed("")  # e.g. a pybullet game after a rules one: the pybullet agent plays
        self._after_move()

    def _after_move(self) -> None:
        self.overlays.new_position()
        self._refresh()

    def _say_meanwhile(self, text: str) -> None:
        """Show ``text`` under the status while something slow runs; the next refresh replaces it."""
        if not self.closed:
            self.panels.status.content = self.game.status_text(extra=text)

    def _refresh(self) -> None:
        """Status text, overlay and buttons after anything changed."""
        if self.closed:
            return
        self.panels.status.content = self.game.status_text()
        layout = self.tower.layout()
        if layout != self._layout_shown:  # a refresh must not wipe a layout the person is typing
            self.panels.layout.value = self._layout_shown = layout
        self.panels.undo.disabled = not self.game.history
        self.panels.careful.disabled = not Extraction.of(self.extract).can_be_careful
        self.scene.follow_tower(self.tower.height)
        self.overlays.repaint()

    # agent updates (from the server) -----------------------------------------------
    def agent_info(self) -> players.AgentInfo:
        """The agent for this game's height (the best one, or the trainer's latest if chosen)."""
        return self.app.agents.for_levels(self.game.start_levels, self.agent_choice, self.game.physics)

    def versus_agent(self) -> tuple[players.AgentInfo | None, str]:
        return self.app.agents.versus()

    def agent_changed(self, why: str) -> None:
        """A checkpoint arrived (or failed to): show which agent plays here, the trainer's latest
        beside it, and why not the new one."""
        info = self._agent_shown = self.agent_info()
        self.panels.agent_info.content = players.agent_panel_text(info, self.app.agents.latest(),
                                                                  self.panels.agent_choice is not None)
        if why:
            self.notify("Checkpoint not loaded", why, "red", 15)
        if self.overlays.q_on:
            self.overlays.paint_q()

    def _simulation_failed(self, exc: Exception, before: Tower) -> None:
        """The simulation (a move, or a preview of one) failed: rebuild the game from ``before``."""
        if self.closed:
            return  # the tab went away mid-move: nothing to rebuild for
        self.notify("The simulation failed", f"{type(exc).__name__}: {exc}. The tower was rebuilt "
                    "from the rules state before the move.", "red", 12)
        self._start(before, self.backend.name, self.game.history, self.game.moves)

    # moves (moves.py) -------------------------------------------------------------
    def _on_block_click(self, body: int) -> None:
        """A click on a block: it is pulled, or with Inspect on, what is known of it is shown."""
        if not self.overlays.inspected(body):
            self.play.click(body)

    def agent_move(self) -> None:
        """The "Agent move" button: the agent's greedy move (random legal for the fallback)."""
        self.play.agent_move()

    def _watch_restart(self, stop: threading.Event) -> None:
        with self.busy:
            if not stop.is_set():
                self._start(Tower.initial(self.new_game_levels), self.backend.name)

    # settings ---------------------------------------------------------------------
    def _setting(self, parse: Callable[[object], object], value: object, control: object, current: object,
                 apply: Callable[[object], object]) -> None:
        """``apply(parse(value))``; a value the page never offers is refused, and the control put back."""
        try:
            parsed = parse(value)
        except Refused as no:
            self.notify(no.title, no.body, "red", no.seconds)
            if not self.closed:
                control.value = current
            return
        apply(parsed)

    def set_speed(self, speed: object) -> None:
        self._setting(settings.speed, speed, self.panels.speed, self.speed, lambda v: setattr(self, "speed", v))

    def set_levels(self, levels: object) -> None:
        """The Levels control moved: the height of the next new game (Watch's restarts too)."""
        self._setting(settings.levels, levels, self.panels.levels, self.new_game_levels,
                      lambda v: setattr(self, "new_game_levels", v))

    def set_strength(self, strength: object) -> None:
        self._setting(settings.strength, strength, self.panels.strength, self.strength,
                      lambda v: (setattr(self.game, "strength", v), self._refresh()))

    def set_agent_choice(self, choice: object) -> None:
        """The "Play with" control: the best validated agent, or the trainer's latest checkpoint."""
        self._setting(settings.agent_choice, choice, self.panels.agent_choice, self.agent_choice,
                      lambda v: (setattr(self, "agent_choice", v), self.agent_changed("")))

    def set_mode(self, mode: object) -> None:
        self.timing.started = time.perf_counter()
        self._setting(settings.mode, mode, self.panels.mode, self.mode.value, self._switch_mode)

    def _switch_mode(self, mode: Mode) -> None:
        was_watching, stopping = self.mode == Mode.WATCH, self.turns.running
        self.watch.stop()
        if stopping:
            if not self.tab.take_after_turn("Mode"):
                self.panels.mode.value = self.mode.value
                return
            self.busy.release()
        self.game.mode = mode
        if was_watching and mode != Mode.WATCH:
            self.game.note = "Watch stopped."
        elif stopping:
            self.game.note = TURN_STOPPED
        if mode == Mode.WATCH:
            self.watch.start()
        self._refresh()

    def set_engine(self, kind: object) -> None:
        """Switch pybullet <-> rules keeping the position and history (the tower is rebuilt)."""
        self._setting(settings.engine, kind, self.panels.physics, self.backend.name, self._switch_engine)

    def _switch_engine(self, kind: str) -> None:
        if kind == self.backend.name:
            return
        if not self.tab.take():
            self.panels.physics.value = self.backend.name
            return
        try:
            if self.game.over is not None:
                self.notify("Engine not switched", "The tower has fallen: press New game or Undo first.")
                self.panels.physics.value = self.backend.name
                return
            got = self._claim_engine(kind)
            if got != self.backend.name:
                self._start(self.tower, got, self.game.history, self.game.moves)
        finally:
            self.busy.release()

    def set_extract(self, mode: object) -> None:
        self._setting(settings.extract_mode, mode, self.panels.extract, self.extract,
                      lambda v: self._set_extraction(v, self.careful))

    def set_careful(self, careful: object) -> None:
        """The Careful push box: pushes stop when the tower answers (the default), or push through."""
        self._setting(settings.careful, careful, self.panels.careful, self.careful,
                      lambda v: self._set_extraction(self.extract, v))

    def _set_extraction(self, mode: str, careful: bool) -> None:
        self.extract, self.careful = mode, careful
        with self.busy:  # the backend is not touched mid-move: wait for it (a turn lets go between tries)
            self.game.set_extraction(self._extraction())
        self.overlays.new_position()  # a push previews differently from a teleport
        self._refresh()

    # game controls ----------------------------------------------------------------
    def new_game(self, levels: object, physics: object, extract: object) -> None:
        self.timing.started, stopping = time.perf_counter(), self.turns.running
        if not self.tab.take_after_turn("New game"):
            return
        try:
            try:
                levels, physics, extract = settings.new_game(levels, physics, extract)
            except Refused as no:
                self.notify(no.title, no.body, "red")
                self.panels.levels.value = self.new_game_levels
                return
            self.new_game_levels, self.extract = levels, extract
            self.game.set_extraction(self._extraction())
            self._start(Tower.initial(levels), self._claim_engine(physics))
            self._say_stopped(stopping)
            self.scene.frame_camera(levels)
        finally:
            self.busy.release()

    def _say_stopped(self, stopped: bool) -> None:
        """After New game or Undo: the status says when they stopped the agent's turn first."""
        if stopped:
            self.game.note = TURN_STOPPED
            self._refresh()

    def undo(self) -> None:
        self.timing.started, stopping = time.perf_counter(), self.turns.running
        if not self.tab.take_after_turn("Undo"):
            return
        try:
            if not self.game.undo():
                self.notify("Nothing to undo", "No move has been made yet.")
                return
            self._shown()
            self._say_stopped(stopping)
        finally:
            self.busy.release()

    def export_layout(self) -> None:
        self.panels.layout.value = self.tower.layout()
        self.notify("Position exported", f"Layout: {self.tower.layout()}", seconds=8)

    def import_layout(self, text: object) -> None:
        if not self.tab.take():
            return
        try:
            try:
                tower = settings.layout(text, self.tower.stability)
            except Refused as no:
                self.notify(no.title, no.body, "red", no.seconds)
                return
            self._start(tower, self.backend.name)
            self.scene.frame_camera(tower.height)
            self.notify("Position imported", tower.layout(), seconds=5)
        finally:
            self.busy.release()

    def show_training(self, state: TrainingState) -> None:
        """The trainer's state changed (the server tells every tab)."""
        self.training.show(state)

    def close(self) -> None:
        """The tab went away: stop watching and any agent's turn, free the physics slot."""
        self.closed = True
        self.watch.stop()
        self.turns.stop()
        with self.busy:
            if self.backend is not None:
                if self.backend.name == PHYSICS:
                    self.app.release_physics(self)
                self.backend.close()
