"""The rules' moves played in the physics: :class:`PhysicsTower`, the public face of the package.

A move takes a block out (teleported, pushed, tapped or felt, with :class:`~.hand.Hand`),
lays it on top where the rules say, and lets the :class:`~.world.World` settle; the verdict
of that settle is the move's. This module keeps the rules state (``PhysicsTower.tower``) in
step with the bodies and checks every argument before anything is simulated.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..physics_preview import ExtractMode, MovePreview, check_extract_mode, preview_moves
from ..tower import Move, Tower, is_whole, place_on_top
from .hand import NO_PUSH, PUSH_SPEED, RETURN_MIN_M, TAP_SPEED, Hand, PushCallback, PushOutcome
from .recipe import MAX_LEVELS, PLACE_SECONDS, RECIPE, PhysicsRecipe
from .world import FrameCallback, SettleResult, World


@dataclass(frozen=True)
class ExtractResult:
    """What one move did in the physics.

    ``collapsed`` is the physics verdict; ``rules_collapsed`` what ``Tower.play`` says.
    ``moved_blocks`` lists bodies (other than the pulled one) that moved more than 1 mm
    or tilted more than 2 degrees. ``peak_force_n`` is the peak push force (0.0 for a
    teleport). ``sim_seconds`` is real-time-equivalent simulated time. ``abandoned``: a
    careful push stopped because the tower answered (the block stays in its slot, the
    rules state is unchanged); ``pushed_mm`` is how far the block was pushed.
    ``max_displacement_mm`` is the largest displacement of any other block by the move.
    ``tapped``: a feel move whose careful push stopped, so the block was tapped out.
    """

    collapsed: bool
    moved_blocks: tuple[int, ...]
    peak_force_n: float
    sim_seconds: float
    wall_seconds: float
    rules_collapsed: bool = False
    reason: str | None = None
    placed: Move | None = None
    max_drift_mm: float = 0.0
    abandoned: bool = False
    pushed_mm: float = 0.0
    max_displacement_mm: float = 0.0
    tapped: bool = False


@dataclass(frozen=True)
class _Pull:
    """One block being taken out: which body, the rest poses before, what the pusher did, and when it began."""

    index: int
    before: tuple[np.ndarray, np.ndarray]
    push: PushOutcome
    start: float
    rules_collapsed: bool


class PhysicsTower:
    """A pybullet tower mirroring a :class:`Tower`; see :mod:`jenga_viz.physics` for the recipe.

    Build one with :meth:`from_tower` or :meth:`from_layout`; call :meth:`close` (or use
    it as a context manager) when done. Body ``i`` keeps its identity for the tower's
    life: the pulled block is the same body, now on top.
    """

    # construction ---------------------------------------------------------------
    def __init__(self, tower: Tower, seed: int = 0, variation: bool = True,
                 recipe: PhysicsRecipe = RECIPE) -> None:
        if not isinstance(tower, Tower):
            raise ValueError(f"PhysicsTower needs a Tower, got {type(tower).__name__}")
        if tower.collapsed:
            raise ValueError("cannot build a physics tower from a collapsed Tower: start from a standing one")
        if not isinstance(recipe, PhysicsRecipe):
            raise ValueError(f"recipe must be a PhysicsRecipe, got {type(recipe).__name__}")
        if not 1 <= len(tower.levels) <= MAX_LEVELS or any(not 0 < lv <= 0b111 for lv in tower.levels):
            raise ValueError(f"a physics tower has 1 to {MAX_LEVELS} levels of 1 to 3 blocks, got "
                             f"{len(tower.levels)} levels {tower.levels[:8]!r}{'...' if len(tower.levels) > 8 else ''}")
        if not is_whole(seed) or seed < 0:
            raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
        self._lock = threading.RLock()
        self._seed = int(seed)
        self._recipe = recipe
        self.tower = tower
        self._world = World(tower.levels, np.random.default_rng(self._seed), variation, recipe)
        self._hand = Hand(self._world)
        try:
            result = self._settle(3.0, hand=None)
            if result.collapsed:
                raise ValueError(f"layout {tower.layout()!r} does not stand in the physics: {result.reason}")
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_tower(cls, tower: Tower, seed: int = 0, variation: bool = True,
                   recipe: PhysicsRecipe = RECIPE) -> "PhysicsTower":
        """A physics tower for ``tower``; ``variation=False`` makes every block the mean block."""
        return cls(tower, seed=seed, variation=variation, recipe=recipe)

    @classmethod
    def from_layout(cls, text: str, seed: int = 0, variation: bool = True,
                    stability: str = "zwick", recipe: PhysicsRecipe = RECIPE) -> "PhysicsTower":
        """From layout notation (top level first); refuses what ``Tower.from_layout`` refuses."""
        return cls(Tower.from_layout(text, stability), seed=seed, variation=variation, recipe=recipe)

    # views ----------------------------------------------------------------------
    @property
    def block_count(self) -> int:
        """Number of bodies (blocks) in the tower; constant for its life."""
        return len(self._world.bodies)

    @property
    def seed(self) -> int:
        return self._seed

    @property
    def recipe(self) -> PhysicsRecipe:
        """The simulation recipe this tower was built with."""
        return self._recipe

    # The pybullet client and body ids, for fault injection (app/physics_process.py) and tests.
    @property
    def _client(self) -> int:
        return self._world.client

    @property
    def _bodies(self) -> list[int]:
        return self._world.bodies

    @property
    def _scale(self) -> float:
        return self._world.scale

    def block_dimensions(self) -> np.ndarray:
        """``(N, 3)`` length, width, height of each body in metres.

        In a body's own frame the width lies along x, the length along y, the height along z.
        """
        return self._world.dims.copy()

    def block_masses(self) -> np.ndarray:
        """``(N,)`` mass of each body in kilograms."""
        return np.array(self._world.masses)

    def block_slots(self) -> list[Move]:
        """The rules position ``(level, slot)`` of each body, index-aligned with :meth:`poses`."""
        with self._lock:
            return list(self._world.slots)

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(N, 3)`` in metres and orientations as ``(N, 4)`` wxyz quaternions."""
        with self._lock:
            self._check_open()
            return self._world.frame()

    # public simulation ----------------------------------------------------------
    def _settle(self, max_seconds: float, hand: int | None, on_frame: FrameCallback | None = None,
                fps: float = 30.0, early_stop: bool = True) -> SettleResult:
        return self._world.settle(max_seconds, hand, on_frame, fps, early_stop)

    def _fell(self, levels: tuple[int, ...] | list[int], reason: str | None) -> Tower:
        """The rules state of a tower pybullet saw fall (the one place its verdict enters the rules)."""
        return Tower(tuple(levels), self.tower.stability, True, f"pybullet: {reason}")

    def settle(self, max_seconds: float = 2.0, on_frame: FrameCallback | None = None, fps: float = 30.0,
               early_stop: bool = True) -> SettleResult:
        """Simulate until every block is at rest, a collapse is seen, or ``max_seconds`` pass.

        At rest: every block slower than 10 mm/s and 0.2 rad/s for 0.05 s (checked after at
        least 0.1 s). Collapse: a block tilts more than 15 degrees, drops more than half a
        block height below its rest pose (the pose at the end of the last settle that
        stood), or touches the table while not on level 0. ``max_drift_mm`` is the largest
        displacement from the rest pose seen. A collapse found here sets
        ``tower.collapsed``. ``early_stop=False`` runs the full ``max_seconds``.
        """
        _check_seconds("max_seconds", max_seconds)
        _check_fps(fps, on_frame=on_frame)
        with self._lock:
            self._check_open()
            result = self._settle(float(max_seconds), None, on_frame, fps, early_stop)
            if result.collapsed and not self.tower.collapsed:
                self.tower = self._fell(self.tower.levels, result.reason)
            return result

    def fall(self, seconds: float = 2.0, on_frame: FrameCallback | None = None, fps: float = 30.0) -> int:
        """Keep simulating for ``seconds`` with no checks and no early stop: to show a fall.

        :meth:`settle` and :meth:`extract` stop at the first sign of collapse (right for a
        verdict, too early for a picture). Returns how many frames ``on_frame`` received.
        Changes no verdict and no rules state.
        """
        _check_seconds("seconds", seconds)
        _check_fps(fps, on_frame=on_frame)
        with self._lock:
            self._check_open()
            return self._world.fall(seconds, on_frame, fps)

    def extract(self, move: Move, mode: ExtractMode = "teleport",
                on_frame: FrameCallback | None = None, fps: float = 30.0, careful: bool = False,
                on_push: PushCallback | None = None) -> ExtractResult:
        """Pull ``move`` = ``(level, slot)`` out and place it on top, as the rules say.

        ``teleport`` (the seed's method): the block vanishes into the hand, the tower is
        simulated standing without it, then it is dropped onto the top. ``push``: a
        pusher drives the block out along its long axis at 50 mm/s while the tower reacts
        through friction, recording the peak push force; once clear the block is placed
        on top. ``tap``: the same push at :data:`TAP_SPEED` (2 m/s), a flick too quick for
        friction to drag the tower above the block along. ``feel``: a careful push, and when
        it stops, a tap from the slot it was put back in (a skilled player's feel, then flick;
        the result says ``tapped``). ``careful=True`` (push only) stops
        as soon as the tower answers: another block moved more than 1 mm or turned more than
        2 degrees, or the force passed :data:`CAREFUL_FORCE_N`; the block is put back in its
        slot, the rules state does not change and the result says ``abandoned``. ``on_frame(positions, wxyz)``
        is called every ``1/fps`` simulated seconds; during a push ``on_push(position,
        wxyz, force_n)`` gets the pusher's pose and the force at the same times.
        Illegal moves raise ``ValueError`` and change nothing.
        """
        check_extract_mode(mode, careful)
        _check_fps(fps, on_frame=on_frame, on_push=on_push)
        with self._lock:
            self._check_open()
            why = self.tower.forbidden_reason(move)
            if why is not None:
                raise ValueError(f"illegal move {move!r}: {why}")
            if mode == "feel":
                return self._feel(move, on_frame, fps, on_push)
            return self._pull((int(move[0]), int(move[1])), mode, on_frame, fps, careful, on_push)

    def _pull(self, move: Move, mode: str, on_frame: FrameCallback | None, fps: float, careful: bool,
              on_push: PushCallback | None) -> ExtractResult:
        """A teleport, push or tap of a legal ``move`` (see :meth:`extract`)."""
        w = self._world
        start = time.perf_counter()
        rules_collapsed = self.tower.play(move).collapsed
        index = w.slots.index(move)
        before = w.rest[0].copy(), w.rest[1].copy()
        removed = list(self.tower.levels)
        removed[move[0]] &= ~(1 << move[1])
        if mode == "teleport":
            push = NO_PUSH
        else:
            speed = TAP_SPEED if mode == "tap" else PUSH_SPEED
            push = self._hand.push(index, on_frame, fps, careful, on_push, speed=speed)
        pull = _Pull(index, before, push, start, rules_collapsed)
        hold = push.result
        if hold.collapsed:
            self.tower = self._fell(removed, hold.reason)
            return self._result(pull, True, hold.sim_seconds, hold.reason, None, hold.max_drift_mm)
        if push.abandoned is not None:
            return self._put_back(pull, on_frame, fps, on_push)
        placed_levels, placed = place_on_top(removed)
        self._hand.place(index, placed)
        after = w.settle(PLACE_SECONDS, None, on_frame, fps,
                         rule=self._recipe.teleport_settle if mode == "teleport" else None)
        self.tower = self._fell(placed_levels, after.reason) if after.collapsed else \
            Tower(tuple(placed_levels), self.tower.stability)
        return self._result(pull, after.collapsed, hold.sim_seconds + after.sim_seconds, after.reason, placed,
                            max(hold.max_drift_mm, after.max_drift_mm))

    def _put_back(self, pull: _Pull, on_frame: FrameCallback | None, fps: float,
                  on_push: PushCallback | None) -> ExtractResult:
        """After a careful push stopped: the official rules put a block moved out of place back
        before another is tried, so it is pushed back into its slot from its other end (carefully:
        it stops there too if the tower answers), and the tower settles."""
        push = pull.push
        sim, drift = push.result.sim_seconds, push.result.max_drift_mm
        if push.pushed_m > RETURN_MIN_M:
            back = self._hand.push(pull.index, on_frame, fps, careful=True, on_push=on_push,
                                   back_by=push.pushed_m).result
            sim, drift = sim + back.sim_seconds, max(drift, back.max_drift_mm)
            if back.collapsed:
                self.tower = self._fell(self.tower.levels, back.reason)
                return self._result(pull, True, sim, back.reason, None, drift, abandoned=True)
        after = self._world.settle(PLACE_SECONDS, None, on_frame, fps)
        if after.collapsed:
            self.tower = self._fell(self.tower.levels, after.reason)
        return self._result(pull, after.collapsed, sim + after.sim_seconds,
                            after.reason if after.collapsed else push.abandoned, None,
                            max(drift, after.max_drift_mm), abandoned=True)

    def _result(self, pull: _Pull, collapsed: bool, sim: float, reason: str | None, placed: Move | None,
                drift: float, abandoned: bool = False) -> ExtractResult:
        moved, displaced = self._world.moved_since(pull.before, pull.index)
        return ExtractResult(collapsed, moved, float(pull.push.peak_force_n), sim,
                             time.perf_counter() - pull.start, pull.rules_collapsed, reason, placed, drift,
                             abandoned, pull.push.pushed_m * 1e3, displaced)

    def _feel(self, move: Move, on_frame: FrameCallback | None, fps: float,
              on_push: PushCallback | None) -> ExtractResult:
        """``mode="feel"``: a careful push; when the tower answers, the block is put back in its
        slot (as after any careful push that stops) and tapped out from there. The result
        covers both: the larger force, the time and distance of both, and what moved since
        before the push. (Tapping from where the push stopped, without putting it back, was
        measured and dropped: 5.9 mm of displacement against 2.7 mm, docs/physics.md.)"""
        w = self._world
        index = w.slots.index((int(move[0]), int(move[1])))
        before = w.rest[0].copy(), w.rest[1].copy()
        felt = self.extract(move, "push", on_frame, fps, careful=True, on_push=on_push)
        if not felt.abandoned or felt.collapsed:
            return felt
        tapped = self.extract(move, "tap", on_frame, fps, on_push=on_push)
        moved, displaced = w.moved_since(before, index)
        return dataclasses.replace(
            tapped, moved_blocks=moved, max_displacement_mm=displaced, tapped=True,
            peak_force_n=max(felt.peak_force_n, tapped.peak_force_n),
            sim_seconds=felt.sim_seconds + tapped.sim_seconds, wall_seconds=felt.wall_seconds + tapped.wall_seconds,
            max_drift_mm=max(felt.max_drift_mm, tapped.max_drift_mm), pushed_mm=felt.pushed_mm + tapped.pushed_mm)

    # preview ----------------------------------------------------------------------
    def preview(self, moves: list[Move] | None = None, mode: ExtractMode = "teleport",
                careful: bool = False, workers: int | None = None,
                on_result: Callable[[Move, MovePreview], None] | None = None,
                cancelled: Callable[[], bool] | None = None, nice: int = 0) -> dict[Move, MovePreview]:
        """What each move would do, played from the current state in a copy of the world.

        ``moves=None`` previews every legal move (the toppling ones included). Each move is
        played exactly as :meth:`extract` would play it, in a forked copy of this process,
        so the verdict is the one the move will get; this tower is never stepped, and its
        poses and every later result stay bit-identical to a twin that never previewed.
        ``workers`` processes (default: one per core) share the moves; ``on_result(move,
        preview)`` is called as each arrives; when ``cancelled()`` (asked after each) says True,
        the previews so far are returned (the rest are dropped). ``nice`` (0-19) lowers the workers'
        priority by that much. An illegal move, or a collapsed or closed tower, raises ``ValueError``
        and changes nothing. See :mod:`jenga_viz.physics_preview`.
        """
        check_extract_mode(mode, careful)
        with self._lock:
            self._check_open()
            if self.tower.collapsed:
                raise ValueError("the tower has collapsed: there is nothing to preview")
            _check_callbacks(on_result=on_result)
            if moves is None:
                moves = self.tower.legal_moves()
            elif not isinstance(moves, (list, tuple)):
                raise ValueError(f"moves must be a list of (level, slot) pairs or None, got {type(moves).__name__}")
            else:
                for m in moves:
                    why = self.tower.forbidden_reason(m)
                    if why is not None:
                        raise ValueError(f"illegal move {m!r}: {why}")
                moves = [(int(m[0]), int(m[1])) for m in moves]
            return preview_moves(self, list(dict.fromkeys(moves)), mode, careful, workers, on_result, cancelled, nice)

    # lifetime -------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._world.closed:
            raise ValueError("this PhysicsTower is closed: build a new one")

    def close(self) -> None:
        """Disconnect the pybullet client; the tower is unusable afterwards."""
        with self._lock:
            self._world.close()

    def __enter__(self) -> "PhysicsTower":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


def _check_seconds(name: str, seconds: object) -> None:
    """``seconds`` is a positive finite number (checked before anything moves)."""
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"{name} must be a positive number of seconds, got {seconds!r}")


def _check_fps(fps: float, **callbacks: object) -> None:
    """``fps`` is a positive number and each named callback is None or callable (checked before
    anything moves, so a bad argument leaves the tower as it was)."""
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number of frames per second, got {fps!r}")
    _check_callbacks(**callbacks)


def _check_callbacks(**callbacks: object) -> None:
    """Each named callback is None or callable."""
    for name, fn in callbacks.items():
        if fn is not None and not callable(fn):
            raise ValueError(f"{name} must be a function or None, got {type(fn).__name__}")
