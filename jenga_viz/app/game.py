"""One tab's game, without the page: history and undo, turns and Versus verdicts, the agent's turn.

Plain Python: nothing here imports viser, nor anything that does (``tests/test_imports.py``
checks). A :class:`TabGame` plays moves through a backend (pybullet or the rules view),
records them, and decides what they mean: the Versus verdict (from
:func:`jenga_viz.tower.versus_outcome`), the end of a solo game, the agent's turn with the
blocks it has tried. Control comes back as values (:class:`MoveResult`, :class:`TurnResult`
with a :class:`Turn`), never as sentences to compare; the sentences it writes (``over``,
``note``, :meth:`TabGame.status_text`) are what the page shows. The session
(``session.py``) wires a game to a scene and panels; ``tests/test_app_game.py`` plays games
with it and no server.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Generator
from dataclasses import dataclass
from enum import Enum, StrEnum
from typing import NamedTuple, Protocol

from jenga_viz.agent.checked import checked_move
from jenga_viz.app import players
from jenga_viz.app.backends import PHYSICS, RULES, Backend, FrameSink, MoveOutcome, PushSink
from jenga_viz.extraction import Extraction
from jenga_viz.tower import Move, Tower, versus_outcome

#: An agent whose careful push stopped tries its next choice, this many moves at most a press of
#: Agent move (the page answers in seconds; press again for more). The Versus opponent's own turn
#: is not capped: it cannot pass, so it tries until a block comes out or none is left to try.
MAX_AGENT_TRIES = 6
#: What the page says when every legal push in this position has stopped at a tight block (or would topple).
ALL_STOPPED = "The agent is stuck: every block it could pull has stopped at a tight block or would topple the tower."
#: What the page says when an Agent move's tries ran out, every one a careful push that stopped.
TRIES_RAN_OUT = "The agent's careful pushes all stopped: no block would come out cleanly."


class Mode(StrEnum):
    """The tab's mode (the Mode control's options)."""

    SOLO = "Solo"
    VERSUS = "Versus"
    WATCH = "Watch"


MODES: tuple[str, ...] = tuple(m.value for m in Mode)


class Role(Enum):
    """Whose turn the agent plays: Agent move (for you), Watch (on its own), or its Versus reply."""

    HELPER = "helper"
    WATCHER = "watcher"
    OPPONENT = "opponent"


class Turn(Enum):
    """How an agent's turn ended."""

    MOVED = "moved"          #: a block came out (the tower may have fallen)
    TRIES_RAN_OUT = "tries"  #: it had tries left to make no more: every one a careful push that stopped
    STUCK = "stuck"          #: every block it could pull has stopped at a tight block, or would topple
    NO_MOVE = "no move"      #: no legal move is left
    FAILED = "failed"        #: the simulation failed; the caller rebuilds the world from ``rebuild_from``


def fmt_move(move: Move) -> str:
    return f"level {move[0]}, slot {move[1]}"


@dataclass(frozen=True)
class MoveResult:
    """One move played through the backend."""

    move: Move
    who: str
    before: Tower
    outcome: MoveOutcome | None = None  #: None when the simulation failed (``error``)
    error: Exception | None = None

    @property
    def stopped(self) -> bool:
        """A careful push that stopped: no move was made, the block is nudged in its slot."""
        return self.outcome is not None and bool(self.outcome.abandoned)

    @property
    def made(self) -> bool:
        """The block came out (the tower stood or fell)."""
        return self.outcome is not None and not self.outcome.abandoned


@dataclass(frozen=True)
class TurnResult:
    """How an agent's turn ended, and with which move."""

    end: Turn
    last: MoveResult | None = None   #: the last move it played (MOVED: the one that came out)
    checked: str = ""                #: what the physics check did, for the status ("" when nothing)
    error: Exception | None = None   #: FAILED: what failed
    rebuild_from: Tower | None = None  #: FAILED: the rules state to rebuild the world from


@dataclass(frozen=True)
class Ending:
    """How the game ended: who won (None in a solo game) and the line the status shows."""

    text: str
    winner: str | None = None  #: "you" or "the agent" in Versus


class Chosen(NamedTuple):
    """The agent's next try: the move (None: nothing is left to try), who chose it, and what the
    physics check did (a line for the status, "" when nothing; ``overruled``: it played another
    than the network's first choice)."""

    move: Move | None
    who: str
    checked: str = ""
    overruled: bool = False


class MoveSinks(NamedTuple):
    """Where a move's frames and push readings go, and the simulated frames per second to ask for."""

    frame: FrameSink
    push: PushSink
    fps: float


class MoveView(Protocol):
    """Whoever shows the game (the session: scene and panels), as moves play out."""

    def sinks(self) -> MoveSinks:
        """A move starts: where its frames go."""
    def checking(self) -> None:
        """The agent previews its choices in the physics before it moves (a few tenths of a second)."""
    def moved(self, result: MoveResult) -> None:
        """A move is over and recorded (made, or a careful push that stopped)."""


class AgentSource(Protocol):
    """Where the game's agents come from (the session: the server's shared agents)."""

    def agent_info(self) -> players.AgentInfo:
        """The solo agent for this game's height."""
    def versus_agent(self) -> tuple[players.AgentInfo | None, str]:
        """The two-player agent, or None and why not."""


BackendFactory = Callable[[str, Tower, Extraction, int], Backend]


def _default_backend(kind: str, tower: Tower, extraction: Extraction, seed: int) -> Backend:
    from jenga_viz.app.engine import make_backend

    return make_backend(kind, tower, extraction, seed)


class TabGame:
    """The game in one tab: see the module docstring. ``restart`` builds its first backend."""

    def __init__(self, agents: AgentSource, rng: random.Random, levels: int,
                 extraction: Extraction = Extraction.TELEPORT, make_backend: BackendFactory = _default_backend) -> None:
        self.agents = agents
        self.rng = rng
        self.mode = Mode.SOLO
        self.strength = "DQN"  #: the Versus opponent (players.STRENGTHS)
        self.extraction = extraction
        self._make_backend = make_backend
        self.backend: Backend | None = None
        self.history: list[Tower] = []
        self.moves: list[tuple[Move, str]] = []
        self.over: Ending | None = None
        self.note = ""  #: what the last move (or turn) has to say; the status shows it in italics
        #: Moves whose careful push stopped in this position (nobody tries them again here).
        self.tried: set[Move] = set()
        self.start_optimum: int | None = None
        self.start_levels = levels
        #: Bumped by every :meth:`restart` (New game, Undo, Import, another engine, a rebuild).
        self.restarts = 0

    @property
    def tower(self) -> Tower:
        assert self.backend is not None
        return self.backend.tower

    @property
    def physics(self) -> bool:
        return self.backend is not None and self.backend.name == PHYSICS

    def tower_slots(self) -> list[Move]:
        """The (level, slot) of every body the backend shows, index-aligned with its poses."""
        return [(int(s[0]), int(s[1])) for s in self._live().block_slots()]

    # positions -------------------------------------------------------------------
    def restart(self, tower: Tower, kind: str, history: list[Tower] | None = None,
                moves: list[tuple[Move, str]] | None = None) -> Exception | None:
        """A fresh backend of ``kind`` for ``tower`` (the old one closed): a new game, or with
        ``history`` and ``moves`` the same game rebuilt. Returns why pybullet failed to start
        (the game then runs on the rules view), or None."""
        old, failed = self.backend, None
        try:
            self.backend = self._make_backend(kind, tower, self.extraction, len(history or []))
        except Exception as exc:  # a broken physics start must not take the tab down
            failed = exc
            self.backend = self._make_backend(RULES, tower, self.extraction, 0)
        if old is not None:
            old.close()
        if history is None:
            self.history, self.moves = [], []
            self.start_optimum = players.optimum(tower)
            self.start_levels = tower.initial_levels
        else:
            self.history, self.moves = history, moves or []
        self.over = None
        self.note = ""
        self.tried = set()
        self.restarts += 1
        return failed

    def undo_plies(self) -> int:
        """How many moves Undo takes back: yours and the agent's reply in Versus, else one (0: none made)."""
        if not self.history:
            return 0
        reply = self.mode == Mode.VERSUS and len(self.history) >= 2 and self.moves[-1][1] != "you"
        return 2 if reply else 1

    def undo(self) -> bool:
        """Take the last move back (see :meth:`undo_plies`), rebuilding the backend; False when none was made."""
        plies = self.undo_plies()
        if not plies:
            return False
        assert self.backend is not None
        self.restart(self.history[-plies], self.backend.name, self.history[:-plies], self.moves[:-plies])
        return True

    def set_extraction(self, extraction: Extraction) -> None:
        """From the next move on (the caller holds the tab's lock: the backend is not touched mid-move)."""
        self.extraction = extraction
        if self.backend is not None:
            self.backend.extraction = extraction
        self.tried = set()  # a block a careful push stopped at may come out another way

    # moves -----------------------------------------------------------------------
    def play(self, move: Move, who: str, view: MoveView) -> MoveResult:
        """Play one legal move through the backend and record what it did; the caller holds the tab's lock."""
        before = self.tower
        frame, push, fps = view.sinks()
        try:
            out = self._live().play(move, frame, fps=fps, on_push=push)
        except Exception as exc:  # a failed simulation must not take the tab down: the caller rebuilds
            return MoveResult(move, who, before, error=exc)
        result = MoveResult(move, who, before, out)
        if out.abandoned:
            # The tower answered: no move was made (the rules state is unchanged), the block is nudged.
            self.tried.add(move)
            if who == "you":
                self.note = f"Tight block {fmt_move(move)}: {out.abandoned}. Try another, or tap it (Extraction: tap)."
            else:  # the agent's turn goes on: say how far it has got, not what the user should do
                self.note = (f"Tight block {fmt_move(move)} for {who}: {out.abandoned}. "
                             f"It tries another ({len(self.tried)} stopped in this position so far).")
        else:
            self.tried = set()
            self.history.append(before)
            self.moves.append((move, who))
            self.note = out.note
            self.over = self._verdict(out, you=who == "you")
        view.moved(result)
        return result

    def _live(self) -> Backend:
        assert self.backend is not None
        return self.backend

    def _verdict(self, out: MoveOutcome, you: bool) -> Ending | None:
        """Whether the move just made ended the game: Versus by the rules' two-player verdict (the
        physics says whether it fell), else when the tower fell or no legal move is left."""
        if self.mode == Mode.VERSUS:
            verdict = versus_outcome(out.tower, fell=out.collapsed)
            if not verdict.over:
                return None
            if verdict.mover_lost:
                why = f" ({verdict.loser_reason})" if verdict.loser_reason else ""
                return (Ending(f"You toppled the tower: the agent wins{why}", "the agent") if you
                        else Ending(f"The agent toppled the tower: you win{why}", "you"))
            return (Ending(f"The agent is left with {verdict.loser_reason}: you win", "you") if you
                    else Ending(f"You are left with {verdict.loser_reason}: the agent wins", "the agent"))
        if out.collapsed:
            why = f" ({out.tower.failure})" if out.tower.failure else ""
            best = "" if self.start_optimum is None else f" (optimum {self.start_optimum})"
            return Ending(f"The tower fell after {len(self.moves)} moves{best}{why}")
        if not self.tower.legal_moves():
            return Ending("No legal move is left")
        return None

    # the agent's turn ------------------------------------------------------------
    def _network(self, versus: bool, strength: str) -> object | None:
        """The network that chooses this agent move, or None (random, the solver, the fallback)."""
        if strength != "DQN":
            return None
        if versus:
            info, _ = self.agents.versus_agent()
            if info is not None and info.agent is not None:
                return info.agent
        return self.agents.agent_info().agent

    def choose(self, role: Role, view: MoveView) -> Chosen | TurnResult:
        """The agent's next try as ``role`` (not a block it has tried here), or how the turn ends."""
        versus = role is Role.OPPONENT or (role is Role.HELPER and self.mode == Mode.VERSUS)
        strength = self.strength if role is not Role.HELPER or versus else "DQN"
        return self._choose(versus, strength, self._network(versus, strength), view)

    def _choose(self, versus: bool, strength: str, network: object | None, view: MoveView) -> Chosen | TurnResult:
        if network is not None and self.physics:
            view.checking()
            try:
                choice = checked_move(network, self._live(), exclude=self.tried)
            except ValueError:  # no legal move, or every one has stopped at a tight block
                return TurnResult(Turn.STUCK if self.tried else Turn.NO_MOVE)
            except Exception as exc:  # noqa: BLE001 - the world could not be previewed: it is broken
                return TurnResult(Turn.FAILED, error=exc, rebuild_from=self.tower)
            if choice.exhausted:  # the rest would topple: it will not
                return TurnResult(Turn.STUCK)
            # Stuck: its best push that would only stop (a nudge that can free a block), never a topple.
            return Chosen(choice.move, "DQN, physics-checked", choice.status(), choice.overruled)
        if versus or strength != "DQN":
            versus_agent = self.agents.versus_agent() if versus else None
            move, who = players.opponent_move(strength, self.agents.agent_info(), self.tower, self.rng,
                                              versus_agent, self.tried)
        else:
            move, who = players.agent_move(self.agents.agent_info(), self.tower, self.rng, self.tried)
        return Chosen(move, who)

    def agent_turn(self, role: Role, view: MoveView) -> Generator[Move | MoveResult, None, TurnResult]:
        """The agent's turn, step by step: it yields the move it chose before playing it, and the
        move's result when it was a careful push that stopped (another try follows); each yield is a
        point where the turn may be stopped. The generator returns how the turn ended.

        In pybullet games the network's best move that the preview says stands is played (its
        top few are previewed in copies of the world); elsewhere the greedy move, or the random
        player / the solver as the Versus opponent. A stopped push joins :attr:`tried` and is
        never tried again here. An Agent move or a Watch move makes :data:`MAX_AGENT_TRIES`
        tries at most; the Versus opponent's turn is not capped (no pass in Jenga), so the
        legal moves bound it.
        """
        tries = len(self.tower.legal_moves()) + 1 if role is Role.OPPONENT else MAX_AGENT_TRIES
        last: MoveResult | None = None
        for _ in range(tries):
            chosen = self.choose(role, view)
            if isinstance(chosen, TurnResult):
                return TurnResult(chosen.end, last, error=chosen.error, rebuild_from=chosen.rebuild_from)
            move, who, checked, _ = chosen
            if move is None:  # nothing left, or every legal push here has stopped at a tight block
                return TurnResult(Turn.STUCK if self.tried else Turn.NO_MOVE, last)
            yield move  # chosen (and checked in the physics), not played yet
            last = self.play(move, f"the agent ({who})", view)
            if last.error is not None:
                return TurnResult(Turn.FAILED, last, error=last.error, rebuild_from=last.before)
            if not last.stopped:
                return TurnResult(Turn.MOVED, last, checked)
            yield last
        return TurnResult(Turn.TRIES_RAN_OUT, last, TRIES_RAN_OUT)

    def conclude(self, turn: TurnResult, role: Role, before: Tower) -> None:
        """Write what the agent's turn ended in (``before``: the position it started from) into
        :attr:`over` and :attr:`note`; FAILED is the caller's to rebuild."""
        end = turn.end
        if role is Role.OPPONENT:
            if end is Turn.NO_MOVE:
                self.over = Ending("The agent has no legal move: you win", "you")
            elif end is Turn.STUCK:
                self.over = Ending(f"{ALL_STOPPED} It cannot finish its turn: you win", "you")
                self.note = f"{len(self.tried)} careful pushes stopped at tight blocks in this position."
            elif end in (Turn.MOVED, Turn.TRIES_RAN_OUT):
                self.note = " ".join(filter(None, [self.note, turn.checked,
                                                   players.value_kept_note(before, self.tower)]))
            return
        if end is Turn.STUCK:
            if role is Role.WATCHER:
                self.over = Ending(ALL_STOPPED)
            else:
                self.note = ALL_STOPPED
        elif end is Turn.NO_MOVE and role is Role.WATCHER:
            self.over = Ending("No legal move is left")
        elif end in (Turn.MOVED, Turn.TRIES_RAN_OUT):
            self.note = " ".join(filter(None, [self.note, turn.checked]))

    def watched_game_ended(self, stuck: bool) -> None:
        """A game Watch played (by the game driver) is over: the agent was stuck, or the rules
        ended it (the tower fell: the move's verdict said so; or no safe move is left)."""
        if stuck:
            self.over = Ending(ALL_STOPPED)
        elif self.over is None:
            best = "" if self.start_optimum is None else f" (optimum {self.start_optimum})"
            self.over = Ending(f"No safe move is left after {len(self.moves)} moves{best}")

    # what the page shows ---------------------------------------------------------
    def status_text(self, extra: str = "") -> str:
        """The status panel's markdown; ``extra`` is said after the note."""
        t = self.tower
        engine = f"pybullet ({self.extraction.label})" if self.physics else \
            "rules engine (scripted animation, not a simulation)"
        lines = [f"**{self.mode}** · Moves: {len(self.moves)} · Blocks: {t.block_count} · Height: {t.height} levels"]
        if self.mode == Mode.SOLO:
            best = "unknown (solver unavailable)" if self.start_optimum is None else str(self.start_optimum)
            lines.append(f"Optimum from this start: {best} moves")
        if self.mode == Mode.VERSUS and self.over is None:
            lines.append(f"Your turn (opponent: {self.strength})")
        if self.moves:
            (m, who) = self.moves[-1]
            lines.append(f"Last move: {fmt_move(m)} by {who}")
        if self.over:
            lines.append(f"**{self.over.text}**")
        elif t.is_terminal():
            lines.append("No safe move is left: any pull topples the tower.")
        note = " ".join(filter(None, [self.note, extra]))
        if note:
            lines.append(f"_{note}_")
        lines.append(f"Engine: {engine}")
        return "\n\n".join(lines)

    def hint_text(self) -> str:
        """The Hint panel: the solver's best moves beside the agent's choice."""
        t = self.tower
        if self.over:
            return "The game is over."
        a, why = players.solver_analysis(t)
        versus = self.mode == Mode.VERSUS
        lines = ["**Hint**"]
        if a is None:
            lines.append(f"Solver: {why}.")
        else:
            best = a.winning_moves if versus else a.longest_moves
            label = "winning moves" if versus else f"moves keeping the optimum ({a.max_moves} more)"
            if versus and not best:
                best, label = a.longest_moves, "no winning move; longest-lasting moves"
            shown = ", ".join(f"({m[0]}, {m[1]})" for m in list(best)[:6]) or "none (every pull topples)"
            lines.append(f"Solver's {label}: {shown}")
        move, who = players.agent_move(self.agents.agent_info(), t, self.rng)
        verdict = ""
        if move is not None and a is not None:
            if versus:
                verdict = " (a winning move)" if move in a.winning_moves else \
                    (" (no move wins here)" if not a.winning_moves else " (not a winning move)")
            elif move in a.longest_moves:
                verdict = " (one of the solver's best)"
            else:
                after = t.play(move)
                left = 0 if after.collapsed else (players.optimum(after) or 0) + 1
                verdict = f" (costs {a.max_moves - left} of the {a.max_moves} moves still possible)"
        lines.append(f"Agent's choice ({who}): {'none' if move is None else f'({move[0]}, {move[1]})'}{verdict}")
        return "\n\n".join(lines)
