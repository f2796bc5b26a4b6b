"""Real-browser tests: Debian's chromium, driven by Playwright, against ``jenga-viz serve``.

They open the page, wait for the tower, click a block on the WebGL canvas, press
"Agent move", toggle Q-values, check that two tabs keep separate games and that a
reloaded tab gets a working one, and take a screenshot (saved as ``docs/screenshot.png``,
the README's, with ``JENGA_VIZ_UPDATE_SCREENSHOT=1``: ``make screenshot``).
Skipped, with the reason, where chromium or Playwright is missing.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = [pytest.mark.browser, pytest.mark.timeout(240)]

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ROOT = Path(__file__).resolve().parents[1]

if not (os.path.exists(CHROMIUM) or shutil.which("chromium")):
    pytest.skip("Debian chromium is not installed at /usr/bin/chromium (make test installs it as root)",
                allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")


@pytest.fixture(scope="module")
def app():
    from jenga_viz.app.server import AppConfig, JengaApp, free_port

    a = JengaApp(AppConfig(levels=18, port=free_port(), physics="pybullet")).start()
    yield a
    a.stop()


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        yield b
        b.close()


def open_tab(browser, app):
    """A new tab on the app, waited on until its tower is built; returns (page, session)."""
    before = set(app.sessions)
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(app.url)
    sync_api.expect(page.get_by_text("Blocks:", exact=False).first).to_be_visible(timeout=60_000)
    deadline = time.time() + 30
    while time.time() < deadline:
        new = set(app.sessions) - before
        if new:
            session = app.sessions[new.pop()]
            wait_camera(session)
            return page, session
        time.sleep(0.1)
    raise AssertionError("no session was created for the new tab")


def wait_camera(session, timeout: float = 30.0) -> None:
    """Wait until the browser reports the camera the app framed (so projections match the picture)."""
    position, look = session.scene.camera_target
    want = (look - position) / np.linalg.norm(look - position)
    deadline = time.time() + timeout
    while time.time() < deadline:
        st = session.client.camera._state
        from jenga_viz.app.geometry import quat_rotate

        forward = quat_rotate(np.asarray(st.wxyz), np.array([0.0, 0.0, 1.0]))  # OpenCV: +z looks forward
        if st.image_width > 0 and np.allclose(st.position, position, atol=1e-4) and \
                np.allclose(forward, want, atol=1e-3):
            time.sleep(0.3)  # let the picture catch up with the reported camera
            return
        time.sleep(0.1)
    raise AssertionError("the browser never reported the framed camera")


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


def wait_text(page, text: str, timeout: float = 30.0) -> None:
    sync_api.expect(page.get_by_text(text, exact=False).first).to_be_visible(timeout=timeout * 1000)


def test_play_a_game_in_the_browser(app, browser, tmp_path):
    page, session = open_tab(browser, app)
    assert "Moves: 0" in status_text(page)
    # A front block of level 1 (odd levels run along x; slot 0 faces the camera).
    click_block(page, session, (1, 0))
    wait_text(page, "Moves: 1")
    assert session.tower.levels[1] == 0b110, "the clicked block was not the one taken"
    # A forbidden block: the top level. The page says why and nothing changes.
    top = max(k for k, _ in session.backend.block_slots())
    slot = next(s for (k, s) in session.backend.block_slots() if k == top)
    click_block(page, session, (top, slot))
    wait_text(page, "top level", timeout=15)
    assert "Moves: 1" in status_text(page)

    page.get_by_role("button", name="Agent move").click()
    wait_text(page, "Moves: 2")

    page.get_by_text("Q-values", exact=True).first.click()
    if app.agents.get().is_fallback:
        wait_text(page, "no trained agent is loaded", timeout=15)
    else:
        wait_text(page, "Top moves (Q)", timeout=15)
        legal = set(session.tower.legal_moves())
        painted = [session.scene.colour_of(i) for i, s in enumerate(session.backend.block_slots()) if s in legal]
        from jenga_viz.app.scene import wood_tone

        assert any(c != wood_tone(i) for i, c in enumerate(painted)), "legal blocks were not painted by Q"
    notes = page.locator(".mantine-Notification-root")
    deadline = time.time() + 15
    while notes.count() and time.time() < deadline:  # a clean picture: dismiss the notifications
        try:
            notes.first.locator("button").first.click(timeout=2000)
        except sync_api.Error:
            pass
        time.sleep(0.3)
    time.sleep(1.5)  # let software WebGL draw the last frame
    # docs/screenshot.png is a tracked file: rewritten only when asked (make screenshot).
    shot = ROOT / "docs" / "screenshot.png" if os.environ.get("JENGA_VIZ_UPDATE_SCREENSHOT") == "1" \
        else tmp_path / "screenshot.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000, "the screenshot is (nearly) empty"

    page.get_by_role("button", name="Undo").click()
    wait_text(page, "Moves: 1")
    page.close()


def test_tabs_are_separate_and_reload_gets_a_working_game(app, browser):
    a, sa = open_tab(browser, app)
    b, sb = open_tab(browser, app)
    assert sa is not sb
    click_block(a, sa, (1, 0))
    wait_text(a, "Moves: 1")
    time.sleep(1.0)
    assert "Moves: 0" in status_text(b), "tab B saw tab A's move"
    assert sb.tower.levels[1] == 0b111

    before = set(app.sessions)
    a.reload()
    sync_api.expect(a.get_by_text("Blocks:", exact=False).first).to_be_visible(timeout=60_000)
    wait_text(a, "Moves: 0")
    deadline = time.time() + 20
    while not (set(app.sessions) - before) and time.time() < deadline:
        time.sleep(0.1)
    sa2 = app.sessions[(set(app.sessions) - before).pop()]
    wait_camera(sa2)
    a.get_by_role("button", name="Agent move").click()
    wait_text(a, "Moves: 1")
    assert "Moves: 0" in status_text(b)
    a.close()
    b.close()
