"""The two things that can move the blocks of one game: pybullet, or the rules view.

Both present the same pose-driven face to the scene: ``N`` bodies with stable
identities, ``poses()`` and ``block_slots()`` index-aligned, and ``play(move,
on_frame, fps)`` that calls ``on_frame(positions, wxyz)`` for every frame of the
move as it plays out. The rules engine (``Tower``) always decides what is legal;
pybullet only decides whether the tower stood. The rules view's animation is
scripted (pull, lift, place; a tipping fall on collapse), and says so in the UI.

A backend has one owner: the tab's lock is held around every move (``play``) and every
rebuild, so moves never interleave. The Risk overlay's previews run on a thread of their
own, without that lock: ``PhysicsBackend.preview`` plays its copies under the
``PhysicsTower``'s own lock, and ``ProcessPhysicsBackend`` keeps one call on its pipe at a
time (a background preview gives way to a move), so a pybullet client is still never
touched from two threads. The web app's pybullet games run ``PhysicsBackend`` in a child
process (``physics_process.ProcessPhysicsBackend``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from jenga_viz.app import geometry as geo
from jenga_viz.extraction import Extraction
from jenga_viz.physics_preview import MovePreview
from jenga_viz.tower import Move, Tower, place_on_top

FrameSink = Callable[[np.ndarray, np.ndarray], None]
#: ``push_sink(position, wxyz, force_n)``: the push fingertip's pose and the force, as it pushes.
PushSink = Callable[[np.ndarray, np.ndarray, float], None]
#: ``on_result(move, preview)``: one previewed move's :class:`~jenga_viz.physics_preview.MovePreview`.
PreviewSink = Callable[[Move, MovePreview], None]
PHYSICS = "pybullet"
RULES = "rules"
#: How long a fall keeps playing after the simulation calls the collapse (real seconds).
FALL_SECONDS = 1.6
#: How long the page shows the hand pulling a teleported block out (real seconds).
HAND_SECONDS = 0.3
#: Niceness the page's previews run at above the physics process: clicks and shown moves first.
PREVIEW_NICE = 5
#: Roughly where the default camera looks from (x, y): blocks are pulled out towards it.
CAMERA_SIDE = np.array([0.55, -0.78, 0.0])


@dataclass(frozen=True)
class MoveOutcome:
    """What a played move did."""

    tower: Tower          #: rules state after the move
    collapsed: bool       #: the tower fell (in the simulation, or by the rules in the rules view)
    frames: int           #: frames handed to ``on_frame``
    note: str = ""        #: e.g. where the simulation and the rules model disagreed
    peak_force_n: float = 0.0  #: a push's peak force (0 for a teleport or the rules view)
    abandoned: str = ""   #: a careful push that stopped: why (the block stays, the rules state is unchanged)
    tapped: bool = False  #: a feel move whose careful push stopped, so the block was tapped out


class Backend(Protocol):
    """What a session reads and calls on the thing that moves its blocks (see the module docstring)."""

    name: str
    #: The rules state the blocks show.
    tower: Tower
    #: How the next move (and preview) takes a block out; set between moves. The rules view
    #: keeps it but has no blocks to push.
    extraction: Extraction

    def block_dimensions(self) -> np.ndarray: ...
    def block_slots(self) -> list[tuple[int, int]]: ...
    def poses(self) -> tuple[np.ndarray, np.ndarray]: ...
    def play(self, move: Move, on_frame: FrameSink, fps: float, on_push: PushSink | None = None) -> MoveOutcome: ...
    def preview(self, moves: list[Move] | None, on_result: PreviewSink | None = None,
                background: bool = False) -> dict[Move, MovePreview]: ...
    def close(self) -> None: ...


def require_legal(tower: Tower, move: Move) -> None:
    """Raise ``ValueError`` (saying why) unless ``move`` is legal on ``tower``."""
    why = tower.forbidden_reason(move)
    if why is not None:
        raise ValueError(f"illegal move {move}: {why}")


def placement(before: Tower) -> Move:
    """Where the pulled block goes on ``before``'s top (the rules' placement order)."""
    return place_on_top(before.levels)[1]


class RulesBackend:
    """Blocks placed by the rules engine; moves animated by a short script.

    ``seconds`` is the length of one move's animation at speed 1.
    """

    name = RULES

    def __init__(self, tower: Tower, seconds: float = 1.0, extraction: Extraction = Extraction.TELEPORT) -> None:
        self.tower = tower
        self.extraction = extraction
        self.seconds = seconds
        self._slots = geo.tower_slots(tower)
        self._pos, self._quat = geo.poses_for_slots(self._slots)

    def block_dimensions(self) -> np.ndarray:
        return np.tile(geo.BLOCK_DIMENSIONS, (len(self._slots), 1))

    def block_slots(self) -> list[tuple[int, int]]:
        return list(self._slots)

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        return self._pos.copy(), self._quat.copy()

    def preview(self, moves: list[Move] | None, on_result: PreviewSink | None = None,
                background: bool = False) -> dict[Move, MovePreview]:
        """The rules' verdict on each move (there is no simulation to ask in the rules view)."""
        moves = self.tower.legal_moves() if moves is None else moves
        out = {}
        for move in moves:
            require_legal(self.tower, move)
            after = self.tower.play(move)
            out[move] = MovePreview(after.collapsed, 0.0, 0.0, after.failure)
            if on_result is not None:
                on_result(move, out[move])
        return out

    def play(self, move: Move, on_frame: FrameSink, fps: float, on_push: PushSink | None = None) -> MoveOutcome:
        require_legal(self.tower, move)
        before = self.tower
        after = before.play(move)
        body = self._slots.index((int(move[0]), int(move[1])))
        frames = 0
        n_pull = max(2, round(fps * self.seconds * 0.4))
        level = int(move[0])
        start_p, start_q = self._pos[body].copy(), self._quat[body].copy()
        # Pull straight out along the block's long axis (towards -y or +x, the camera side).
        out_dir = np.array([0.0, -1.0, 0.0]) if level % 2 == 0 else np.array([1.0, 0.0, 0.0])
        out_p = start_p + out_dir * geo.BLOCK_LENGTH * 1.15
        for i in range(1, n_pull + 1):
            self._pos[body] = start_p + (out_p - start_p) * geo.smoothstep(i / n_pull)
            on_frame(self._pos.copy(), self._quat.copy())
            frames += 1
        if after.collapsed:
            frames += self._fall(level, int(move[1]), body, on_frame, fps)
            self._slots[body] = (-1, -1)
            self.tower = after
            return MoveOutcome(after, True, frames, "rules view: scripted fall, not a simulation")
        # Lift above the top, carry over, turn to the destination level's direction, lower.
        dest = placement(before)
        dest_p, dest_q = geo.slot_pose(*dest)
        lift_z = (before.height + 1.5) * geo.BLOCK_HEIGHT
        path = [out_p, np.array([out_p[0], out_p[1], lift_z]),
                np.array([dest_p[0], dest_p[1], lift_z]), dest_p]
        n_leg = max(2, round(fps * self.seconds * 0.6 / 3))
        for leg in range(3):
            a, b = path[leg], path[leg + 1]
            for i in range(1, n_leg + 1):
                t = geo.smoothstep(i / n_leg)
                self._pos[body] = a + (b - a) * t
                if leg == 1:
                    self._quat[body] = geo.slerp(start_q, dest_q, t)
                on_frame(self._pos.copy(), self._quat.copy())
                frames += 1
        self._pos[body], self._quat[body] = dest_p, dest_q
        self._slots[body] = dest
        self.tower = after
        return MoveOutcome(after, False, frames)

    def _fall(self, level: int, slot: int, body: int, on_frame: FrameSink, fps: float) -> int:
        """Tip everything above ``level`` over the edge on the pulled block's side, then drop it."""
        above = [i for i, (k, _) in enumerate(self._slots) if k > level and i != body]
        if not above:
            return 0
        h = geo.BLOCK_HEIGHT
        half = 1.5 * geo.BLOCK_WIDTH
        across = np.array([1.0, 0.0, 0.0]) if level % 2 == 0 else np.array([0.0, 1.0, 0.0])
        side = -1.0 if slot <= 1 else 1.0
        pivot = across * side * half + np.array([0.0, 0.0, (level + 1) * h])
        axis = np.cross(np.array([0.0, 0.0, 1.0]), across * side)
        base_p, base_q = self._pos[above].copy(), self._quat[above].copy()
        n_tip = max(3, round(fps * 0.7))
        n_drop = max(2, round(fps * 0.3))
        frames = 0
        angle_end = math.radians(88)
        for i in range(1, n_tip + n_drop + 1):
            t_tip = min(1.0, i / n_tip)
            angle = angle_end * t_tip * t_tip  # accelerating, like a fall
            q = geo.quat_from_axis_angle(axis, angle)
            p = pivot + geo.quat_rotate(q, base_p - pivot)
            if i > n_tip:
                t = (i - n_tip) / n_drop
                p = p - np.array([0.0, 0.0, (level + 1) * h * t * t])
            self._pos[above] = p
            self._quat[above] = geo.quat_mul(q, base_q)
            on_frame(self._pos.copy(), self._quat.copy())
            frames += 1
        return frames

    def close(self) -> None:
        pass


class PhysicsBackend:
    """A pybullet tower (``jenga_viz.physics.PhysicsTower``) for one game."""

    name = PHYSICS

    def __init__(self, tower: Tower, extraction: Extraction = Extraction.TELEPORT, seed: int = 0) -> None:
        from jenga_viz.physics import PhysicsTower  # imported late: pybullet is heavy

        self.extraction = extraction
        self._sim = PhysicsTower.from_tower(tower, seed=seed)

    @property
    def tower(self) -> Tower:
        return self._sim.tower

    def block_dimensions(self) -> np.ndarray:
        # The simulation reports (length, width, height); its bodies lie long along local y.
        return np.asarray(self._sim.block_dimensions(), dtype=float)[:, [1, 0, 2]]

    def block_slots(self) -> list[tuple[int, int]]:
        return [tuple(s) for s in self._sim.block_slots()]

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = self._sim.poses()
        return np.asarray(pos, dtype=float), np.asarray(quat, dtype=float)

    def preview(self, moves: list[Move] | None, on_result: PreviewSink | None = None,
                background: bool = False, cancelled: Callable[[], bool] | None = None) -> dict[Move, MovePreview]:
        """Each move played in a copy of the world, the way :meth:`play` would play it now.

        The copies run at :data:`PREVIEW_NICE` more niceness: on a busy machine the server's
        answers to clicks and the moves being shown come first.
        """
        e = self.extraction
        return self._sim.preview(moves, mode=e.mode, careful=e.careful, on_result=on_result, cancelled=cancelled,
                                 nice=PREVIEW_NICE)

    def play(self, move: Move, on_frame: FrameSink, fps: float, on_push: PushSink | None = None) -> MoveOutcome:
        require_legal(self._sim.tower, move)
        frames = 0

        def sink(pos: np.ndarray, quat: np.ndarray) -> None:
            nonlocal frames
            frames += 1
            on_frame(np.asarray(pos, dtype=float), np.asarray(quat, dtype=float))

        e = self.extraction
        if not e.pushed:  # a teleport: nothing to see in the simulation, so show the hand
            self._show_hand(move, sink, fps)
        result = self._sim.extract(move, mode=e.mode, on_frame=sink, fps=fps, careful=e.careful, on_push=on_push)
        after = self._sim.tower
        rules_fell = bool(result.rules_collapsed)
        note = ""
        if result.abandoned and not result.collapsed:
            return MoveOutcome(after, False, frames, "", result.peak_force_n, result.reason or "the tower answered")
        if result.collapsed and not rules_fell:
            note = "the simulation toppled where the rules model says the tower stands"
        elif rules_fell and not result.collapsed:
            note = "the rules model says this move topples the tower; the simulation kept it standing"
        if result.tapped:
            note = " ".join(filter(None, ["Tight block: the careful push stopped, so it was tapped out.", note]))
        if result.collapsed:
            frames += self._fall(on_frame, fps)
        # The physics decides whether the tower stood.
        return MoveOutcome(after, bool(result.collapsed), frames, note, result.peak_force_n, tapped=bool(result.tapped))

    def _show_hand(self, move: Move, sink: FrameSink, fps: float, seconds: float = HAND_SECONDS) -> None:
        """Teleport takes the block out of the simulation at once (the seed's method: nothing
        in the tower feels the pull), so the page would only see it jump to the top. Before
        the simulation runs, show the hand sliding it straight out along its long axis, the
        rest of the tower untouched, which is what a teleport means."""
        slots = self.block_slots()
        body = slots.index((int(move[0]), int(move[1])))
        pos, quat = self.poses()
        dims = self.block_dimensions()[body]
        local = np.zeros(3)
        local[int(np.argmax(dims))] = 1.0
        axis = geo.quat_rotate(quat[body], local)
        axis[2] = 0.0
        axis /= np.linalg.norm(axis)
        if np.dot(axis, CAMERA_SIDE) < 0:  # out towards the viewer
            axis = -axis
        start = pos[body].copy()
        n = max(2, round(fps * seconds))
        for i in range(1, n + 1):
            pos[body] = start + axis * float(dims.max()) * 1.1 * geo.smoothstep(i / n)
            sink(pos.copy(), quat.copy())

    def _fall(self, on_frame: FrameSink, fps: float, seconds: float = FALL_SECONDS) -> int:
        """Keep simulating after a collapse so the page shows the whole fall.

        ``PhysicsTower.extract`` stops at the first sign of collapse (right for a
        verdict, too early for a picture).
        """
        return int(self._sim.fall(seconds, on_frame=on_frame, fps=fps) or 0)

    def close(self) -> None:
        self._sim.close()
