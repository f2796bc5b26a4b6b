"""Record the README's animated picture: the agent playing a pybullet game in the real page.

``make demo`` (or ``.venv/bin/python scripts/demo.py --out docs/demo.gif``) starts a real
``jenga-viz serve`` (pybullet, teleport moves), opens the page in Debian's chromium through
Playwright, turns the Q-values overlay on and presses *Agent move* ``--moves`` times, taking
screenshots of the tower and the panel's Game section at most ``--fps`` times a second.

Software WebGL draws only a few frames a second here, so the page's Speed is set to
``--speed`` (0.25: every animation runs four times slower) and the GIF plays the recording
back ``1 / --speed`` times faster: moves look as fast as at Speed 1, with four times the frames.
The frames share one palette (the unchanged parts of a frame stay byte-identical, so the GIF
stores only what moved). Nothing is downloaded.
"""

from __future__ import annotations

import argparse
import base64
import io
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from PIL import Image

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 900, "height": 600}
#: Pixels per CSS pixel: software WebGL paints 36 % fewer pixels, the GIF's size (560 wide).
SCALE = 0.8
#: The part of the page recorded: the tower on its table, and the panel's status, Q legend and top moves.
CLIP = {"x": 190, "y": 60, "width": 700, "height": 440}
LIMIT_BYTES = 3_000_000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until_served(url: str, server: subprocess.Popen, log: Path, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise SystemExit(f"demo: jenga-viz serve exited ({server.returncode}):\n{log.read_text()}")
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(0.2)
    raise SystemExit(f"demo: jenga-viz serve did not answer at {url} within {timeout:.0f} s")


class Recorder:
    """The page's own painted frames (Chromium's screencast), cropped to ``CLIP``, at most ``fps``
    a second, each with the time it was painted."""

    def __init__(self, page, fps: float) -> None:
        self.page, self.period = page, 1.0 / fps
        self.frames: list[tuple[float, Image.Image]] = []
        self._cdp = page.context.new_cdp_session(page)
        self._cdp.on("Page.screencastFrame", self._painted)
        self._cdp.send("Page.startScreencast", {"format": "png", "everyNthFrame": 1})

    def _painted(self, event: dict) -> None:
        self._cdp.send("Page.screencastFrameAck", {"sessionId": event["sessionId"]})
        t = float(event["metadata"].get("timestamp") or time.time())
        if self.frames and t - self.frames[-1][0] < self.period:
            return
        image = Image.open(io.BytesIO(base64.b64decode(event["data"]))).convert("RGB")
        box = (CLIP["x"], CLIP["y"], CLIP["x"] + CLIP["width"], CLIP["y"] + CLIP["height"])
        self.frames.append((t, image.crop(tuple(round(v * image.width / VIEWPORT["width"]) for v in box))))

    def until(self, condition, timeout: float, what: str) -> None:
        """Keep recording until ``condition()`` holds."""
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                raise SystemExit(f"demo: timed out after {timeout:.0f} s waiting for {what}")
            self.page.wait_for_timeout(50)  # Playwright hands over the screencast's frames while it waits

    def hold(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        self.until(lambda: time.monotonic() >= end, seconds + 1, "a pause")

    def stop(self) -> list[tuple[float, Image.Image]]:
        """Stop; the last frame is repeated at the stop time so the pause at the end is recorded too."""
        self._cdp.send("Page.stopScreencast")
        if self.frames:
            self.frames.append((time.time(), self.frames[-1][1]))
        return self.frames


def status(page) -> str:
    return page.get_by_text("Blocks:", exact=False).first.inner_text()


def set_speed(page, speed: float) -> None:
    """Type ``speed`` into the number box of the Speed slider, as a user would."""
    row = page.get_by_text("Speed", exact=True).first.locator("xpath=../../..")
    box = row.locator("input[inputmode=decimal]")
    box.fill(f"{speed:g}")
    box.press("Enter")


def dismiss_notifications(page) -> None:
    """Close the page's notices (software WebGL's warning): a clean picture."""
    from playwright.sync_api import Error, expect

    notes = page.locator(".mantine-Notification-root")
    for _ in range(10):
        n = notes.count()
        if n == 0:
            break
        try:
            notes.first.locator("button").first.click(timeout=2000)
            expect(notes).to_have_count(n - 1, timeout=5000)
        except (Error, AssertionError):
            pass  # it closed by itself meanwhile, or is still leaving: look again
    expect(notes).to_have_count(0, timeout=10_000)
    # Two more painted frames: the screencast's first frame is the page without them.
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(() => r())))")


def record(levels: int, moves: int, fps: float, speed: float, server_log: Path) -> list[tuple[float, Image.Image]]:
    from playwright.sync_api import expect, sync_playwright

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    jenga_viz = Path(sys.executable).with_name("jenga-viz")
    with server_log.open("w") as log:
        server = subprocess.Popen([str(jenga_viz), "serve", "--levels", str(levels), "--port", str(port),
                                   "--physics", "pybullet", "--extract", "teleport"],
                                  stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_until_served(url, server, server_log)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            page = browser.new_page(viewport=VIEWPORT, device_scale_factor=SCALE)
            page.goto(url)
            expect(page.get_by_text("Blocks:", exact=False).first).to_be_visible(timeout=90_000)
            set_speed(page, speed)
            page.get_by_text("Q-values", exact=True).first.click()
            expect(page.get_by_text("Top moves (Q)", exact=False).first).to_be_visible(timeout=60_000)
            dismiss_notifications(page)
            rec = Recorder(page, fps * speed)  # at most fps frames per second of the played-back GIF
            rec.hold(1.5 / speed)
            for k in range(1, moves + 1):
                page.get_by_role("button", name="Agent move").click()
                rec.until(lambda: f"Moves: {k} " in status(page) + " ", 120 / speed, f"the agent's move {k}")
                rec.hold(1.0 / speed)  # the block settles on top and the overlay repaints for the next move
            rec.hold(0.5 / speed)
            frames = rec.stop()
            browser.close()
            return frames
    finally:
        server.terminate()
        server.wait(timeout=30)


def write_gif(frames: list[tuple[float, Image.Image]], out: Path, width: int, colours: int, speed: float) -> int:
    """The frames as a GIF ``width`` pixels wide, one palette for all, each shown ``speed`` times as
    long as it lasted."""
    scale = width / frames[0][1].width
    size = (width, round(frames[0][1].height * scale))
    images = [im if im.size == size else im.resize(size, Image.Resampling.LANCZOS) for _, im in frames]
    # One palette from a sample of frames (the Q colours come and go): stacked, then median-cut.
    sample = images[:: max(1, len(images) // 12)]
    sheet = Image.new("RGB", (size[0], size[1] * len(sample)))
    for i, im in enumerate(sample):
        sheet.paste(im, (0, i * size[1]))
    palette = sheet.quantize(colors=colours, method=Image.Quantize.MEDIANCUT)
    indexed = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    times = [t for t, _ in frames]
    durations = [max(20, round((b - a) * speed * 100) * 10) for a, b in zip(times, times[1:])] + [1500]
    indexed[0].save(out, save_all=True, append_images=indexed[1:], duration=durations, loop=0, optimize=True,
                    disposal=1)
    return out.stat().st_size


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/demo.gif"))
    parser.add_argument("--levels", type=int, default=12)
    parser.add_argument("--moves", type=int, default=8)
    parser.add_argument("--fps", type=float, default=10.0, help="most frames per second of the GIF")
    parser.add_argument("--speed", type=float, default=0.25, help="the page's animation Speed while recording")
    parser.add_argument("--width", type=int, default=560, help="width of the GIF in pixels")
    parser.add_argument("--colours", type=int, default=128)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        frames = record(args.levels, args.moves, args.fps, args.speed, Path(tmp) / "serve.log")
    size = write_gif(frames, args.out, args.width, args.colours, args.speed)
    seconds = (frames[-1][0] - frames[0][0]) * args.speed
    print(f"demo: {args.out}: {len(frames)} frames, {seconds:.1f} s played back ({len(frames) / seconds:.1f} "
          f"frames per s), {size / 1e6:.2f} MB")
    if size > LIMIT_BYTES:
        print(f"demo: {args.out} is over {LIMIT_BYTES / 1e6:.0f} MB: fewer --moves, a smaller --width or fewer --colours",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
