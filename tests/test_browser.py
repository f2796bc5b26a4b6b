"""Real-browser tests: Debian's chromium, driven by Playwright, against ``jenga-viz serve``.

They open the page, wait for the tower, click a block on the WebGL canvas, press
"Agent move", toggle Q-values (its colours and the 1, 2, 3 drawn on the agent's top three),
Inspect a block, stop the agent's turn with New game and Watch with Mode, check that two
tabs keep separate games and that a reloaded tab gets a working one, and take screenshots
(saved as ``docs/screenshot.png``, the README's, and ``docs/q-overlay.png`` with
``JENGA_VIZ_UPDATE_SCREENSHOT=1``: ``make screenshot``).
Skipped, with the reason, where chromium or Playwright is missing.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from loadproof import TRAIN_AT_NORMAL_PRIORITY, latency_limit, wait_for_work

pytestmark = [pytest.mark.browser, pytest.mark.timeout(240)]

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ROOT = Path(__file__).resolve().parents[1]

if not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
    pytest.skip("Debian chromium is not installed at /usr/bin/chromium (make test installs it as root)",
                allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")


def served(**config):
    """A started app on a free port for a module's tests, stopped after them."""
    from jenga_viz.app.server import start_on_free_port

    a = start_on_free_port(**config)
    try:
        yield a
    finally:
        a.stop()


@pytest.fixture(scope="module")
def app():
    yield from served(levels=18, physics="pybullet")


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        yield b
        b.close()


def wait_for(condition, timeout: float, what: str) -> None:
    """Poll ``condition`` (server-side state) every 20 ms until it holds."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.02)


def drawn(page) -> None:
    """Wait until the page has drawn two more frames: the picture shows the scene and camera
    as they were when this was called."""
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r())))")


def idle(session, timeout: float = 30.0) -> None:
    """Wait until the tab's last action has let go of it: the status is sent from inside a
    move, so the page can read "Moves: 1" while the move still holds the tab, and a click
    in that moment is refused ("Please wait")."""
    wait_for(lambda: not session.busy.locked(), timeout, "the move to let go of the tab")


def open_tab(browser, app, frames: list[bytes] | None = None):
    """A new tab on the app, waited on until its tower is built; returns (page, session).
    ``frames``: every websocket frame the page receives from the server is appended to it."""
    before = set(app.sessions)
    # A small window: SwiftShader draws every frame on the CPU, and a page waits on its frames
    # (1280 x 800 made the six default tests 68 s alone against 57 s).
    page = browser.new_page(viewport={"width": 960, "height": 600})
    if frames is not None:
        page.on("websocket", lambda ws: ws.on("framereceived", lambda payload: frames.append(
            payload if isinstance(payload, bytes) else payload.encode())))
    page.goto(app.url)
    sync_api.expect(page.get_by_text("Blocks:", exact=False).first).to_be_visible(timeout=60_000)
    wait_for(lambda: set(app.sessions) - before, 30, "the new tab's session")
    session = app.sessions[(set(app.sessions) - before).pop()]
    wait_camera(page, session)
    return page, session


def wait_camera(page, session, timeout: float = 30.0) -> None:
    """Wait until the browser reports the camera the app framed and has drawn with it
    (so projections match the picture)."""
    from jenga_viz.app.geometry import quat_rotate

    position, look = session.scene.camera_target
    want = (look - position) / np.linalg.norm(look - position)

    def framed() -> bool:
        st = session.client.camera._state
        forward = quat_rotate(np.asarray(st.wxyz), np.array([0.0, 0.0, 1.0]))  # OpenCV: +z looks forward
        return st.image_width > 0 and np.allclose(st.position, position, atol=1e-4) and \
            np.allclose(forward, want, atol=1e-3)

    wait_for(framed, timeout, "the browser to report the framed camera")
    drawn(page)


def status_text(page) -> str:
    return page.get_by_text("Blocks:", exact=False).first.inner_text()


def screen_point(session, point: np.ndarray) -> tuple[float, float]:
    """Where a world point appears, as fractions of the canvas (OpenCV camera, as viser reports it)."""
    from jenga_viz.app.geometry import quat_rotate

    st = session.client.camera._state
    w, x, y, z = st.wxyz
    p_cam = quat_rotate(np.array([w, -x, -y, -z]), np.asarray(point) - st.position)
    f = (st.image_height / 2) / np.tan(st.fov / 2)
    u = f * p_cam[0] / p_cam[2] + st.image_width / 2
    v = f * p_cam[1] / p_cam[2] + st.image_height / 2
    return u / st.image_width, v / st.image_height


def click_block(page, session, move: tuple[int, int]) -> None:
    """Click the block at ``move`` where it is drawn on the canvas."""
    from jenga_viz.app.geometry import quat_rotate

    body = session.backend.block_slots().index(move)
    pos, quat = session.backend.poses()
    half = session.backend.block_dimensions()[body] / 2
    # Aim at the centre of the block face that looks most directly at the camera
    # (a block's centre can project onto an edge it shares with a neighbour).
    camera = session.client.camera._state.position
    best, target = np.inf, pos[body]
    for axis in range(3):
        for sign in (-1.0, 1.0):
            local = np.zeros(3)
            local[axis] = sign
            normal = quat_rotate(quat[body], local)
            centre = pos[body] + quat_rotate(quat[body], local * half)
            facing = float(np.dot(normal, (centre - camera) / np.linalg.norm(centre - camera)))
            if facing < best:
                best, target = facing, centre
    fx, fy = screen_point(session, target)
    box = page.locator("canvas").first.bounding_box()
    x, y = box["x"] + fx * box["width"], box["y"] + fy * box["height"]
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.up()


def dismiss_notifications(page) -> None:
    """A clean picture: the notifications dismissed as ``make demo`` does it, then a drawn frame."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        from demo import dismiss_notifications as dismiss
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    dismiss(page)
    drawn(page)


def wait_text(page, text: str, timeout: float = 30.0, exact: bool = False) -> None:
    """Wait until the page shows ``text`` (``exact``: as the whole text of an element)."""
    if exact:
        sync_api.expect(page.get_by_text(text, exact=True).first).to_be_visible(timeout=timeout * 1000)
    else:  # polled every 50 ms: expect() backs off to a second between its looks
        page.wait_for_function("text => document.body.innerText.includes(text)", arg=text, polling=50,
                               timeout=timeout * 1000)


def test_play_a_game_in_the_browser(app, browser, tmp_path):
    page, session = open_tab(browser, app)
    assert "Moves: 0" in status_text(page)
    # A front block of level 1 (odd levels run along x; slot 0 faces the camera).
    click_block(page, session, (1, 0))
    wait_text(page, "Moves: 1")
    assert session.tower.levels[1] == 0b110, "the clicked block was not the one taken"
    idle(session)
    # A forbidden block: the top level. The page says why and nothing changes.
    top = max(k for k, _ in session.backend.block_slots())
    slot = next(s for (k, s) in session.backend.block_slots() if k == top)
    click_block(page, session, (top, slot))
    wait_text(page, "top level", timeout=15)
    assert "Moves: 1" in status_text(page)
    idle(session)

    page.get_by_role("button", name="Agent move").click()
    wait_text(page, "Moves: 2")
    idle(session)

    page.get_by_text("Q-values", exact=True).first.click()
    assert not app.agents.get().is_fallback, "the shipped 18-level agent is in checkpoints/"
    wait_text(page, "Top moves (Q)", timeout=15)
    legal = set(session.tower.legal_moves())
    painted = [(i, session.scene.colour_of(i)) for i, s in enumerate(session.backend.block_slots()) if s in legal]
    from jenga_viz.app.scene import wood_tone

    assert painted and all(c != wood_tone(i) for i, c in painted), "legal blocks were not painted by Q"
    dismiss_notifications(page)
    # docs/screenshot.png is a tracked file: rewritten only when asked (make screenshot).
    shot = ROOT / "docs" / "screenshot.png" if os.environ.get("JENGA_VIZ_UPDATE_SCREENSHOT") == "1" \
        else tmp_path / "screenshot.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000, "the screenshot is (nearly) empty"

    page.get_by_role("button", name="Undo").click()
    wait_text(page, "Moves: 1")
    page.close()


# Slow: tests/test_app.py::test_two_tabs_play_separate_games_and_a_new_tab_gets_a_fresh_one plays the same
# path through the server in the default suite.
@pytest.mark.slow
def test_tabs_are_separate_and_reload_gets_a_working_game(app, browser):
    a, sa = open_tab(browser, app)
    b, sb = open_tab(browser, app)
    assert sa is not sb
    click_block(a, sa, (1, 0))
    wait_text(a, "Moves: 1")
    idle(sa)
    # A barrier: B's hint comes after anything the server sent B before it.
    b.get_by_role("button", name="Hint").click()
    wait_text(b, "Agent's choice", timeout=15)
    assert "Moves: 0" in status_text(b), "tab B saw tab A's move"
    assert sb.tower.levels[1] == 0b111

    before = set(app.sessions)
    a.reload()
    sync_api.expect(a.get_by_text("Blocks:", exact=False).first).to_be_visible(timeout=60_000)
    wait_text(a, "Moves: 0")
    wait_for(lambda: set(app.sessions) - before, 20, "the reloaded tab's session")
    sa2 = app.sessions[(set(app.sessions) - before).pop()]
    wait_camera(a, sa2)
    a.get_by_role("button", name="Agent move").click()
    wait_text(a, "Moves: 1")
    assert "Moves: 0" in status_text(b)
    a.close()
    b.close()


# --- the physical game (issues 11 and 12) ------------------------------------------------

def risk_text(page) -> str:
    return page.get_by_text("Preview:", exact=False).first.inner_text()


# Slow (an 18-level preview of every move): tests/test_app_physics.py::test_risk_paints_every_legal_block_by_its_preview
# plays the same path through the server in the default suite.
@pytest.mark.slow
def test_risk_paints_the_blocks_and_says_how_many_moves_topple(app, browser):
    page, session = open_tab(browser, app)
    page.get_by_text("Risk", exact=True).first.click()
    legal = session.tower.legal_moves()
    # A fresh tower: every pull stands (the line says so once every move has been previewed).
    wait_text(page, f"Preview: 0 of {len(legal)} moves topple", timeout=120, exact=True)
    from jenga_viz.app.overlays import RISK_PENDING
    from jenga_viz.app.scene import wood_tone

    painted = [(i, session.scene.colour_of(i)) for i, s in enumerate(session.backend.block_slots()) if s in legal]
    assert all(c != wood_tone(i) and c != RISK_PENDING for i, c in painted), "legal blocks unpainted"
    assert page.get_by_text("topples the tower", exact=False).first.is_visible()  # the legend
    page.close()


# Slow: tests/test_app_physics.py::test_clicks_during_a_preview_still_play_and_no_stale_preview_is_shown
# plays the same path through the server in the default suite.
@pytest.mark.slow
def test_clicks_during_a_preview_still_play(app, browser):
    page, session = open_tab(browser, app)
    page.get_by_text("Risk", exact=True).first.click()
    wait_text(page, "previewed", timeout=60)  # the preview of every legal move is under way
    given_way = session.backend.previews_given_way
    click_block(page, session, (1, 0))
    wait_text(page, "Moves: 1", timeout=60)
    assert page.get_by_text("Please wait", exact=False).count() == 0
    idle(session)
    # Order, not a stopwatch: the running preview stopped early to let the click's move through.
    assert session.backend.previews_given_way > given_way, "the click waited behind the preview"
    legal = session.tower.legal_moves()
    falls = sum(session.tower.play(m).collapsed for m in legal)
    wait_text(page, f"Preview: {falls} of {len(legal)} moves topple", timeout=120, exact=True)  # the new position
    page.close()


@pytest.fixture(scope="module")
def push_app():
    yield from served(levels=12, physics="pybullet", extract="push")


def test_a_push_draws_the_pusher_and_shows_the_peak_force(push_app, browser):
    import re

    frames: list[bytes] = []
    page, session = open_tab(browser, push_app, frames)
    start = len(frames)
    click_block(page, session, (6, 1))  # loose in this tower (seed 0): pushed all the way out
    wait_text(page, "Moves: 1", timeout=60)
    wait_text(page, "Peak force:", timeout=60)
    assert re.search(r"Peak force: \d+\.\d\d N", page.get_by_text("Peak force:", exact=False).first.inner_text())
    # The browser was sent the pusher as it moved: its mesh, then pose updates naming it
    # (viser sends only the latest pose of a node per message window, so this counts windows).
    assert sum(f.count(b"/pusher") for f in frames[start:]) > 5  # 24 on a quiet machine
    idle(session)
    page.close()


def test_the_camera_keeps_a_growing_tower_in_view_until_the_user_moves_it(app, browser):
    page, session = open_tab(browser, app)
    session.new_game(6, "rules", "teleport")
    session.set_speed(4.0)
    wait_camera(page, session)
    first_camera = session.scene.camera_target

    def top_block():
        pos, _ = session.backend.poses()
        return pos[int(np.argmax(pos[:, 2]))]

    for moves in range(1, 10):  # 9 moves: the tower grows from 6 to 9 levels, half again
        page.get_by_role("button", name="Agent move").click()
        wait_text(page, f"Moves: {moves}")
        idle(session)
    assert session.tower.height == 9
    wait_camera(page, session)
    assert session.scene.camera_target is not first_camera
    x, y = screen_point(session, top_block())
    assert 0.0 < x < 1.0 and 0.0 < y < 1.0, f"the top block is drawn at {x:.2f}, {y:.2f} of the canvas"
    # The user turns the view: from then on the tower does not take the camera back.
    box = page.locator("canvas").first.bounding_box()
    page.mouse.move(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.5)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.45, steps=8)
    page.mouse.up()
    wait_for(lambda: session.scene.user_moved_camera, 15, "the page to report the user's camera")
    target = session.scene.camera_target
    for moves in range(10, 13):
        page.get_by_role("button", name="Agent move").click()
        wait_text(page, f"Moves: {moves}")
        idle(session)
    assert session.tower.height == 10 and session.scene.camera_target is target
    page.close()


# --- Start training from a page served without --train -------------------------------------

@pytest.fixture(scope="module")
def untrained_app(tmp_path_factory):
    """``serve --levels 4 --physics rules`` (no --train), with quick validations for the test."""
    yield from served(levels=4, physics="rules", train_dir=tmp_path_factory.mktemp("page-train"),
                      train_options=TRAIN_AT_NORMAL_PRIORITY + (("eval_every", 128), ("learning_starts", 64), ("num_envs", 8)))


def test_start_training_in_the_page_brings_checkpoints_and_draws_their_curve(untrained_app, browser):
    app = untrained_app
    page, session = open_tab(browser, app)
    wait_text(page, "Training: not running", timeout=30)
    plot = page.locator(".uplot").first
    plot.scroll_into_view_if_needed()
    empty = plot.screenshot()
    press(page, page.get_by_role("button", name="Start training"))
    wait_for(lambda: app.trainer is not None, 10, "the trainer to start")
    wait_for(lambda: app.trainer.checkpoints >= 2, 120, "two checkpoints")
    wait_text(page, "checkpoints; last validation", timeout=30)  # the training line
    wait_text(page, "Latest trainer checkpoint: step", timeout=30)  # the hot reload
    assert session.panels.plot.title == "Validation moves on rules vs games"
    # The curve: the plot the browser draws changes once it has validations to draw.
    deadline = time.monotonic() + 20
    while plot.screenshot() == empty:
        assert time.monotonic() < deadline, "the page's plot never drew the validations"
        time.sleep(0.5)
    assert page.get_by_role("button", name="Start training").is_disabled()
    press(page, page.get_by_role("button", name="Pause training"))
    wait_for(lambda: app.trainer.paused and not app.trainer.running, 30, "the trainer to pause")
    page.close()


# --- the page's trainer on the physical game (issue 14) --------------------------------------

@pytest.fixture(scope="module")
def pybullet_train_app(tmp_path_factory):
    """``serve --train --train-physics pybullet --levels 5``, with the command's own training options."""
    yield from served(levels=5, physics="pybullet", train=True, train_physics="pybullet",
                      train_dir=tmp_path_factory.mktemp("pybullet-train"))


@pytest.mark.slow
@pytest.mark.alone  # its trainer is SCHED_IDLE: beside other tests it gets no CPU (make test-slow runs it last)
@pytest.mark.timeout(420)
def test_the_page_trains_on_pybullet_in_a_child_process_and_agent_move_stays_quick(pybullet_train_app, browser):
    app = pybullet_train_app
    page, session = open_tab(browser, app)
    wait_text(page, "on pybullet, in a child process", timeout=60)
    trainer = app.trainer
    # The trainer runs at SCHED_IDLE: its first checkpoint within 3 minutes of its own CPU, however
    # busy the machine (beside other tests it may get none for minutes).
    wait_for_work(lambda: trainer.checkpoints >= 1, lambda: trainer.child_pid, 180, "first pybullet checkpoint")
    assert trainer.child_pid is not None and trainer.child_pid != os.getpid(), "the trainer must not be the server"
    wait_text(page, "moves on pybullet at game", timeout=30)  # the training line, after a validation
    xs, ys = session.panels.plot.data
    assert len(xs) >= 1 and len(xs) == len(ys), "the plot shows pybullet validation moves against games"
    assert "pybullet" in session.panels.plot.title
    for k in (1, 2, 3):  # while it trains: the child is still running
        assert trainer.running and trainer.child_pid is not None
        t0 = time.perf_counter()
        page.get_by_role("button", name="Agent move").click()
        # The move plays: its first streamed pose update (the animation runs in real time after it).
        wait_for(lambda: (session.timing.first_frame or 0) > t0, 10, "the agent's move to start playing")
        took = session.timing.first_frame - t0
        assert took <= latency_limit(1.0), f"Agent move took {took:.2f} s to start playing while the trainer ran"
        wait_text(page, f"Moves: {k}", timeout=10)
        idle(session)
    page.close()


# --- what the agent thinks, and a page that always answers ---------------------------------------

def press(page, locator, at_once: bool = False) -> float:
    """Click ``locator`` as a person does; returns the perf_counter just before the click. What the
    page answers is timed from when the server gets it: the browser's own wait before it sends a
    click takes seconds of software rendering on a busy machine. ``at_once``: first wait until the
    element stands still on screen, then press it with raw mouse events (no wait after the check)."""
    if not at_once:
        t0 = time.perf_counter()
        locator.click(timeout=60_000)
        return t0
    locator.scroll_into_view_if_needed(timeout=60_000)
    box = None
    for _ in range(100):  # an opening dropdown grows into place: the same box two frames running
        drawn(page)
        now = locator.bounding_box()
        if box is not None and now == box:
            break
        box = now
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    t0 = time.perf_counter()
    page.mouse.down()
    page.mouse.up()
    return t0


def choose(page, session, label: str, option: str, ready=lambda: True) -> float:
    """Pick ``option`` in the dropdown ``label`` the way a person does (open it, click the option)
    once ``ready()`` holds; returns the perf_counter just before the click that reached the server.
    While Watch plays, the panel redraws under the pointer and a click can fall between two
    drawings of the option: then, as a person would, the choice is made again."""
    for _ in range(5):
        item = page.get_by_role("option", name=option, exact=True)
        if not item.is_visible():
            page.get_by_label(label, exact=True).first.click(timeout=60_000)
            item.wait_for(timeout=60_000)
        wait_for(ready, 60, f"the moment to choose {option}")
        t0 = press(page, item, at_once=True)
        try:
            wait_for(lambda: session.timing.started >= t0, 3, f"the server to get {option}")
            return t0
        except AssertionError:
            continue
    raise AssertionError(f"choosing {option} in {label} never reached the server")


def shown_at(page, *texts: str, timeout: float = 30.0) -> float:
    """The perf_counter when the page first shows one of ``texts`` (checked in the page every 10 ms)."""
    page.wait_for_function("ts => ts.some(t => document.body.innerText.includes(t))", arg=list(texts), polling=10,
                           timeout=timeout * 1000)
    return time.perf_counter()


def test_the_q_overlay_shows_the_agents_preference_and_its_top_three_on_the_tower(app, browser, tmp_path):
    import re

    from PIL import Image

    page, session = open_tab(browser, app)  # a fresh 18-level tower
    page.get_by_text("Q-values", exact=True).first.click()
    wait_text(page, "Top moves (Q)", timeout=15)
    slots = session.backend.block_slots()
    legal = session.tower.legal_moves()
    colours = {session.scene.colour_of(i) for i, s in enumerate(slots) if s in legal}
    assert len(colours) >= 4, f"the legal blocks show only {len(colours)} colours"
    panel = page.locator("body").inner_text().split("Top moves (Q)", 1)[1]  # the list, as the page shows it
    listed = [(int(a), int(b)) for a, b in re.findall(r"level (\d+), slot (\d+): -?\d+\.\d{3}", panel)[:3]]
    q = session.agent_info().agent.q_values(session.tower)
    assert listed == sorted(q, key=lambda m: -q[m])[:3]
    assert session.scene.labels_shown == [(slots.index(m), str(k + 1)) for k, m in enumerate(listed)]
    # The labels are drawn on those blocks: the picture there changes when they are hidden.
    wait_camera(page, session)
    pos, _ = session.backend.poses()
    box = page.locator("canvas").first.bounding_box()

    def patches() -> list[np.ndarray]:
        drawn(page)
        shot = tmp_path / "labels.png"
        page.screenshot(path=str(shot))
        image = np.asarray(Image.open(shot).convert("L"), dtype=float)
        out = []
        for body, _ in session.scene.labels_shown or labelled:
            fx, fy = screen_point(session, pos[body])
            x, y = int(box["x"] + fx * box["width"]), int(box["y"] + fy * box["height"])
            out.append(image[y - 8:y + 9, x - 6:x + 7])
        return out

    labelled = list(session.scene.labels_shown)
    with_labels = patches()
    session.scene.hide_labels()
    without = patches()
    session.overlays.paint_q()  # and back
    for k, (a, b) in enumerate(zip(with_labels, without)):
        assert np.abs(a - b).mean() > 10, f"label {k + 1} is not drawn on block {listed[k]}"
    assert page.get_by_text("the agent's top three", exact=False).first.is_visible()  # the legend says so
    shot = ROOT / "docs" / "q-overlay.png" if os.environ.get("JENGA_VIZ_UPDATE_SCREENSHOT") == "1" \
        else tmp_path / "q-overlay.png"
    dismiss_notifications(page)
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000
    page.close()


def test_inspect_shows_a_blocks_q_value_and_rank_and_leaves_the_tower(app, browser):
    page, session = open_tab(browser, app)
    before = session.tower
    q = session.agent_info().agent.q_values(before)
    ranked = sorted(q, key=lambda m: -q[m])
    # A block below the agent's best value (equal values share a rank) whose face the camera sees:
    # every block of an even level, slot 0 of an odd one.
    move = next(m for m in ranked if q[m] < q[ranked[0]] and (m[0] % 2 == 0 or m[1] == 0))
    k = sum(v > q[move] for v in q.values())  # its rank, less one
    page.get_by_text("Inspect", exact=True).first.click()
    wait_for(lambda: session.overlays.inspect_on, 10, "Inspect to be on")
    click_block(page, session, move)
    wait_text(page, f"Inspect: level {move[0]}, slot {move[1]}", timeout=15)
    wait_text(page, f"Q-value {q[move]:.3f} · rank {k + 1} of {len(q)} legal moves", timeout=15)
    idle(session)
    assert session.tower == before and session.moves == [] and "Moves: 0" in status_text(page)
    page.get_by_text("Inspect", exact=True).first.click()
    wait_for(lambda: not session.overlays.inspect_on, 10, "Inspect to be off")
    page.close()


# Slow: tests/test_app.py::test_mode_stops_watch_within_a_second_and_says_so times the same stop at the
# server in the default suite.
@pytest.mark.slow
def test_mode_stops_watch_within_a_second(app, browser):
    page, session = open_tab(browser, app)
    session.set_speed(1.0)
    choose(page, session, "Mode", "Watch")
    wait_for(lambda: len(session.moves) >= 1, 120, "Watch's first move")
    # Solo, while the agent's next move is being chosen or played out.
    t0 = choose(page, session, "Mode", "Solo", ready=lambda: session.turns.running)
    shown = shown_at(page, "Watch stopped.")
    wait_for(lambda: not session.turns.running and not session.watch.thread.is_alive(), 5, "Watch to end")
    # Timed from the moment the server got the choice to the page showing it (see press).
    arrived = session.timing.started
    assert t0 <= arrived <= shown and shown - arrived <= latency_limit(1.0), f"Watch stopped {shown - arrived:.2f} s after Mode"
    moves = len(session.moves)
    page.get_by_role("button", name="Hint").click()  # a barrier: anything sent before it has arrived
    wait_text(page, "Agent's choice", timeout=30)
    assert len(session.moves) == moves and "**Solo**" in session.game.status_text()
    page.close()


#: Careful pushes, seed 0: after (4, 1) every push of the agent's stops at a tight block (tests/test_app_physics.py).
TIGHT_LAYOUT = "111 111 011 101 010 010"


@pytest.fixture(scope="module")
def tight_app():
    yield from served(levels=4, physics="pybullet", extract="push")


# Slow: tests/test_app_physics.py::test_new_game_and_undo_stop_a_stuck_versus_turn_at_once times the same
# answer at the server in the default suite.
@pytest.mark.slow
def test_new_game_answers_within_a_second_during_a_stuck_versus_turn(tight_app, browser):
    from jenga_viz.tower import Tower

    page, session = open_tab(browser, tight_app)
    choose(page, session, "Mode", "Versus")
    wait_for(lambda: session.mode == "Versus", 10, "Versus")
    session.import_layout(TIGHT_LAYOUT)
    wait_camera(page, session)
    click_block(page, session, (4, 1))  # the agent's reply: every push it tries stops, each checked first
    wait_text(page, "It tries another (1 stopped", timeout=120)
    assert session.turns.running
    t0 = press(page, page.get_by_role("button", name="New game"))
    # The answer: the status says the turn is stopping (or, when it stopped at once, that it has),
    # timed from the moment the server got the press to the page showing it (see press).
    answered = shown_at(page, "Stopping the agent's turn for New game", "The agent's turn was stopped.")
    arrived = session.timing.started
    assert t0 <= arrived <= answered and answered - arrived <= latency_limit(1.0), \
        f"New game was answered {answered - arrived:.2f} s after the server got it"
    wait_text(page, "The agent's turn was stopped.", timeout=60)
    wait_text(page, "Moves: 0")
    idle(session)
    assert session.tower == Tower.initial(4) and not session.turns.running and session.moves == []
    page.close()
