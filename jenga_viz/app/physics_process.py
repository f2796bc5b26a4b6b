"""Pybullet games in their own processes, so a simulation never holds the web server's GIL.

pybullet keeps Python's interpreter lock for the whole of every ``stepSimulation``: with
four physics tabs in the server process, stepping (and building worlds) was about two
thirds of the server's samples under ``bench load`` and every other tab's websocket
messages waited behind it (p99 437 ms against a 250 ms goal). Here each physics game is a
:class:`~jenga_viz.app.backends.PhysicsBackend` in a child process; the server keeps a
:class:`ProcessPhysicsBackend`, which has the same face as every backend (``poses``,
``block_slots``, ``play(move, on_frame, fps)``) and forwards frames as they arrive.

Children are forked from a ``forkserver`` that has already imported pybullet and numpy
(a new game costs a fork, not an interpreter start), and never from the threaded server
itself. A child that dies, hangs or reports a failure surfaces as a
:class:`~jenga_viz.physics.PhysicsError` on the server side, which the session answers
the way it answers a simulation blowing up: the game is rebuilt from the rules state.
A child exits when its pipe closes, so it cannot outlive the server by more than a read.

The pipe carries only messages between this server and the children it started (never
data from a page or a file), so multiprocessing's pickling is safe here.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import threading
from collections.abc import Iterator
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from jenga_viz.app.backends import (
    PHYSICS,
    FrameSink,
    MoveOutcome,
    PhysicsBackend,
    PreviewSink,
    PushSink,
    require_legal,
)
from jenga_viz.extraction import Extraction
from jenga_viz.physics_preview import MovePreview
from jenga_viz.physics import PhysicsError
from jenga_viz.tower import Move, Tower

#: The name every game's process carries (``ps``, ``multiprocessing.active_children()``).
PROCESS_NAME = "jenga-physics"
#: Longest wait for a child to build its world (a fresh tower settles 3 s of simulated time).
START_TIMEOUT_S = 60.0
#: Longest wait for the next message while a move plays (a frame, or the move's end).
REPLY_TIMEOUT_S = 30.0
#: Longest wait for a child to exit after its pipe closed, before it is killed.
EXIT_TIMEOUT_S = 5.0

_context_lock = threading.Lock()
_context: Any = None


def _mp_context() -> Any:
    """The forkserver context, preloaded with this module (and so pybullet and numpy).

    Where there is no forkserver (Windows), ``spawn``: each game then starts an interpreter.
    """
    global _context
    with _context_lock:
        if _context is None:
            if "forkserver" in multiprocessing.get_all_start_methods():
                ctx = multiprocessing.get_context("forkserver")
                ctx.set_forkserver_preload([__name__])
            else:  # pragma: no cover - not on Linux
                ctx = multiprocessing.get_context("spawn")
            _context = ctx
        return _context


def live_games() -> int:
    """Physics game processes this process started that are still running (reaps the ended)."""
    return sum(1 for c in multiprocessing.active_children() if c.name == PROCESS_NAME)


def warm_up() -> None:
    """Start the forkserver now (it imports pybullet once, ~1 s), not on the first game."""
    if _mp_context().get_start_method() == "forkserver":
        import multiprocessing.forkserver

        multiprocessing.forkserver.ensure_running()


# --- the child ----------------------------------------------------------------------

def _error(exc: BaseException) -> tuple[str, str, str]:
    return ("error", type(exc).__name__, str(exc))


def _set_body_pose(backend: PhysicsBackend, body: int, position: Any, xyzw: Any) -> None:
    """Fault injection for the hardening tests: put one body anywhere (NaN included)."""
    import pybullet as p

    sim = backend._sim
    with sim._lock:
        p.resetBasePositionAndOrientation(sim._bodies[body], list(position), list(xyzw),
                                          physicsClientId=sim._client)


def _serve(conn: Connection, tower: Tower, extraction: Extraction, seed: int) -> None:
    """The child: one PhysicsBackend, driven by messages until the pipe closes.

    A preview answers move by move (``preview_result``) and ends with ``preview_done``;
    any message that arrives meanwhile (the server sends ``cancel`` before a move) ends
    it early, so a click waits for at most the previews already playing.
    """
    # Ctrl-C in a terminal reaches the whole process group: the server shuts us down itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Previews fork worker processes, which multiprocessing refuses to a daemonic process.
    # Only this copy of the flag changes: the server's record of this process stays daemonic,
    # so the server still stops it when it exits.
    multiprocessing.current_process().daemon = False
    try:
        backend = PhysicsBackend(tower, extraction, seed)
    except Exception as exc:
        conn.send(_error(exc))
        return
    try:
        conn.send(("ready", backend.block_dimensions(), backend.block_slots(), backend.poses()))
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return
            op = msg[0]
            if op == "close":
                return
            if op == "play":
                _, move, fps, backend.extraction = msg
                try:
                    out = backend.play(move, lambda pos, quat: conn.send(("frame", pos, quat)), fps,
                                       on_push=lambda at, q, force: conn.send(("push", at, q, force)))
                except Exception as exc:
                    conn.send(_error(exc))
                    continue
                conn.send(("done", out, backend.block_slots(), backend.poses()))
            elif op == "preview":
                _, moves, backend.extraction = msg
                try:
                    got = backend.preview(moves, lambda m, p: conn.send(("preview_result", m, p)),
                                          cancelled=conn.poll)
                except Exception as exc:
                    conn.send(_error(exc))
                    continue
                conn.send(("preview_done", len(got)))
            elif op == "cancel":
                pass  # it came after the preview it meant to stop had ended
            elif op == "set_body_pose":
                _set_body_pose(backend, *msg[1:])
                conn.send(("ok",))
    except (BrokenPipeError, EOFError, OSError):
        return  # the server went away mid-move
    finally:
        backend.close()


# --- the server side ----------------------------------------------------------------

class ProcessPhysicsBackend:
    """A pybullet game running in a child process; see the module docstring.

    The rules state, block slots and poses are kept here, as the child last reported
    them (every change comes through :meth:`play`), so reading them costs no round trip.
    Like every backend it has one owner; a lock keeps two calls off the pipe at once.
    """

    name = PHYSICS

    def __init__(self, tower: Tower, extraction: Extraction = Extraction.TELEPORT, seed: int = 0) -> None:
        if not isinstance(tower, Tower):
            raise ValueError(f"a physics game needs a Tower, got {type(tower).__name__}")
        if not isinstance(extraction, Extraction):
            raise ValueError(f"a physics game needs an Extraction, got {extraction!r}")
        self.extraction = extraction
        self.tower = tower
        self._lock = threading.Lock()
        #: Set by a move (or a foreground preview) that wants the pipe: a background preview stops.
        self._wanted = threading.Event()
        #: Background previews that stopped early to let a move or a foreground preview through.
        self.previews_given_way = 0
        ctx = _mp_context()
        self._conn, child_end = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(target=_serve, args=(child_end, tower, extraction, int(seed)),
                                 name=PROCESS_NAME, daemon=True)
        try:
            self._proc.start()
        except BaseException:
            self._conn.close()
            raise
        finally:
            child_end.close()
        try:
            reply = self._receive(START_TIMEOUT_S, "build the tower")
            if reply[0] != "ready":
                raise self._failure(reply)
        except BaseException:
            self.close()
            raise
        _, self._dims, slots, (self._pos, self._quat) = reply
        self._slots = [tuple(s) for s in slots]

    @property
    def pid(self) -> int | None:
        """The child's process id (for tests and diagnostics)."""
        return self._proc.pid

    def block_dimensions(self) -> np.ndarray:
        return self._dims.copy()

    def block_slots(self) -> list[tuple[int, int]]:
        return list(self._slots)

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        return self._pos.copy(), self._quat.copy()

    def play(self, move: Move, on_frame: FrameSink, fps: float, on_push: PushSink | None = None) -> MoveOutcome:
        require_legal(self.tower, move)
        with self._pipe(foreground=True):
            self._send(("play", (int(move[0]), int(move[1])), float(fps), self.extraction))
            while True:
                reply = self._receive(REPLY_TIMEOUT_S, "play the move")
                if reply[0] in ("frame", "push"):
                    try:
                        if reply[0] == "frame":
                            on_frame(reply[1], reply[2])
                        elif on_push is not None:
                            on_push(reply[1], reply[2], reply[3])
                    except BaseException:
                        # The rest of this move's frames are still in the pipe: the next reply
                        # would be read as the next move's. This game is over; stop the child.
                        self._proc.kill()
                        raise
                elif reply[0] == "done":
                    _, out, slots, (self._pos, self._quat) = reply
                    self._slots = [tuple(s) for s in slots]
                    self.tower = out.tower
                    return out
                else:
                    raise self._failure(reply)

    def preview(self, moves: list[Move] | None, on_result: PreviewSink | None = None,
                background: bool = False) -> dict[Move, MovePreview]:
        """Each move (``None``: every legal one) played in a copy of the game's world, by the child.

        A ``background`` preview (the Risk overlay) gives the pipe up to a move or a
        foreground preview: it stops early and returns what it has so far.
        """
        if moves is not None:
            for move in moves:
                require_legal(self.tower, move)
            moves = [(int(m[0]), int(m[1])) for m in moves]
        out: dict[Move, MovePreview] = {}
        with self._pipe(foreground=not background):
            self._send(("preview", moves, self.extraction))
            cancelled = False
            while True:
                if background and not cancelled and self._wanted.is_set():
                    self._send(("cancel",))
                    cancelled = True
                reply = self._receive(REPLY_TIMEOUT_S, "preview a move")
                if reply[0] == "preview_result":
                    out[tuple(reply[1])] = reply[2]
                    if on_result is not None:
                        on_result(tuple(reply[1]), reply[2])
                elif reply[0] == "preview_done":
                    asked = len(moves) if moves is not None else len(self.tower.legal_moves())
                    self.previews_given_way += cancelled and len(out) < asked  # it really stopped early
                    return out
                else:
                    raise self._failure(reply)

    @contextlib.contextmanager
    def _pipe(self, foreground: bool) -> Iterator[None]:
        """Hold the pipe; a foreground caller first asks a running background preview to stop."""
        if foreground:
            self._wanted.set()
        try:
            with self._lock:
                if foreground:
                    self._wanted.clear()
                yield
        finally:
            if foreground:
                self._wanted.clear()

    def set_body_pose(self, body: int, position: Any, xyzw: Any) -> None:
        """Fault injection (hardening tests): move one simulated body, NaN allowed."""
        with self._lock:
            self._send(("set_body_pose", int(body), [float(v) for v in position], [float(v) for v in xyzw]))
            reply = self._receive(REPLY_TIMEOUT_S, "move a body")
            if reply[0] != "ok":
                raise self._failure(reply)

    def close(self) -> None:
        """Stop the child (it exits when its pipe closes; killed if it does not).

        Not while :meth:`play` runs on another thread: like every backend's, the caller
        serialises calls (the session's ``busy`` lock)."""
        try:
            self._conn.send(("close",))
        except (OSError, ValueError):
            pass
        self._conn.close()
        self._proc.join(EXIT_TIMEOUT_S)
        if self._proc.exitcode is None:
            self._proc.kill()
            self._proc.join(EXIT_TIMEOUT_S)

    # pipe ---------------------------------------------------------------------------
    def _send(self, msg: tuple) -> None:
        try:
            self._conn.send(msg)
        except (OSError, ValueError) as exc:
            raise PhysicsError(f"the physics process is gone ({self._exit_text()})") from exc

    def _receive(self, timeout: float, doing: str) -> tuple:
        try:
            if not self._conn.poll(timeout):
                self._proc.kill()
                raise PhysicsError(f"the physics process did not {doing} within {timeout:.0f} s; it was stopped")
            return self._conn.recv()
        except (EOFError, OSError) as exc:
            raise PhysicsError(f"the physics process stopped while trying to {doing} ({self._exit_text()})") from exc

    def _exit_text(self) -> str:
        self._proc.join(0.5)
        code = self._proc.exitcode
        if code is None:
            return "still running"
        if code < 0:
            try:
                return f"killed by signal {signal.Signals(-code).name}"
            except ValueError:
                return f"killed by signal {-code}"
        return f"exit code {code}"

    @staticmethod
    def _failure(reply: tuple) -> Exception:
        """The child's exception, as the same kind where callers tell kinds apart."""
        if reply[0] != "error":
            return PhysicsError(f"unexpected reply from the physics process: {reply[0]!r}")
        _, kind, text = reply
        if kind == "ValueError":
            return ValueError(text)
        if kind == "PhysicsError":
            return PhysicsError(text)
        return PhysicsError(f"{kind}: {text}")
