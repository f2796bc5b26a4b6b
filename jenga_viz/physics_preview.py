"""Previews: every candidate move played in a copy of the world, both cores at work.

A copy of a pybullet world is a forked process: ``fork`` copies the whole simulation
(bodies, contact caches, warm-start impulses) exactly, so a move played in the copy gets
the verdict it will get in the original, and the original is never stepped. A
:class:`~concurrent.futures.ProcessPoolExecutor` with the ``fork`` start method forks its
workers from the caller while the tower is locked and quiet; each worker keeps its copy
untouched by forking once more for every move it previews (a copy of the copy, gone after
the move). A worker that dies breaks the pool: the moves it had not answered are
previewed again by a fresh pool (forked from the same untouched tower), and the failure is
reported in :data:`FAILURES` and the log. Needs ``fork`` (Linux, macOS); elsewhere
:func:`preview_moves` raises ``RuntimeError``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import os
import threading
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Protocol

# How a block comes out is one value (``jenga_viz.extraction``); its names are kept here for imports.
from .extraction import EXTRACT_MODES, PUSHED_MODES, ExtractMode, check_extract_mode  # noqa: F401
from .tower import Move, is_whole

log = logging.getLogger(__name__)


class Previewable(Protocol):
    """A tower that can play a move (a :class:`~jenga_viz.physics.PhysicsTower`); its ``_lock`` guards it."""

    _lock: Any

    def extract(self, move: Move, mode: Any = ..., *, careful: bool = ...) -> Any: ...


@dataclass(frozen=True)
class MovePreview:
    """What one previewed move would do (see :meth:`PhysicsTower.preview`).

    ``collapsed``, ``reason``, ``max_drift_mm`` and ``peak_force_n`` are those of the
    :class:`ExtractResult` the move would get; ``abandoned`` says a careful push would stop.
    ``sim_seconds``: how long the move was simulated (where its settle ended).
    ``error`` is set (and the rest is empty) when the preview of this move failed.
    """

    collapsed: bool
    max_drift_mm: float
    peak_force_n: float
    reason: str | None
    abandoned: bool = False
    max_displacement_mm: float = 0.0
    error: str | None = None
    sim_seconds: float = 0.0

    @classmethod
    def of(cls, result: Any) -> "MovePreview":
        """From the :class:`~jenga_viz.physics.ExtractResult` of the move."""
        return cls(result.collapsed, result.max_drift_mm, result.peak_force_n, result.reason, result.abandoned,
                   result.max_displacement_mm, sim_seconds=result.sim_seconds)




#: Pools rebuilt because a worker died (for the tests and the page's status line).
FAILURES = {"pools_rebuilt": 0, "moves_failed": 0}
#: How many times the moves of a dead pool are tried again before they are reported failed.
RETRIES = 2
#: The tower the forked workers copy (set by the caller just before the pool forks).
_TOWER: Previewable | None = None


def preview_moves(tower: Previewable, moves: list[Move], mode: str, careful: bool, workers: int | None,
                  on_result: Callable[[Move, "MovePreview"], None] | None = None,
                  cancelled: Callable[[], bool] | None = None, nice: int = 0) -> dict[Move, "MovePreview"]:
    """Preview ``moves`` of ``tower`` (locked by the caller) in forked copies; see the module docstring.

    ``cancelled()`` is asked after every answer: when it says True the moves not yet
    started are dropped, the ones playing finish, and the previews so far are returned.
    ``nice``: the workers run at this much more niceness than the caller (the page's
    previews: the server and the moves being shown come first on a busy machine).
    """
    if "fork" not in multiprocessing.get_all_start_methods():
        raise RuntimeError("previews need the fork start method (Linux or macOS)")
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1):
        raise ValueError(f"workers must be a positive whole number, got {workers!r}")
    if not is_whole(nice) or not 0 <= nice <= 19:
        raise ValueError(f"nice must be a whole number from 0 to 19, got {nice!r}")
    global _TOWER
    out: dict[Move, MovePreview] = {}
    pending = list(moves)
    attempt = 0
    _TOWER = tower
    try:
        while pending:
            try:
                with ProcessPoolExecutor(max_workers=min(workers or os.cpu_count() or 1, len(pending)),
                                         mp_context=multiprocessing.get_context("fork"),
                                         initializer=_lower_priority, initargs=(nice,)) as pool:
                    futures = {pool.submit(_preview_in_copy, m, mode, careful): m for m in pending}
                    for future in as_completed(futures):
                        move = futures[future]
                        out[move] = future.result()
                        pending.remove(move)
                        if on_result is not None:
                            on_result(move, out[move])
                        if cancelled is not None and cancelled():
                            pool.shutdown(wait=True, cancel_futures=True)
                            return {m: out[m] for m in moves if m in out}
            except BrokenProcessPool as exc:
                attempt += 1
                FAILURES["pools_rebuilt"] += 1
                log.warning("a preview worker died (%s); %d move(s) left to preview, attempt %d of %d",
                            exc, len(pending), attempt, RETRIES + 1)
                if attempt > RETRIES:
                    for move in pending:
                        out[move] = MovePreview(False, 0.0, 0.0, None, error=f"the preview worker died: {exc}")
                        FAILURES["moves_failed"] += 1
                        if on_result is not None:
                            on_result(move, out[move])
                    pending = []
    finally:
        _TOWER = None
    return {m: out[m] for m in moves}


def _lower_priority(nice: int) -> None:
    """In a pool worker, first: raise its niceness by ``nice`` (its forked copies inherit it)."""
    if nice:
        os.nice(nice)


def _preview_in_copy(move: Move, mode: str, careful: bool) -> "MovePreview":
    """In a pool worker: play ``move`` in a fork of this worker's copy of the tower, so the copy stays untouched."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the copy of the copy: play the move, send the preview, vanish
        try:  # nothing may escape: this process is a copy of a pool worker and must never act as one
            os.close(read)
            try:
                data = json.dumps(["ok", dataclasses.asdict(_play(move, mode, careful))]).encode()
            except BaseException as exc:  # noqa: BLE001 - everything goes back to the caller
                data = json.dumps(["error", f"{type(exc).__name__}: {exc}"]).encode()
            with os.fdopen(write, "wb") as fh:
                fh.write(data)
        finally:
            os._exit(0)
    os.close(write)
    with os.fdopen(read, "rb") as fh:
        data = fh.read()
    _, status = os.waitpid(pid, 0)
    if not data:
        raise RuntimeError(f"the preview of move {move} died ({_status_text(status)})")
    kind, payload = json.loads(data)  # plain data: a preview never carries code
    if kind == "error":
        raise RuntimeError(f"the preview of move {move} failed: {payload}")
    return MovePreview(**payload)


def _play(move: Move, mode: str, careful: bool) -> "MovePreview":
    tower = _TOWER
    assert tower is not None, "no tower to preview: preview_moves sets it before forking"
    tower._lock = threading.RLock()  # the caller's thread holds the copied lock; this process has one thread
    return MovePreview.of(tower.extract(move, mode=mode, careful=careful))


def _status_text(status: int) -> str:
    if os.WIFSIGNALED(status):
        return f"killed by signal {os.WTERMSIG(status)}"
    return f"exit status {os.WEXITSTATUS(status)}"
