"""One browser tab's 3D scene: wooden blocks, a table, lights and the camera.

The scene is pose-driven: whoever moves the blocks (pybullet or the rules view)
hands it ``(positions, wxyz)`` arrays and it sends only the blocks whose pose
changed, batched with ``client.atomic()`` so a frame lands in one piece. Blocks
at rest cost nothing. Colours work the same way (the Q-value overlay repaints
only blocks whose colour changes).
"""

from __future__ import annotations

import threading
from typing import Callable

import numpy as np
import trimesh

from jenga_viz.app import geometry as geo
from jenga_viz.resources import shipped_dir

#: Light wood tones (RGB), one picked per block so the tower looks like real wood.
WOOD_TONES = np.array([
    (222, 184, 135), (210, 170, 120), (230, 196, 150), (201, 160, 110),
    (215, 178, 128), (226, 190, 142), (196, 154, 104), (219, 181, 131),
], dtype=np.uint8)
GREY = (128, 128, 128)
STATIC_DIR = shipped_dir("static")
# A block counts as at rest, and is not sent, until it has moved 0.25 mm or turned
# ~0.17 degrees from the pose last *sent* (under half a pixel in the default view). The
# simulated tower shivers by ~0.1 mm a frame while it settles (about 3 mm/s, which the
# physics itself calls rest); a slow drift is still sent once it adds up.
_POS_EPS = 2.5e-4
_QUAT_EPS = 1.5e-3
#: The browser's camera this far (metres) from where the page sent it means the user moved it.
_CAMERA_MOVED_M = 0.02
#: The push fingertip as drawn: across, along, height (physics.PUSHER_SIZE; a test keeps them equal), steel.
PUSHER_EXTENTS = (0.012, 0.010, 0.008)
PUSHER_COLOUR = (150, 156, 166)


def _convex_face(points: list[np.ndarray]) -> list[list[np.ndarray]]:
    """Fan-triangulate a planar convex polygon, wound counter-clockwise seen from outside.

    Valid because the solid is convex and centred on the origin: the outward
    normal points the same way as the face's centre.
    """
    centre = np.mean(points, axis=0)
    normal = centre / np.linalg.norm(centre)
    u = points[0] - centre
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    ordered = sorted(points, key=lambda p: np.arctan2(np.dot(p - centre, v), np.dot(p - centre, u)))
    return [[ordered[0], ordered[i], ordered[i + 1]] for i in range(1, len(ordered) - 1)]


def block_mesh(dims: np.ndarray, bevel: float = 0.0012) -> trimesh.Trimesh:
    """A box of ``dims`` (x, y, z metres) with every edge chamfered by ``bevel``.

    Built face by face (6 faces, 12 bevel strips, 8 corner triangles) so no convex
    hull library is needed.
    """
    h = np.asarray(dims, dtype=float) / 2
    b = min(bevel, *(h / 3))

    def vert(corner: tuple[int, int, int], axis: int) -> np.ndarray:
        # The vertex of this corner lying on the face normal to ``axis``.
        return np.array([corner[k] * (h[k] if k == axis else h[k] - b) for k in range(3)])

    signs = (-1, 1)
    faces: list[list[np.ndarray]] = []
    for axis in range(3):
        for s in signs:
            quad = [vert(c, axis) for c in _corners() if c[axis] == s]
            faces += _convex_face(quad)
    for axis in range(3):  # bevel strips along ``axis``
        a, c2 = [k for k in range(3) if k != axis]
        for sa in signs:
            for sb in signs:
                quad = []
                for s in signs:
                    corner = [0, 0, 0]
                    corner[axis], corner[a], corner[c2] = s, sa, sb
                    quad += [vert(tuple(corner), a), vert(tuple(corner), c2)]
                faces += _convex_face(quad)
    for c in _corners():
        faces += _convex_face([vert(c, k) for k in range(3)])
    tris = np.array(faces)
    mesh = trimesh.Trimesh(vertices=tris.reshape(-1, 3), faces=np.arange(len(tris) * 3).reshape(-1, 3))
    mesh.merge_vertices()
    return mesh


def _corners() -> list[tuple[int, int, int]]:
    return [(sx, sy, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]


def wood_tone(index: int, seed: int = 7) -> tuple[int, int, int]:
    """A stable wood tone for block ``index`` (same block, same colour, every game)."""
    rng = np.random.default_rng(seed * 1000 + index)
    base = WOOD_TONES[rng.integers(len(WOOD_TONES))].astype(int)
    jitter = rng.integers(-8, 9)
    return tuple(int(v) for v in np.clip(base + jitter, 0, 255))


class TowerScene:
    """The blocks of one game in one client's scene.

    ``on_block_click(body_index)`` is called (on viser's thread pool) when the user
    clicks a block; viser outlines the block under the pointer because it is clickable.
    """

    def __init__(self, client, on_block_click: Callable[[int], None]) -> None:
        self._client = client
        self._scene = client.scene
        self._on_block_click = on_block_click
        self._lock = threading.Lock()   # a frame and a repaint never interleave
        self._handles: list = []
        self._dims = np.zeros((0, 3))
        self._sent_pos = np.zeros((0, 3))
        self._sent_quat = np.zeros((0, 4))
        self._sent_colour: list[tuple[int, int, int]] = []
        self.messages_sent = 0          # pose/colour updates sent (for the benchmark and tests)
        self._pusher = None
        self._labels: list = []         # label handles, reused (the Q overlay's 1, 2, 3)
        #: What each label shows now: (body it sits on, its text), for the shown ones.
        self.labels_shown: list[tuple[int, str]] = []
        self._framed_levels = 0
        #: The user turned or zoomed the camera since New game: the tower no longer reframes it.
        self.user_moved_camera = False
        self._add_environment()
        client.camera.on_update(self._camera_reported)

    # static parts ---------------------------------------------------------------
    def _add_environment(self) -> None:
        s = self._scene
        # Plain lights, no HDR environment map: it costs seconds of start-up in software WebGL.
        s.configure_environment_map(None)
        s.configure_default_lights(enabled=False)
        s.add_light_hemisphere("/lights/sky", sky_color=(255, 250, 240), ground_color=(120, 90, 60), intensity=1.6)
        s.add_light_ambient("/lights/ambient", intensity=0.35)
        s.add_light_directional("/lights/sun", intensity=2.2, cast_shadow=False,
                                wxyz=geo.quat_mul(geo.quat_from_axis_angle([0, 0, 1], 0.6),
                                                  geo.quat_from_axis_angle([1, 0, 0], 0.5)),
                                position=(0.4, -0.6, 1.2))
        table = trimesh.creation.box(extents=(0.9, 0.6, 0.03))
        texture = STATIC_DIR / "table_wood.png"
        if texture.exists():
            from PIL import Image

            uv = np.c_[(table.vertices[:, 0] + 0.45) / 0.9, (table.vertices[:, 1] + 0.3) / 0.6]
            # Matte, non-metallic wood (trimesh's default material reads as metal, dark without an HDR map).
            material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.open(texture),
                                                           metallicFactor=0.0, roughnessFactor=0.85)
            table.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
            s.add_mesh_trimesh("/table", table, position=(0.0, 0.0, -0.015), cast_shadow=False)
        else:
            s.add_mesh_simple("/table", table.vertices, table.faces, color=(120, 78, 45),
                              position=(0.0, 0.0, -0.015), cast_shadow=False)

    def frame_camera(self, levels: int) -> None:
        """Point this client's camera at the whole tower (New game: the user's own view is forgotten)."""
        self.user_moved_camera = False
        self._aim(levels)

    def follow_tower(self, levels: int) -> bool:
        """Reframe for a tower of ``levels`` when it outgrew the view, unless the user moved the camera.

        Returns whether the camera was moved. The user's camera is theirs until New game.
        """
        if self.user_moved_camera or levels <= self._framed_levels:
            return False
        self._aim(levels)
        return True

    def _aim(self, levels: int) -> None:
        height = max(levels, 3) * geo.BLOCK_HEIGHT
        look = np.array([0.0, 0.0, height * 0.5])
        dist = 0.08 + 1.0 * height
        direction = np.array([0.55, -0.78, 0.30])
        direction /= np.linalg.norm(direction)
        #: Where the camera was sent (the browser reports its camera back asynchronously).
        self.camera_target = (look + dist * direction, look)
        self._framed_levels = levels
        cam = self._client.camera
        cam.up_direction = (0.0, 0.0, 1.0)
        cam.position = self.camera_target[0]  # position first: setting it drags look_at along
        cam.look_at = look

    def _camera_reported(self, camera) -> None:
        """The browser says where its camera is: far from where we sent it means the user moved it."""
        target = getattr(self, "camera_target", None)
        if target is None:
            return
        off = max(float(np.linalg.norm(np.asarray(camera.position) - target[0])),
                  float(np.linalg.norm(np.asarray(camera.look_at) - target[1])))
        if off > _CAMERA_MOVED_M:
            self.user_moved_camera = True

    # the pusher -------------------------------------------------------------------
    def show_pusher(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        """Draw the push fingertip at ``position`` (metres) turned by ``wxyz``."""
        with self._lock:
            if self._pusher is None:
                box = trimesh.creation.box(extents=PUSHER_EXTENTS)
                self._pusher = self._scene.add_mesh_simple("/pusher", box.vertices, box.faces, color=PUSHER_COLOUR,
                                                           position=tuple(position), wxyz=tuple(wxyz))
            else:
                self._pusher.position = tuple(float(v) for v in position)
                self._pusher.wxyz = tuple(float(v) for v in wxyz)
                self._pusher.visible = True
            self._client.flush()

    def hide_pusher(self) -> None:
        with self._lock:
            if self._pusher is not None:
                self._pusher.visible = False

    # blocks ---------------------------------------------------------------------
    def build(self, dims: np.ndarray, positions: np.ndarray, wxyz: np.ndarray) -> None:
        """(Re)create the block meshes when the set or size of blocks changed; else just pose them."""
        dims = np.asarray(dims, dtype=float)
        with self._lock:
            same = dims.shape == self._dims.shape and np.allclose(dims, self._dims, atol=1e-6)
            if not same:
                for h in self._handles:
                    h.remove()
                self._handles = []
                with self._client.atomic():
                    for i, d in enumerate(dims):
                        mesh = block_mesh(d)
                        h = self._scene.add_mesh_simple(
                            f"/tower/block_{i}", mesh.vertices, mesh.faces, color=wood_tone(i),
                            flat_shading=True, position=tuple(positions[i]), wxyz=tuple(wxyz[i]))
                        h.on_click(lambda _event, i=i: self._on_block_click(i))
                        self._handles.append(h)
                self._dims = dims.copy()
                self._sent_pos = np.asarray(positions, dtype=float).copy()
                self._sent_quat = np.asarray(wxyz, dtype=float).copy()
                self._sent_colour = [wood_tone(i) for i in range(len(dims))]
                return
        self.set_poses(positions, wxyz)

    @property
    def block_count(self) -> int:
        return len(self._handles)

    def set_poses(self, positions: np.ndarray, wxyz: np.ndarray) -> int:
        """Send the poses of blocks that moved; returns how many were sent."""
        positions = np.asarray(positions, dtype=float)
        wxyz = np.asarray(wxyz, dtype=float)
        with self._lock:
            moved_p = np.abs(positions - self._sent_pos).max(axis=1) > _POS_EPS
            # q and -q are the same rotation.
            dq = np.minimum(np.abs(wxyz - self._sent_quat).max(axis=1), np.abs(wxyz + self._sent_quat).max(axis=1))
            moved_q = dq > _QUAT_EPS
            changed = np.flatnonzero(moved_p | moved_q)
            if len(changed) == 0:
                return 0
            with self._client.atomic():
                for i in changed:
                    h = self._handles[i]
                    if moved_p[i]:
                        h.position = tuple(positions[i])
                        self._sent_pos[i] = positions[i]
                    if moved_q[i]:
                        h.wxyz = tuple(wxyz[i])
                        self._sent_quat[i] = wxyz[i]
            self._client.flush()
            self.messages_sent += len(changed)
            return len(changed)

    def set_colours(self, colours: list[tuple[int, int, int] | None]) -> int:
        """Paint blocks (``None`` = its wood tone); only changed colours are sent."""
        with self._lock:
            n = 0
            with self._client.atomic():
                for i, c in enumerate(colours):
                    c = wood_tone(i) if c is None else tuple(int(v) for v in c)
                    if c != self._sent_colour[i]:
                        self._handles[i].color = c
                        self._sent_colour[i] = c
                        n += 1
            return n

    def show_labels(self, labels: list[tuple[int, str]]) -> None:
        """A text label on each of these bodies ((body index, text), e.g. the Q overlay's 1, 2, 3),
        at its centre and drawn over the tower; the labels not given are hidden."""
        with self._lock:
            with self._client.atomic():
                for k, (body, text) in enumerate(labels):
                    at = tuple(float(v) for v in self._sent_pos[body])
                    if k < len(self._labels):
                        h = self._labels[k]
                        h.text, h.position, h.visible = text, at, True
                    else:
                        self._labels.append(self._scene.add_label(f"/labels/{k}", text, position=at,
                                                                  anchor="center-center", font_screen_scale=1.4))
                for h in self._labels[len(labels):]:
                    h.visible = False
            self.labels_shown = list(labels)
            self._client.flush()

    def hide_labels(self) -> None:
        self.show_labels([])

    def label_position(self, k: int) -> np.ndarray:
        """Where label ``k`` sits (world metres)."""
        return np.asarray(self._labels[k].position, dtype=float)

    def colour_of(self, index: int) -> tuple[int, int, int]:
        """The colour block ``index`` currently shows."""
        return self._sent_colour[index]

    def remove(self) -> None:
        with self._lock:
            for h in self._handles:
                h.remove()
            self._handles = []
            if self._pusher is not None:
                self._pusher.remove()
                self._pusher = None
            for h in self._labels:
                h.remove()
            self._labels, self.labels_shown = [], []
