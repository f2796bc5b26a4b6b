"""A minimal client of viser's websocket protocol, standing in for a browser tab.

It speaks what viser's own page speaks (viser 1.1: msgpack messages in, zstd-framed
msgpack windows out), so the benchmark and tests can click blocks, press buttons
and time what comes back exactly as a page would receive it, without a browser.
It keeps the GUI state it is sent (markdown content, button labels) so callers can
read the status panel.
"""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import msgspec
import zstandard


@dataclass
class Received:
    at: float          #: perf_counter when the window carrying it arrived
    message: dict


class Probe:
    """Connect to ``ws://host:port`` and behave like one tab. Use as a context manager."""

    def __init__(self, host: str, port: int, timeout: float = 20.0) -> None:
        import viser

        self.url = f"ws://{host}:{port}"
        self._subprotocol = f"viser-v{viser.__version__}"
        self._lock = threading.Condition()
        self.received: list[Received] = []
        self.gui: dict[str, dict] = {}       # uuid -> {"type":..., "props": {...}}
        self.owner: str | None = None        # this client's scene-scope id
        self._loop = asyncio.new_event_loop()
        self._ws = None
        self._task: asyncio.Task | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="viser-probe")
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"could not connect to {self.url}")
        if self._error is not None:
            raise self._error

    # plumbing ---------------------------------------------------------------------
    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        except asyncio.CancelledError:
            pass
        except BaseException as exc:  # surfaced to the caller via _error
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        import websockets

        self._task = asyncio.current_task()
        async with websockets.connect(self.url, subprotocols=[self._subprotocol], max_size=None,
                                      close_timeout=0.2) as ws:
            self._ws = ws
            await self._send({
                "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.3, -0.4, 0.3],
                "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
                "look_at": [0.0, 0.0, 0.1], "up_direction": [0.0, 0.0, 1.0]})
            self._ready.set()
            dctx = zstandard.ZstdDecompressor()
            async for raw in ws:
                now = time.perf_counter()
                raw = memoryview(raw)
                size = int.from_bytes(raw[0:8], "little")
                csize = int.from_bytes(raw[8:16], "little")
                inner = msgspec.msgpack.decode(dctx.decompress(bytes(raw[16:16 + csize]), max_output_size=size))
                with self._lock:
                    for m in inner["messages"]:
                        self._absorb(m)
                        self.received.append(Received(now, m))
                    self._lock.notify_all()

    def _absorb(self, m: dict) -> None:
        t = m.get("type", "")
        if t.startswith("Gui") and "uuid" in m and "props" in m:
            self.gui[m["uuid"]] = {"type": t, "props": dict(m["props"])}
        elif t == "GuiUpdateMessage" and m["uuid"] in self.gui:
            self.gui[m["uuid"]]["props"].update(m["updates"])
        elif t == "MeshMessage" and str(m.get("name", "")).startswith("/tower/") and m.get("owner"):
            self.owner = m["owner"]

    async def _send(self, message: dict) -> None:
        await self._ws.send(msgspec.msgpack.encode(message))

    def send(self, message: dict) -> None:
        asyncio.run_coroutine_threadsafe(self._send(message), self._loop).result(10)

    def close(self) -> None:
        """Drop the connection (the server sees the tab go away)."""
        if self._thread.is_alive() and self._task is not None:
            self._loop.call_soon_threadsafe(self._task.cancel)
        self._thread.join(10)

    def __enter__(self) -> "Probe":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # waiting ----------------------------------------------------------------------
    def wait_for(self, predicate: Callable[[Received], bool], timeout: float = 10.0,
                 since: int = 0) -> tuple[int, Received]:
        """The first received message (index >= ``since``) matching ``predicate``."""
        deadline = time.perf_counter() + timeout
        with self._lock:
            i = since
            while True:
                while i < len(self.received):
                    if predicate(self.received[i]):
                        return i, self.received[i]
                    i += 1
                left = deadline - time.perf_counter()
                if left <= 0:
                    raise TimeoutError("no matching message arrived")
                self._lock.wait(left)

    def wait_until(self, condition: Callable[[], bool], timeout: float = 10.0) -> None:
        """Wait until ``condition()`` holds; re-checked on every message and every 50 ms
        (so conditions on server-side state work too)."""
        deadline = time.perf_counter() + timeout
        with self._lock:
            while not condition():
                left = deadline - time.perf_counter()
                if left <= 0:
                    raise TimeoutError("condition not met")
                self._lock.wait(min(left, 0.05))

    def mark(self) -> int:
        with self._lock:
            return len(self.received)

    # reading the page ---------------------------------------------------------------
    def find(self, type_name: str, label: str | None = None) -> str:
        """uuid of the GUI element of ``type_name`` (e.g. ``GuiButtonMessage``) with ``label``."""
        with self._lock:
            for uuid, g in self.gui.items():
                if g["type"] == type_name and (label is None or g["props"].get("label") == label):
                    return uuid
        raise KeyError(f"no {type_name} labelled {label!r}")

    def markdown(self) -> list[str]:
        with self._lock:
            return [g["props"].get("_markdown", "") for g in self.gui.values()
                    if g["type"] == "GuiMarkdownMessage" and g["props"].get("visible", True)]

    def status(self) -> str:
        """The status panel's text (the markdown holding ``Moves:``)."""
        return next((t for t in self.markdown() if "Moves:" in t), "")

    def block_names(self) -> list[str]:
        with self._lock:
            return sorted({r.message["name"] for r in self.received if r.message.get("type") == "MeshMessage"
                           and str(r.message.get("name", "")).startswith("/tower/block_")},
                          key=lambda n: int(n.rsplit("_", 1)[1]))

    # acting -----------------------------------------------------------------------
    def click_node(self, name: str) -> None:
        self.send({"type": "SceneNodeClickMessage", "name": name, "instance_index": None,
                   "ray_origin": [0.0, 0.0, 0.0], "ray_direction": [0.0, 0.0, 1.0], "screen_pos": [0.5, 0.5],
                   "modifier": None, "owner": self.owner or ""})

    def press(self, label: str) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": self.find("GuiButtonMessage", label),
                   "updates": {"value": True}})

    def set_value(self, type_name: str, label: str, value: Any) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": self.find(type_name, label), "updates": {"value": value}})
