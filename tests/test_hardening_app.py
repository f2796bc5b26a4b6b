"""Hardening: the web app against malformed websocket traffic and out-of-range GUI values.

A real ``jenga-viz serve`` runs in a subprocess (so its stderr shows every exception it
printed); tabs are ``Probe`` clients speaking viser's own protocol (msgpack over a
websocket). One connection sends garbage - bytes that are not msgpack, messages of no
known type, fields of the wrong type, text frames, a 40 MB frame - and values no
control offers (a level count of 1000, NaN, a path where a choice belongs). What a
user would see go wrong: the server dies or stops answering, another tab's game
changes or stalls, a refused value still changed the game, or the server listens on
every interface by default.
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import socket
import time
from pathlib import Path

import msgspec
import pytest

from jenga_viz.app.probe import Probe  # noqa: E402
from jenga_viz.benchmarks.load import ServerProcess  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def server():
    s = ServerProcess(["--physics", "rules", "--levels", "5"], host=None)  # the default bind is under test
    yield s
    s.stop()


def _our_tracebacks(server: Server) -> list[str]:
    """Tracebacks with a frame in our code. A frame line reads ``File ".../jenga_viz/..."``; a
    warning printed after viser's own traceback (a camera message queued for a tab that just
    closed) names our file too, but is not an exception from our code."""
    return [block for block in server.stderr().split("Traceback (most recent call last):")[1:]
            if re.search(r'File "[^"]*jenga_viz/', block)]


@pytest.fixture(autouse=True)
def no_exception_from_jenga_viz_code_reaches_the_server_log(request):
    """After every test on the shared server, whatever the order they run in: whatever viser
    printed about protocol garbage, none of our callbacks raised. (This was one test that had
    to run after the others, or it checked an empty log.)"""
    server = request.getfixturevalue("server") if "server" in request.fixturenames else None
    seen = len(_our_tracebacks(server)) if server is not None else 0
    yield
    if server is not None:
        ours = _our_tracebacks(server)[seen:]  # the ones printed during this test
        assert not ours, ours[0][-3000:]


def tab(server: Server) -> Probe:
    p = Probe("127.0.0.1", server.port)
    p.wait_until(lambda: "Blocks:" in p.status(), 30)
    p.set_value("GuiSliderMessage", "Speed", 4.0)  # short animations
    return p


def moves(p: Probe) -> int:
    m = re.search(r"Moves: (\d+)", p.status())
    assert m, p.status()
    return int(m.group(1))


def refused_busy(r) -> bool:
    return r.message["type"] == "NotificationShowMessage" and r.message["props"]["title"] == "Please wait"


def press_until(p: Probe, label: str, done, timeout: float = 30.0) -> None:
    """Press ``label`` until ``done()`` holds.

    The page is told a move's outcome a moment before the move lets go of the tab, and a
    press in that moment is refused with "Please wait" (the server is another process: the
    test sees only what the page is told). Each press waits for its answer - ``done()``, or
    that refusal - and a refused one is pressed again."""
    deadline = time.monotonic() + timeout
    while not done():
        mark = p.mark()
        p.press(label)
        p.wait_for(lambda r: done() or refused_busy(r), max(deadline - time.monotonic(), 0.1), mark)


def play_one_legal(p: Probe) -> None:
    """One move through the page: "Agent move" (always a legal move); a finished game is restarted first."""
    st = p.status()
    if any(w in st for w in ("fell", "No legal move", "No safe move", "toppled")):
        p.set_value("GuiSliderMessage", "Levels", 5)
        press_until(p, "New game", lambda: "Moves: 0" in p.status(), 20)
    n = moves(p)
    press_until(p, "Agent move", lambda: moves(p) > n)


def raw_frames() -> list[bytes | str]:
    enc = msgspec.msgpack.encode
    return [
        b"", b"\x00", b"\xff\xff\xff\xff", os.urandom(64), "a text frame, not bytes",
        enc(123), enc([1, 2, 3]), enc({}), enc({"no_type": 1}),
        enc({"type": "NoSuchMessage"}), enc({"type": 42}),
        enc({"type": "GuiUpdateMessage"}),
        enc({"type": "GuiUpdateMessage", "uuid": 5, "updates": "x"}),
        enc({"type": "GuiUpdateMessage", "uuid": "no-such-uuid", "updates": {"value": 1}}),
        enc({"type": "SceneNodeClickMessage", "name": None}),
        enc({"type": "SceneNodeClickMessage", "name": "/tower/block_99999", "instance_index": None,
             "ray_origin": [0, 0, 0], "ray_direction": [0, 0, 1], "screen_pos": [0.5, 0.5], "modifier": None}),
        enc({"type": "SceneNodeClickMessage", "name": "/tower/block_-1", "instance_index": None,
             "ray_origin": [0, 0, 0], "ray_direction": [0, 0, 1], "screen_pos": [0.5, 0.5], "modifier": None}),
        enc({"type": "ViewerCameraMessage", "wxyz": "bad"}),
        enc({"type": "FileTransferStartUpload", "source_component_uuid": "x", "transfer_uuid": "t",
             "filename": "../../../../tmp/pwned", "mime_type": "text/plain", "part_count": 1, "size_bytes": 4}),
        enc({"type": "FileTransferPart", "source_component_uuid": "x", "transfer_uuid": "t",
             "filename": "../../../../tmp/pwned", "mime_type": "text/plain", "part_index": 0, "content": b"pwn!"}),
    ]


async def _send_raw(port: int, frames: list) -> list[str]:
    """Each frame on its own fresh connection (viser drops a connection whose message it cannot decode)."""
    import viser
    import websockets

    outcomes = []
    for frame in frames:
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                                          max_size=None, open_timeout=20) as ws:
                await ws.send(frame)
                try:
                    await asyncio.wait_for(ws.recv(), 2)
                    outcomes.append("open")
                except asyncio.TimeoutError:
                    outcomes.append("open")
                except websockets.ConnectionClosed:
                    outcomes.append("closed")
        except (OSError, websockets.InvalidHandshake) as exc:
            outcomes.append(f"refused: {exc}")
    return outcomes


def test_malformed_frames_do_not_crash_the_server_or_disturb_another_tab(server: Server) -> None:
    a = tab(server)
    try:
        play_one_legal(a)
        status = a.status()
        outcomes = asyncio.run(_send_raw(server.port, raw_frames()))
        assert not any(o.startswith("refused") for o in outcomes), outcomes  # it kept accepting connections
        assert server.alive()
        assert a.status() == status  # tab A's game did not change
        play_one_legal(a)            # and it still plays
        assert not Path("/tmp/pwned").exists()
    finally:
        a.close()
    b = tab(server)  # a new tab still gets a fresh game
    try:
        assert moves(b) == 0
    finally:
        b.close()


def test_an_oversized_frame_is_dropped_and_the_server_stays_up(server: Server) -> None:
    a = tab(server)
    try:
        big = msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": "x", "updates": {"value": "1" * (40 << 20)}})
        asyncio.run(_send_raw(server.port, [big]))
        assert server.alive()
        play_one_legal(a)
    finally:
        a.close()


def _values(p: Probe) -> dict[str, tuple[str, list]]:
    """Out-of-range values for every input control the tab shows: label -> (message type, values)."""
    nasty = [None, "", "../../etc/passwd", "/etc/passwd", [], {}, True, -1, 10**18, float("nan"), float("inf"), -1e308]
    return {
        # (viser truncates a float to the slider's int before the app sees it: 2.5 arrives as 2.)
        "Levels": ("GuiSliderMessage", [1000, -5, 0, 2, 19, 2.5, float("nan"), "abc", "18; rm -rf /"] + nasty),
        "Speed": ("GuiSliderMessage", [0, -4, 1e9, float("nan"), float("inf"), "fast"] + nasty),
        "Mode": ("GuiDropdownMessage", ["Evil", "solo", "Watch\x00", "__import__('os')"] + nasty),
        "Opponent": ("GuiDropdownMessage", ["superhuman", "dqn"] + nasty),
        "Physics": ("GuiDropdownMessage", ["bullet", "/dev/zero"] + nasty),
        "Extraction": ("GuiDropdownMessage", ["explode"] + nasty),
        "Q-values": ("GuiCheckboxMessage", ["yes", 2] + nasty),
        "Layout": ("GuiTextMessage", ["1" * 100_000, "111 " * 5000, "/etc/passwd", "111\n000\n111", "\x00" * 100,
                                      "111 111 112"] + nasty),
    }


def test_out_of_range_gui_values_change_nothing_and_the_tab_keeps_working(server: Server) -> None:
    a, b = tab(server), tab(server)
    try:
        play_one_legal(b)
        b_status = b.status()
        before = a.status()
        for label, (kind, values) in _values(a).items():
            for v in values:
                try:
                    a.set_value(kind, label, v)
                except KeyError:
                    pytest.fail(f"the page has no {kind} labelled {label!r}")
            # After each control's barrage, press the buttons that read it.
            a.press("New game")
            a.press("Import")
        # The answer to a last Import: the server has worked through the presses before it.
        # (The Layout box holds the last junk value, so it is refused, or "Please wait".)
        mark = a.mark()
        a.press("Import")
        a.wait_for(lambda r: r.message["type"] == "NotificationShowMessage"
                   and r.message["props"]["title"] in ("Layout not imported", "Please wait"), 20, mark)
        assert server.alive()
        # Nothing typed above is a valid position or level count the game should have started...
        status = a.status()
        assert "Moves: 0" in status and "Blocks: 15" in status, status
        assert before.split("\n")[0] == status.split("\n")[0], (before, status)
        # ...and the tab still plays once sane values are back.
        a.set_value("GuiDropdownMessage", "Mode", "Solo")
        a.set_value("GuiSliderMessage", "Speed", 4.0)
        play_one_legal(a)
        # The other tab saw none of it.
        assert b.status() == b_status
        play_one_legal(b)
    finally:
        a.close()
        b.close()


def test_buttons_pressed_with_odd_payloads_and_clicks_on_forbidden_blocks(server: Server) -> None:
    a = tab(server)
    try:
        top = a.block_names()[-1]  # the top level's blocks are forbidden

        def answered(mark: int, titles: tuple[str, ...]) -> int:
            return sum(r.message["type"] == "NotificationShowMessage" and r.message["props"]["title"] in titles
                       for r in a.received[mark:])

        # On a quiet tab each forbidden click is refused (why not, or "Please wait" while the
        # click before it is being handled), and nothing is played.
        answers = ("You can't take that block", "Please wait")
        n, mark = moves(a), a.mark()
        for _ in range(5):
            a.click_node(top)
        a.wait_until(lambda: answered(mark, answers) >= 5, 30)
        assert answered(mark, answers[:1]) >= 1 and moves(a) == n
        # Odd payloads on a button, then forbidden clicks while whatever they started plays:
        # each click is answered (why not, or "Please wait"), and the server stays up.
        uuid = a.find("GuiButtonMessage", "Agent move")
        for updates in ({"value": "x"}, {"value": None}, {"label": "pwned"}, {"no_such_prop": 1}, {}):
            a.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": updates})
        mark = a.mark()
        for _ in range(5):
            a.click_node(top)
        a.wait_until(lambda: answered(mark, answers) >= 5, 30)
        assert server.alive()
        play_one_legal(a)
    finally:
        a.close()


def _settled_stderr(server: Server, still: float = 1.0, timeout: float = 30.0) -> str:
    """The server's stderr once it has stopped growing for ``still`` seconds (its log of what
    was just sent is written by its own threads, later on a loaded machine)."""
    text, since = server.stderr(), time.monotonic()
    deadline = since + timeout
    while time.monotonic() - since < still and time.monotonic() < deadline:
        time.sleep(0.1)
        now = server.stderr()
        if now != text:
            text, since = now, time.monotonic()
    return text


def test_malformed_traffic_is_logged_in_short_rate_limited_lines(server: Server) -> None:
    """Each malformed message used to print ~15 lines of viser's and websockets' stack: a page
    looping on garbage could fill the log. Now the first of each kind of error keeps its
    stack (a real bug stays visible), later ones are one line each, at most 5 a minute."""
    asyncio.run(_send_raw(server.port, raw_frames()))  # every kind of error seen at least once
    before = _settled_stderr(server)
    outcomes = asyncio.run(_send_raw(server.port, raw_frames() * 3))  # 60 more malformed messages
    assert not any(o.startswith("refused") for o in outcomes)
    new = _settled_stderr(server)[len(before):]
    assert "Traceback" not in new, new[:3000]
    assert len(new.splitlines()) <= 12, new  # at most 5 a minute (plus a viser warning or two)
    assert "Traceback" in before  # the first of each kind did keep its stack
    dropped = [ln for ln in server.stderr().splitlines() if "dropped a malformed message from a client" in ln]
    assert dropped, "the repeated malformed messages left no trace at all"


# --- exposure -----------------------------------------------------------------------

def _listening_addresses(pid: int, port: int) -> set[str]:
    """Local addresses of TCP sockets in LISTEN state on ``port`` (from /proc, IPv4 and IPv6)."""
    found = set()
    for table in ("tcp", "tcp6"):
        path = Path(f"/proc/{pid}/net/{table}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            local, state = fields[1], fields[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                if table == "tcp":
                    found.add(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]))
                else:
                    raw = bytes.fromhex(addr)
                    found.add(socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))))
    return found


def test_the_server_listens_on_loopback_only_by_default(server: Server) -> None:
    addrs = _listening_addresses(server.proc.pid, server.port)
    assert addrs, "found no listening socket"
    assert addrs <= {"127.0.0.1", "::1"}, addrs


def test_no_control_on_the_page_takes_a_file(server: Server) -> None:
    """The page's controls: no upload button, and the one text box is layout notation, not a path."""
    a = tab(server)
    try:
        kinds = {g["type"] for g in a.gui.values()}
        assert not kinds & {"GuiUploadButtonMessage"}, kinds
        texts = [g["props"].get("label") for g in a.gui.values() if g["type"] in ("GuiTextMessage",
                                                                                   "GuiMultiSliderMessage")]
        assert texts == ["Layout"], texts
        a.set_value("GuiTextMessage", "Layout", str(REPO / "pyproject.toml"))
        mark = a.mark()
        a.press("Import")
        _, r = a.wait_for(lambda r: r.message["type"] == "NotificationShowMessage", 10, mark)
        assert "not imported" in r.message["props"]["title"].lower()
        assert "[project]" not in str(r.message)  # the file's contents were not read back
    finally:
        a.close()


def _running(pids: list[int]) -> list[int]:
    """The pids still alive and not zombies."""
    alive = []
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            alive.append(pid)
    return alive


@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_a_stopped_server_leaves_no_physics_process_behind(how: str) -> None:
    """Each pybullet game is a child process (a forkserver's child): however the server
    ends, none of them may keep running and eat the machine."""
    import signal

    from jenga_viz.benchmarks.procfs import descendants

    s = ServerProcess(["--physics", "pybullet", "--levels", "4"])
    try:
        p = tab(s)
        p.press("Agent move")
        p.wait_until(lambda: moves(p) == 1, 30)
        below = descendants(s.pid)
        # the physics game, the forkserver it was forked from, multiprocessing's resource tracker
        assert len(below) >= 2, below
        s.proc.send_signal(getattr(signal, how))
        s.proc.wait(20)
        deadline = time.monotonic() + 15
        while _running(below) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert _running(below) == []
        p.close()
    finally:
        s.stop()
