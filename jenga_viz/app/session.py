"""One browser tab's game: its tower, its history, its scene and panel.

viser runs callbacks on a thread pool, so two clicks can arrive at once. Every
action that changes the game takes the session's ``busy`` lock without waiting;
an action that finds it held is refused with a notification ("a move is still
playing out"), so moves are never interleaved and the backend (a pybullet client)
has one owner at a time.
"""

from __future__ import annotations

import math
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, TypeGuard

import numpy as np

from jenga_viz.app import players
from jenga_viz.app.backends import EXTRACT_MODES, PHYSICS, RULES, Backend, MoveOutcome
from jenga_viz.app.config import AGENT_CHOICES, MAX_LEVELS, MIN_LEVELS, MODES, AppConfig
from jenga_viz.app.engine import make_backend
from jenga_viz.agent.checked import checked_move
from jenga_viz.app.panels import RISK_PENDING, Panels, legend_html, q_colour, risk_colour, risk_legend_html
from jenga_viz.physics_preview import PUSHED_MODES, MovePreview
from jenga_viz.app.scene import GREY, TowerScene
from jenga_viz.app.training import TrainingState
from jenga_viz.tower import Move, Tower, versus_outcome

DISPLAY_FPS = 30.0
#: An agent whose careful push stopped tries its next choice, this many moves at most a press of
#: Agent move (the page answers in seconds; press again for more). The Versus opponent's own turn
#: is not capped: it cannot pass, so it tries until a block comes out or none is left to try.
MAX_AGENT_TRIES = 6
#: What the page says when every legal push in this position has stopped at a tight block (or would topple).
ALL_STOPPED = "The agent is stuck: every block it could pull has stopped at a tight block or would topple the tower."
SPEED_MIN, SPEED_MAX = 0.25, 4.0


def is_real(value: object) -> bool:
    """A finite int or float (not a bool, not a string that looks like one)."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, (int, np.integer)):
        return True
    return isinstance(value, (float, np.floating)) and math.isfinite(value)


def is_choice(value: object, options: tuple[str, ...]) -> TypeGuard[str]:
    """``value`` is one of ``options`` (and a string: an array or a list is never "in" them)."""
    return isinstance(value, str) and value in options


def short_repr(value: object, limit: int = 40) -> str:
    """``repr`` cut to ``limit`` characters, for messages about values nobody should send."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


@dataclass
class MoveTiming:
    """Timings of the last move played, for ``jenga-viz bench serve``."""

    started: float = 0.0            #: perf_counter when the action began (click callback entry)
    first_frame: float | None = None  #: perf_counter when the first frame was sent
    frame_times: list[float] = field(default_factory=list)
    finished: float = 0.0
    cpu_seconds: float = 0.0        #: process CPU time spent while the move played out
    collapsed: bool = False


def fmt_move(move: Move) -> str:
    return f"level {move[0]}, slot {move[1]}"


class SessionHost(Protocol):
    """What a session needs of the server that hosts it (and nothing more)."""

    config: AppConfig
    agents: players.AgentSlot

    def acquire_physics(self, session: "GameSession") -> str | None:
        """Take a physics slot for ``session``; ``None`` on success, else why not."""
    def release_physics(self, session: "GameSession") -> None: ...
    def training_state(self) -> TrainingState | None:
        """The background trainer's state, or None when the server does not train."""
    def set_training_paused(self, paused: bool) -> None: ...


class GameSession:
    """The game in one tab. Created on connect, closed on disconnect."""

    def __init__(self, client, app: SessionHost) -> None:
        self.client = client
        self.app = app
        cfg = app.config
        self.busy = threading.Lock()
        self.rng = random.Random(client.client_id)
        self.mode = "Solo"
        self.strength = "DQN"
        self.speed = 1.0
        self.extract = cfg.extract
        self.q_overlay = False
        self.careful = True  #: pushes stop when the tower answers (the page's default)
        self.risk = False
        #: Bumped on every new position: a preview answer for an older one is dropped, never shown.
        self._position = 0
        self._risk: dict[Move, MovePreview] = {}
        self._risk_moves: list[Move] = []
        #: Moves whose careful push stopped in this position (the agent tries its next choice).
        self._abandoned: set[Move] = set()
        self._push: tuple[np.ndarray, np.ndarray, float] | None = None
        self.closed = False
        self.timing = MoveTiming()
        self.history: list[Tower] = []
        self.moves: list[tuple[Move, str]] = []
        self.game_over: str | None = None
        self.note = ""
        self.start_optimum: int | None = None
        self.start_levels = cfg.levels
        self.new_game_levels = cfg.levels  #: the Levels control's last valid value
        self._watch_stop = threading.Event()
        self._watch_thread: threading.Thread | None = None
        self._agent_version = -1
        self._agent_shown: players.AgentInfo | None = None
        self.agent_choice = "best"
        self.backend: Backend | None = None
        self.scene = TowerScene(client, self._on_block_click)
        training = app.training_state()
        self.panels = Panels(client.gui, levels=cfg.levels, physics=cfg.physics, extract=cfg.extract,
                             training=training is not None,
                             train_physics=training.physics if training is not None else "rules")
        self._wire(self.panels)
        kind = self._claim_engine(cfg.physics, announce=True)
        self._start(Tower.initial(cfg.levels), kind)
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
        session sets itself fires ``on_update`` too), and the session checks every value."""
        pn.agent_move.on_click(lambda _e: self.agent_move())
        pn.hint.on_click(lambda _e: self.show_hint())
        pn.undo.on_click(lambda _e: self.undo())
        pn.q_toggle.on_update(lambda _e: self.set_q_overlay(pn.q_toggle.value is True))
        pn.risk_toggle.on_update(lambda _e: self.set_risk(pn.risk_toggle.value is True))
        pn.careful.on_update(lambda e: e.client is not None and self.set_careful(pn.careful.value))
        pn.mode.on_update(lambda e: e.client is not None and self.set_mode(pn.mode.value))
        pn.strength.on_update(lambda e: e.client is not None and self.set_strength(pn.strength.value))
        pn.speed.on_update(lambda e: e.client is not None and self.set_speed(pn.speed.value))
        pn.levels.on_update(lambda e: e.client is not None and self.set_levels(pn.levels.value))
        pn.new_game.on_click(lambda _e: self.new_game(pn.levels.value, pn.physics.value, pn.extract.value))
        pn.physics.on_update(lambda e: e.client is not None and self.set_engine(pn.physics.value))
        pn.extract.on_update(lambda e: e.client is not None and self.set_extract(pn.extract.value))
        pn.export.on_click(lambda _e: self.export_layout())
        pn.import_.on_click(lambda _e: self.import_layout(pn.layout.value))
        if pn.pause is not None and pn.resume is not None:
            pn.pause.on_click(lambda _e: self.pause_training(True))
            pn.resume.on_click(lambda _e: self.pause_training(False))
        if pn.agent_choice is not None:
            choice = pn.agent_choice
            choice.on_update(lambda e: e.client is not None and self.set_agent_choice(choice.value))

    # helpers --------------------------------------------------------------------
    @property
    def tower(self) -> Tower:
        assert self.backend is not None
        return self.backend.tower

    def notify(self, title: str, body: str, colour: str | None = None, seconds: float = 6.0) -> None:
        if not self.closed:
            self.client.add_notification(title, body, auto_close_seconds=seconds, color=colour)
            # Sent now, not at viser's next message window (~20 ms later): a refusal should
            # feel as quick as a move.
            self.client.flush()

    def _claim_engine(self, wanted: str, announce: bool) -> str:
        """Take a physics slot if ``wanted`` is pybullet and one is free; else fall back to rules."""
        holding = self.backend is not None and self.backend.name == PHYSICS
        if wanted == PHYSICS and not holding:
            why = self.app.acquire_physics(self)
            if why is not None:
                if announce:
                    self.notify("Physics unavailable", f"{why} This tab uses the rules engine instead; "
                                "choose Physics → pybullet and New game to try again.", "yellow", 12)
                self.panels.physics.value = RULES
                return RULES
        if wanted != PHYSICS and holding:
            self.app.release_physics(self)
        return wanted

    def _start(self, tower: Tower, kind: str, history: list[Tower] | None = None,
               moves: list[tuple[Move, str]] | None = None) -> None:
        """Make a fresh backend for ``tower`` (closing the old one) and show it."""
        old = self.backend
        try:
            self.backend = make_backend(kind, tower, self.extract, seed=len(history or []), careful=self.careful)
        except Exception as exc:  # a broken physics start must not take the tab down
            if kind == PHYSICS:
                self.app.release_physics(self)
            self.notify("Physics failed to start", f"{exc}. Using the rules engine.", "red", 12)
            self.backend = make_backend(RULES, tower)
            self.panels.physics.value = RULES
        if old is not None:
            old.close()
        if history is None:
            self.history, self.moves = [], []
            self.start_optimum = players.optimum(tower)
            self.start_levels = tower.initial_levels
        else:
            self.history, self.moves = history, moves or []
        self.game_over = None
        self.note = ""
        self.panels.show_hint("")
        self.panels.show_force("")
        self._abandoned = set()
        self.scene.build(self.backend.block_dimensions(), *self.backend.poses())
        if self._agent_shown is not None and self.agent_info() is not self._agent_shown:
            self.agent_changed("")  # e.g. a pybullet game after a rules one: the pybullet agent plays
        self._new_position()
        self._refresh()

    def _say_meanwhile(self, text: str) -> None:
        """Show ``text`` under the status while something slow runs; the next refresh replaces it.

        Only the status text is sent (the overlays and the camera have not changed)."""
        if not self.closed:
            self.panels.status.content = self._status_text(extra=text)

    def _status_text(self, extra: str = "") -> str:
        """The status panel's markdown; ``extra`` is said after the note."""
        t = self.tower
        engine = "pybullet" + f" ({self.extract})" if self.backend.name == PHYSICS else \
            "rules engine (scripted animation, not a simulation)"
        lines = [f"**{self.mode}** · Moves: {len(self.moves)} · Blocks: {t.block_count} · Height: {t.height} levels"]
        if self.mode == "Solo":
            best = "unknown (solver unavailable)" if self.start_optimum is None else str(self.start_optimum)
            lines.append(f"Optimum from this start: {best} moves")
        if self.mode == "Versus" and self.game_over is None:
            lines.append(f"Your turn (opponent: {self.strength})")
        if self.moves:
            (m, who) = self.moves[-1]
            lines.append(f"Last move: {fmt_move(m)} by {who}")
        if self.game_over:
            lines.append(f"**{self.game_over}**")
        elif not t.has_safe_move():
            lines.append("No safe move is left: any pull topples the tower.")
        note = " ".join(filter(None, [self.note, extra]))
        if note:
            lines.append(f"_{note}_")
        lines.append(f"Engine: {engine}")
        return "\n\n".join(lines)

    def _refresh(self) -> None:
        """Status text, overlay and buttons after anything changed."""
        if self.closed:
            return
        t = self.tower
        self.panels.status.content = self._status_text()
        self.panels.layout.value = t.layout()
        self.panels.undo.disabled = not self.history
        # A teleport or a tap cannot stop halfway; a feel move is careful already.
        self.panels.careful.disabled = self.extract != "push"
        self.scene.follow_tower(t.height)
        if self.q_overlay:
            self._paint_q()
        if self.risk:
            self._paint_risk()

    # agent updates (from the server) -----------------------------------------------
    def agent_info(self) -> players.AgentInfo:
        """The agent for this game's height (the best one, or the trainer's latest if chosen)."""
        physics = self.backend is not None and self.backend.name == PHYSICS
        return self.app.agents.for_levels(self.start_levels, self.agent_choice, physics)

    def agent_changed(self, why: str) -> None:
        """A checkpoint arrived (or failed to): show which agent plays here, the trainer's latest
        beside it, and why not the new one."""
        info = self.agent_info()
        self._agent_version = info.version
        self._agent_shown = info
        text = f"**Agent:** {info.label}"
        if info.metadata:
            md = info.metadata
            text += f"\n\nversion {info.version} · levels {md.get('levels', '?')} · step {md.get('step', '?')}" \
                    f" · validation score {md.get('validation_score', '?')}"
        latest = self.app.agents.latest()
        if self.panels.agent_choice is not None:
            if latest is None:
                text += "\n\nLatest trainer checkpoint: none yet"
            else:
                md = latest.metadata
                text += (f"\n\nLatest trainer checkpoint: step {md.get('step', '?')} · validation score "
                         f"{md.get('validation_score', '?')}"
                         + (" (playing it)" if info is latest else " (not playing: the agent above plays)"))
        self.panels.agent_info.content = text
        if why:
            self.notify("Checkpoint not loaded", why, "red", 15)
        if self.q_overlay:
            self._paint_q()

    # moves ------------------------------------------------------------------------
    def _frame_sink(self, t0: float) -> Callable[[np.ndarray, np.ndarray], None]:
        """Send frames at DISPLAY_FPS wall-clock: the simulation runs ahead, we pace it."""
        k = 0

        def sink(pos: np.ndarray, quat: np.ndarray) -> None:
            nonlocal k
            if self.closed:
                return
            due = t0 + k / DISPLAY_FPS
            now = time.perf_counter()
            if due > now:
                time.sleep(due - now)
            self.scene.set_poses(pos, quat)
            if self._push is not None:
                at, q, force = self._push
                self.scene.show_pusher(at, q)
                if k % 3 == 0:
                    self.panels.show_force(f"Push force: {force:.2f} N")
            now = time.perf_counter()
            if self.timing.first_frame is None:
                self.timing.first_frame = now
            self.timing.frame_times.append(now)
            k += 1

        return sink

    def _play(self, move: Move, who: str) -> MoveOutcome | None:
        """Play one legal move through the backend, streaming frames; caller holds ``busy``."""
        before = self.tower
        cpu0 = time.process_time()
        t0 = time.perf_counter()
        self.timing.first_frame = None
        self.timing.frame_times = []
        self.panels.show_hint("")
        self._push = None
        try:
            out = self.backend.play(move, self._frame_sink(t0), fps=DISPLAY_FPS / self.speed,
                                    on_push=self._push_sink)
            self.scene.hide_pusher()
            self.scene.set_poses(*self.backend.poses())  # the settled end state
        except Exception as exc:  # a failed simulation must not take the tab down
            self._simulation_failed(exc, before)
            return None
        finally:
            self._push = None
        self.timing.finished = time.perf_counter()
        self.timing.cpu_seconds = time.process_time() - cpu0
        self.timing.collapsed = out.collapsed
        if self._push_move():
            self.panels.show_force(f"Peak force: {out.peak_force_n:.2f} N")
        if out.abandoned:
            # The tower answered: no move was made (the rules state is unchanged), the block is nudged.
            self._abandoned.add(move)
            if who == "you":
                self.note = f"Tight block {fmt_move(move)}: {out.abandoned}. Try another, or tap it (Extraction: tap)."
            else:  # the agent's turn goes on: say how far it has got, not what the user should do
                self.note = (f"Tight block {fmt_move(move)} for {who}: {out.abandoned}. "
                             f"It tries another ({len(self._abandoned)} stopped in this position so far).")
            self._new_position()
            self._refresh()
            return out
        self._abandoned = set()
        self.history.append(before)
        self.moves.append((move, who))
        self.note = out.note
        if self.mode == "Versus":
            # The two-player rule, decided by the rules (the physics says whether it fell).
            verdict = versus_outcome(out.tower, fell=out.collapsed)
            if verdict.over:
                you = who == "you"
                if verdict.mover_lost:
                    why = f" ({out.tower.failure})" if out.tower.failure else ""
                    self.game_over = ("You toppled the tower: the agent wins" if you
                                      else "The agent toppled the tower: you win") + why
                else:
                    left = "no legal move" if not out.tower.legal_moves() else "only toppling moves"
                    self.game_over = (f"The agent is left with {left}: you win" if you
                                      else f"You are left with {left}: the agent wins")
        elif out.collapsed:
            why = f" ({out.tower.failure})" if out.tower.failure else ""
            best = "" if self.start_optimum is None else f" (optimum {self.start_optimum})"
            self.game_over = f"The tower fell after {len(self.moves)} moves{best}{why}"
        elif not self.tower.legal_moves():
            self.game_over = "No legal move is left"
        self._new_position()
        self._refresh()
        return out

    def _simulation_failed(self, exc: Exception, before: Tower) -> None:
        """The simulation (a move, or a preview of one) failed: rebuild the game from ``before``."""
        if self.closed:
            return  # the tab went away mid-move: nothing to rebuild for
        self.notify("The simulation failed", f"{type(exc).__name__}: {exc}. The tower was rebuilt "
                    "from the rules state before the move.", "red", 12)
        self._start(before, self.backend.name, self.history, self.moves)

    def _push_sink(self, at: np.ndarray, q: np.ndarray, force: float) -> None:
        self._push = (at, q, force)

    def _push_move(self) -> bool:
        return self.backend.name == PHYSICS and self.extract in PUSHED_MODES

    def _new_position(self) -> None:
        """The position changed (a move, a nudge, a new game): older previews are void."""
        self._position += 1
        self._risk = {}
        self._risk_moves = []
        if self.risk and not self.closed:
            self._start_risk_preview()

    def _refuse_if_busy(self) -> bool:
        """Take ``busy`` and return False; or return True: a move is playing, or the tab has closed.

        A callback viser queued before the tab went away may still run: it must not start
        anything (a new physics process would have no owner)."""
        if self.closed:
            return True
        if self.busy.acquire(blocking=False):
            if self.closed:  # closed while we waited for the lock
                self.busy.release()
                return True
            return False
        self.notify("Please wait", "A move is still playing out; try again when it has finished.", "yellow", 3)
        return True

    def _refuse_if_over(self) -> bool:
        if self.game_over:
            self.notify("Game over", f"{self.game_over}. Press New game or Undo.", "yellow")
            return True
        return False

    def _begin_move(self, in_watch: str) -> bool:
        """Take ``busy`` for a move, or refuse (busy, game over, Watch mode) and return False.

        On True the caller plays its move and releases ``busy`` in a ``finally``."""
        self.timing.started = time.perf_counter()
        if self._refuse_if_busy():
            return False
        refused = self._refuse_if_over()
        if not refused and self.mode == "Watch":
            self.notify("Watch mode", in_watch)
            refused = True
        if refused:
            self.busy.release()
        return not refused

    def _on_block_click(self, body: int) -> None:
        if not self._begin_move("The agent is playing; switch Mode to Solo or Versus to play yourself."):
            return
        try:
            slots = self.backend.block_slots()
            if not 0 <= body < len(slots):
                return
            move = tuple(int(v) for v in slots[body])
            why = self.tower.forbidden_reason(move)
            if why is not None:
                self.notify("You can't take that block", f"{why[0].upper()}{why[1:]}.", "red", 5)
                return
            out = self._play(move, "you")
            # A push that stopped at a tight block is no move: it is still your turn.
            if self.mode == "Versus" and not self.game_over and out is not None and not out.abandoned:
                self._opponent_turn()
        finally:
            self.busy.release()

    def _opponent_turn(self) -> None:
        """The agent's turn in Versus; the status then says whether it kept a winning position."""
        before = self.tower
        # No pass in Jenga: the turn goes on until a block comes out, or none is left to try.
        out, checked = self._agent_plays(versus=True, tries=None)
        if out is None and checked == "no move":
            self.game_over = "The agent has no legal move: you win"
            self._refresh()
            return
        if out is None and checked == ALL_STOPPED:
            self.game_over = f"{checked} It cannot finish its turn: you win"
            self.note = f"{len(self._abandoned)} careful pushes stopped at tight blocks in this position."
            self._refresh()
            return
        if out is not None:
            self.note = " ".join(filter(None, [self.note, checked, players.value_kept_note(before, self.tower)]))
            self._refresh()

    def agent_move(self) -> None:
        """The "Agent move" button: the agent's greedy move (random legal for the fallback)."""
        if not self._begin_move("The agent is already playing on its own."):
            return
        try:
            out, checked = self._agent_plays(versus=self.mode == "Versus")
            if out is None and checked == "no move":
                self.notify("No move", "There is no legal move left.")
                return
            if out is None and checked == ALL_STOPPED:
                self.note = checked
                self._refresh()
                self.notify("The agent is stuck", "Every block it could pull has stopped at a tight block or "
                            "would topple the tower. Try a block yourself.")
                return
            if out is not None and checked:
                self.note = " ".join(filter(None, [self.note, checked]))
                self._refresh()
            if self.mode == "Versus" and not self.game_over and out is not None and not out.abandoned:
                # The agent moved for you; now it is its own turn.
                self._opponent_turn()
        finally:
            self.busy.release()

    def _network(self, versus: bool, strength: str) -> object | None:
        """The network that chooses this agent move, or None (random, the solver, the fallback)."""
        if strength != "DQN":
            return None
        if versus:
            info, _ = self.app.agents.versus()
            if info is not None and info.agent is not None:
                return info.agent
        return self.agent_info().agent

    def _agent_plays(self, versus: bool, strength: str | None = None,
                     tries: int | None = MAX_AGENT_TRIES) -> tuple[MoveOutcome | None, str]:
        """The agent's move, played; caller holds ``busy``. Returns the outcome and what the physics check did.

        In pybullet games the network's best move that the preview says stands is played
        (its top few are previewed in copies of the world); when a careful push is
        abandoned all the same, it tries its next choice, ``tries`` moves at most (None: until
        one comes out or every legal one has stopped). Elsewhere: the greedy move (or
        the random player / the solver, by ``strength``). ``(None, "no move")``: none legal;
        ``(None, ALL_STOPPED)``: every push it could try here has stopped (or the rest would topple).
        """
        strength = strength or (self.strength if versus else "DQN")
        network = self._network(versus, strength)
        # A stopped push joins _abandoned and is never tried again here, so the legal moves bound the tries.
        for _ in range(len(self.tower.legal_moves()) + 1 if tries is None else tries):
            if network is not None and self.backend.name == PHYSICS:
                # Previews take a few tenths of a second: say so at once, so the click is answered.
                self._say_meanwhile("The agent is checking its top choices in the physics before it moves…")
                try:
                    choice = checked_move(network, self.backend, exclude=self._abandoned)
                except ValueError:  # no legal move, or every one has stopped at a tight block
                    return None, ALL_STOPPED if self._abandoned else "no move"
                except Exception as exc:  # noqa: BLE001 - the world could not be previewed: it is broken
                    self._simulation_failed(exc, self.tower)
                    return None, "rebuilt"
                if choice.exhausted:  # the rest would topple: it will not
                    return None, ALL_STOPPED
                # Stuck: its best push that would only stop (a nudge that can free a block), never a topple.
                move, who, checked = choice.move, "DQN, physics-checked", choice.status()
            elif versus or strength != "DQN":
                move, who = players.opponent_move(strength, self.agent_info(), self.tower, self.rng,
                                                  self.app.agents.versus() if versus else None, self._abandoned)
                checked = ""
            else:
                move, who = players.agent_move(self.agent_info(), self.tower, self.rng, self._abandoned)
                checked = ""
            if move is None and self._abandoned:  # every legal push here has stopped at a tight block
                return None, ALL_STOPPED
            if move is None:
                return None, "no move"
            out = self._play(move, f"the agent ({who})")
            if out is None or not out.abandoned:
                return out, checked
        return out, "The agent's careful pushes all stopped: no block would come out cleanly."

    # overlays ---------------------------------------------------------------------
    def set_q_overlay(self, on: bool) -> None:
        self.q_overlay = on
        if self.closed:
            return
        if on:
            if self.risk:  # one overlay at a time: they paint the same blocks
                self.panels.risk_toggle.value = False
                self.risk = False
                self.panels.hide_risk()
            self._paint_q()
        else:
            self.scene.set_colours([None] * self.scene.block_count)
            self.panels.hide_q()

    def set_risk(self, on: bool) -> None:
        """The Risk overlay: every legal block painted by what the physics says pulling it does."""
        self.risk = on
        if self.closed:
            return
        if on:
            if self.q_overlay:
                self.panels.q_toggle.value = False
                self.q_overlay = False
                self.panels.hide_q()
            self._start_risk_preview()
            self._paint_risk()
        else:
            self._position += 1  # an answer still on its way is for an overlay that is off
            self.scene.set_colours([None] * self.scene.block_count)
            self.panels.hide_risk()

    def _start_risk_preview(self) -> None:
        """Preview this position's legal moves in the background; answers are painted as they come."""
        backend, position = self.backend, self._position
        if backend is None or self.game_over or self.tower.collapsed:
            return
        self._risk_moves = self.tower.legal_moves()

        def answer(move: Move, preview: MovePreview) -> None:
            if position == self._position and not self.closed:
                self._risk[move] = preview
                self._paint_risk()

        def run() -> None:
            try:
                backend.preview(None, on_result=answer, background=True)
            except Exception as exc:  # noqa: BLE001 - a preview must never take the tab down
                if position == self._position and not self.closed and self.risk:
                    self.panels.show_risk(None, f"Preview failed ({type(exc).__name__}: {exc}); it is tried "
                                                "again after the next move.")

        threading.Thread(target=run, name=f"risk-{self.client.client_id}", daemon=True).start()

    def _paint_risk(self) -> None:
        if self.closed or not self.risk or self.backend is None:
            return
        previews, legal = dict(self._risk), set(self._risk_moves)
        colours = []
        for slot in self.backend.block_slots():
            move = (int(slot[0]), int(slot[1]))
            got = previews.get(move)
            if got is not None and got.error is None:
                colours.append(risk_colour(got.collapsed, got.abandoned, got.max_drift_mm))
            else:
                colours.append(RISK_PENDING if move in legal and got is None else GREY)
        self.scene.set_colours(colours)
        push = self.extract == "push" and self.careful  # only a careful push can stop at a tight block
        if self.game_over:
            line = "Preview: the game is over."
        else:
            n = len(legal)
            topple = sum(p.collapsed for p in previews.values())
            line = f"Preview: {topple} of {n} moves topple"
            if push:
                line += f", {sum(p.abandoned and not p.collapsed for p in previews.values())} would stop (tight)"
            if len(previews) < n:
                line += f" (previewed {len(previews)} of {n}…)"
            if self.backend.name != PHYSICS:
                line += " (by the rules: the rules view has no simulation)"
        self.panels.show_risk(risk_legend_html(push), line)

    def _paint_q(self) -> None:
        t = self.tower
        q, why = players.q_values(self.agent_info(), t)
        slots = self.backend.block_slots()
        if q is None:
            self.scene.set_colours([None] * len(slots))
            self.panels.show_q(None, f"Q-values: {why}.")
            return
        lo, hi = (min(q.values()), max(q.values())) if q else (0.0, 1.0)
        span = hi - lo if hi > lo else 1.0
        colours = []
        for slot in slots:
            slot = tuple(slot)
            if slot in q:
                colours.append(q_colour((q[slot] - lo) / span))
            else:
                colours.append(GREY)
        self.scene.set_colours(colours)
        top = sorted(q.items(), key=lambda kv: -kv[1])[:3]
        lines = ["**Top moves (Q)**"] + [f"{i + 1}. {fmt_move(m)}: {v:.3f}" for i, (m, v) in enumerate(top)]
        if not q:
            lines = ["No legal move to rate."]
        self.panels.show_q(legend_html(lo, hi), "\n\n".join(lines))

    def show_hint(self) -> None:
        t = self.tower
        if self.game_over:
            self.panels.show_hint("The game is over.")
            return
        a, why = players.solver_analysis(t)
        lines = ["**Hint**"]
        if a is None:
            lines.append(f"Solver: {why}.")
        else:
            best = a.winning_moves if self.mode == "Versus" else a.longest_moves
            label = "winning moves" if self.mode == "Versus" else f"moves keeping the optimum ({a.max_moves} more)"
            if self.mode == "Versus" and not best:
                best, label = a.longest_moves, "no winning move; longest-lasting moves"
            shown = ", ".join(f"({m[0]}, {m[1]})" for m in list(best)[:6]) or "none (every pull topples)"
            lines.append(f"Solver's {label}: {shown}")
        move, who = players.agent_move(self.agent_info(), t, self.rng)
        verdict = ""
        if move is not None and a is not None:
            if self.mode == "Versus":
                verdict = " (a winning move)" if move in a.winning_moves else \
                    (" (no move wins here)" if not a.winning_moves else " (not a winning move)")
            elif move in a.longest_moves:
                verdict = " (one of the solver's best)"
            else:
                after = t.play(move)
                left = 0 if after.collapsed else (players.optimum(after) or 0) + 1
                verdict = f" (costs {a.max_moves - left} of the {a.max_moves} moves still possible)"
        lines.append(f"Agent's choice ({who}): {'none' if move is None else f'({move[0]}, {move[1]})'}{verdict}")
        self.panels.show_hint("\n\n".join(lines))

    # settings ---------------------------------------------------------------------
    # The page only offers valid values; anything else came from a hand-made message.
    # It is refused with a notification, changes nothing, and the control is put back.
    def _refuse_setting(self, label: str, value: object, allowed: str, control: object, current: object) -> None:
        self.notify(f"{label} not changed", f"{short_repr(value)} is not {allowed}.", "red", 6)
        if not self.closed:
            control.value = current

    def set_speed(self, speed: object) -> None:
        if not (is_real(speed) and SPEED_MIN <= speed <= SPEED_MAX):
            self._refuse_setting("Speed", speed, f"a speed from {SPEED_MIN} to {SPEED_MAX}", self.panels.speed,
                                 self.speed)
            return
        self.speed = float(speed)

    @staticmethod
    def _valid_levels(levels: object) -> bool:
        return is_real(levels) and levels == int(levels) and MIN_LEVELS <= levels <= MAX_LEVELS

    def set_levels(self, levels: object) -> None:
        """The Levels control moved: the height of the next new game (Watch's restarts too)."""
        if not self._valid_levels(levels):
            self._refuse_setting("Levels", levels, f"a whole number of levels from {MIN_LEVELS} to {MAX_LEVELS}",
                                 self.panels.levels, self.new_game_levels)
            return
        self.new_game_levels = int(levels)

    def set_strength(self, strength: object) -> None:
        if not is_choice(strength, players.STRENGTHS):
            self._refuse_setting("Opponent", strength, f"one of {', '.join(players.STRENGTHS)}",
                                 self.panels.strength, self.strength)
            return
        self.strength = strength
        self._refresh()

    def set_mode(self, mode: object) -> None:
        if not is_choice(mode, MODES):
            self._refuse_setting("Mode", mode, f"one of {', '.join(MODES)}", self.panels.mode, self.mode)
            return
        self.mode = mode
        self._watch_stop.set()
        if mode == "Watch":
            self._watch_stop = threading.Event()
            self._watch_thread = threading.Thread(target=self._watch_loop, args=(self._watch_stop,),
                                                  name=f"watch-{self.client.client_id}", daemon=True)
            self._watch_thread.start()
        self._refresh()

    def _watch_loop(self, stop: threading.Event) -> None:
        """Watch mode: the agent plays; a finished game restarts after a pause."""
        while not stop.is_set() and not self.closed:
            if not self.busy.acquire(timeout=0.5):
                continue
            try:
                if stop.is_set():
                    break
                if self.game_over:
                    pass
                else:
                    out, checked = self._agent_plays(versus=False, strength=self.strength)
                    if out is None and checked == "no move":
                        self.game_over = "No legal move is left"
                        self._refresh()
                    elif out is None and checked == ALL_STOPPED:
                        self.game_over = checked
                        self._refresh()
                    elif out is not None and checked:
                        self.note = " ".join(filter(None, [self.note, checked]))
                        self._refresh()
            finally:
                self.busy.release()
            if stop.wait(0.6 / self.speed):
                break
            if self.game_over and not stop.wait(2.5 / self.speed):
                with self.busy:
                    if not stop.is_set():
                        self._start(Tower.initial(self.new_game_levels), self.backend.name)

    # game controls ----------------------------------------------------------------
    def new_game(self, levels: object, physics: object, extract: object) -> None:
        if self._refuse_if_busy():
            return
        try:
            if not self._valid_levels(levels):
                self.notify("Bad level count", f"{short_repr(levels)}: choose {MIN_LEVELS} to {MAX_LEVELS} levels.",
                            "red")
                if not self.closed:
                    self.panels.levels.value = self.new_game_levels
                return
            if not (is_choice(physics, (PHYSICS, RULES)) and is_choice(extract, EXTRACT_MODES)):
                self.notify("No new game", f"Physics {short_repr(physics)} / extraction {short_repr(extract)}: "
                            f"choose {PHYSICS} or {RULES}, and {' or '.join(EXTRACT_MODES)}.", "red")
                return
            levels = self.new_game_levels = int(levels)
            self.extract = extract
            kind = self._claim_engine(physics, announce=True)
            self._start(Tower.initial(levels), kind)
            self.scene.frame_camera(levels)
        finally:
            self.busy.release()

    def undo(self) -> None:
        if self._refuse_if_busy():
            return
        try:
            if not self.history:
                self.notify("Nothing to undo", "No move has been made yet.")
                return
            plies = 2 if self.mode == "Versus" and len(self.history) >= 2 and self.moves[-1][1] != "you" else 1
            history, moves = self.history[:-plies], self.moves[:-plies]
            target = self.history[-plies]
            self._start(target, self.backend.name, history, moves)
        finally:
            self.busy.release()

    def set_engine(self, kind: object) -> None:
        """Switch pybullet <-> rules keeping the position and history (the tower is rebuilt)."""
        if not is_choice(kind, (PHYSICS, RULES)):
            self._refuse_setting("Physics", kind, f"{PHYSICS} or {RULES}", self.panels.physics, self.backend.name)
            return
        if kind == self.backend.name:
            return
        if self._refuse_if_busy():
            self.panels.physics.value = self.backend.name
            return
        try:
            if self.game_over:
                self.notify("Engine not switched", "The tower has fallen: press New game or Undo first.")
                self.panels.physics.value = self.backend.name
                return
            got = self._claim_engine(kind, announce=True)
            if got != self.backend.name:
                self._start(self.tower, got, self.history, self.moves)
        finally:
            self.busy.release()

    def set_extract(self, mode: object) -> None:
        if not is_choice(mode, EXTRACT_MODES):
            self._refuse_setting("Extraction", mode, " or ".join(EXTRACT_MODES), self.panels.extract, self.extract)
            return
        self.extract = mode
        with self.busy:  # the backend is not touched mid-move
            if hasattr(self.backend, "extract_mode"):
                self.backend.extract_mode = mode
            self._abandoned = set()  # a block a careful push stopped at may come out another way
        self._new_position()  # a push previews differently from a teleport
        self._refresh()

    def set_careful(self, careful: object) -> None:
        """The Careful push checkbox: pushes stop when the tower answers (the default), or push through."""
        if not isinstance(careful, bool):
            self._refuse_setting("Careful push", careful, "on or off", self.panels.careful, self.careful)
            return
        self.careful = careful
        with self.busy:  # the backend is not touched mid-move
            if hasattr(self.backend, "careful"):
                self.backend.careful = careful
            self._abandoned = set()  # pushed through, a block that stopped comes out
        self._new_position()
        self._refresh()

    def export_layout(self) -> None:
        self.panels.layout.value = self.tower.layout()
        self.notify("Position exported", f"Layout: {self.tower.layout()}", seconds=8)

    def import_layout(self, text: object) -> None:
        if self._refuse_if_busy():
            return
        try:
            if not isinstance(text, str):
                self.notify("Layout not imported", f"{short_repr(text)} is not layout text.", "red")
                return
            if len(text) > 400:
                self.notify("Layout not imported", "That text is too long for a tower.", "red")
                return
            try:
                tower = Tower.from_layout(text, self.tower.stability)
            except ValueError as exc:
                self.notify("Layout not imported", str(exc), "red", 10)
                return
            if tower.height > 3 * MAX_LEVELS:
                self.notify("Layout not imported", f"A tower of {tower.height} levels is taller than this app shows.",
                            "red")
                return
            self._start(tower, self.backend.name)
            self.scene.frame_camera(tower.height)
            self.notify("Position imported", tower.layout(), seconds=5)
        finally:
            self.busy.release()

    def pause_training(self, pause: bool) -> None:
        self.app.set_training_paused(pause)

    def show_training(self, state: TrainingState) -> None:
        """The trainer's state changed: the training line, the plot and the buttons."""
        if not self.closed:
            self.panels.set_training(state.text, state.games, state.scores, state.paused)

    def set_agent_choice(self, choice: object) -> None:
        """The "Play with" control: the best validated agent, or the trainer's latest checkpoint."""
        control = self.panels.agent_choice
        if not is_choice(choice, AGENT_CHOICES):
            self._refuse_setting("Play with", choice, f"one of {', '.join(AGENT_CHOICES)}", control,
                                 self.agent_choice)
            return
        self.agent_choice = choice
        self.agent_changed("")

    def close(self) -> None:
        """The tab went away: stop watching, free the physics slot."""
        self.closed = True
        self._watch_stop.set()
        with self.busy:
            if self.backend is not None:
                if self.backend.name == PHYSICS:
                    self.app.release_physics(self)
                self.backend.close()
