"""prosip-view: static page, WebSocket bridge, and the page itself in headless Chromium.

The browser test drives Chromium through the DevTools protocol (a few JSON messages over a
WebSocket): it reads the page's frame counter, takes two screenshots and checks the body moved.
Set PROSIP_VIEWER_SCREENSHOT=path to keep the screenshot (docs/viewer.png was made that way).
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import re
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from clients_support import FakeDaemon, RealDaemon, forward_kinematics, wave_pose, write_toy_smpl
from websockets.sync.client import connect

from prosip.clients.posestream import capture
from prosip.clients.viewer import run_viewer, static_dir, zmq_messages
from prosip.errors import ProsipError
from prosip.tools.browser import DevTools, find_chromium, open_page


class ViewerThread:
    """prosip-view's server and bridge in a background event loop, on a free port."""

    def __init__(self, messages_factory, source: str = "test", mesh: bytes | None = None, **viewer_kwargs) -> None:
        self._mesh = mesh
        self._kwargs = viewer_kwargs  # more run_viewer arguments (control=..., no_control=...)
        self.url: str | None = None
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._factory = messages_factory
        self._source = source
        self._task: asyncio.Task | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)

        def ready(url: str) -> None:
            self.url = url
            self._ready.set()

        self._task = self._loop.create_task(run_viewer("127.0.0.1", 0, self._factory(), self._source, ready,
                                                       mesh=self._mesh, **self._kwargs))
        with contextlib.suppress(asyncio.CancelledError):
            self._loop.run_until_complete(self._task)

    def __enter__(self) -> ViewerThread:
        self._thread.start()
        assert self._ready.wait(10), "viewer did not start"
        return self

    def __exit__(self, *exc: object) -> None:
        self._loop.call_soon_threadsafe(self._task.cancel)
        self._thread.join(timeout=5)


def test_static_page_is_bundled_and_offline():
    root = static_dir()
    for name in ("index.html", "app.js", "three.module.min.js", "OrbitControls.js", "THREE_LICENSE"):
        assert (root / name).is_file(), name
    html = (root / "index.html").read_text()
    assert not re.search(r"(src|href)=\"(https?:)?//", html), "the page must not load anything remote"
    assert '"three": "./three.module.min.js"' in html
    assert "import" in (root / "OrbitControls.js").read_text()
    total = sum(p.stat().st_size for p in root.iterdir())
    assert total < 1_000_000, f"bundled static files are {total} bytes"


def test_status_with_nan_and_bytes_reaches_the_page_as_json():
    from prosip.clients.viewer import Bridge, json_safe

    assert json_safe({"a": float("nan"), "b": [1.0, float("inf")], "c": b"x", 3: (2,)}) == {
        "a": None, "b": [1.0, None], "c": "x", "3": [2]}
    bridge = Bridge("test")
    bridge.publish("status", {"rate": float("nan")})  # must not raise
    assert bridge.last_status["status"] == {"rate": None}


def test_bridge_serves_page_and_forwards_poses():
    with FakeDaemon(stale_slot=3) as daemon, ViewerThread(lambda: zmq_messages(daemon.endpoint)) as viewer:
        with urllib.request.urlopen(viewer.url) as resp:
            assert resp.headers["Content-Type"] == "text/html" and b"app.js" in resp.read()
        with urllib.request.urlopen(viewer.url + "three.module.min.js") as resp:
            assert resp.headers["Content-Type"] == "text/javascript"
        with pytest.raises(urllib.error.HTTPError, match="404"):
            urllib.request.urlopen(viewer.url + "..%2F..%2Fpyproject.toml")
        with connect(viewer.url.replace("http", "ws") + "ws", open_timeout=5) as ws:
            hello = json.loads(ws.recv(timeout=5))
            assert hello["type"] == "hello" and hello["parents"][:3] == [-1, 0, 0]
            assert hello["sensor_sites"][0] == "left_forearm"
            poses = []
            deadline = time.monotonic() + 10
            while len(poses) < 20 and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=5))
                if msg["type"] == "pose":
                    poses.append(msg)
    seqs = [p["seq"] for p in poses]
    assert len(poses) == 20 and seqs == sorted(seqs)
    for msg in poses:
        expected = forward_kinematics(wave_pose(msg["t"]))
        np.testing.assert_allclose(np.reshape(msg["joints"], (24, 3)), expected, atol=1e-4)
        assert msg["stale"] == [False, False, False, True, False, False]
        assert np.allclose(np.linalg.norm(np.reshape(msg["quats"], (24, 4)), axis=1), 1, atol=1e-4)


def test_viewer_serves_its_favicon():
    """Browsers ask every page for /favicon.ico: the viewer ships one (a real ICO) instead of a 404."""
    assert 'rel="icon" href="favicon.ico"' in (static_dir() / "index.html").read_text()
    with (FakeDaemon() as daemon, ViewerThread(lambda: zmq_messages(daemon.endpoint)) as viewer,
          urllib.request.urlopen(viewer.url + "favicon.ico") as resp):
        assert resp.status == 200 and resp.headers["Content-Type"] == "image/x-icon"
        icon = resp.read()
    assert icon[:4] == b"\x00\x00\x01\x00"  # ICONDIR: reserved 0, type 1 (icon)
    count = int.from_bytes(icon[4:6], "little")
    sizes = {(icon[6 + 16 * i] or 256, icon[7 + 16 * i] or 256) for i in range(count)}
    assert {(16, 16), (32, 32)} <= sizes


def test_launch_starts_the_cli_and_returns_its_address(tmp_path):
    from prosip.clients.viewer import launch

    with FakeDaemon() as daemon:
        proc, url = launch(daemon.endpoint, port=0)
        try:
            assert url.startswith("http://127.0.0.1:")
            with urllib.request.urlopen(url) as resp:
                assert b"prosip" in resp.read()
        finally:
            proc.terminate()
            proc.wait(timeout=10)


def test_view_cli_rejects_bad_capture(tmp_path):
    bad = tmp_path / "nope.posestream"
    bad.write_text("hello")
    result = subprocess.run([sys.executable, "-m", "prosip.clients.viewer", "--play", str(bad)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and str(bad) in result.stderr, result.stderr


# --- headless Chromium ---------------------------------------------------------------------------


def chromium_binary() -> str:
    path = find_chromium()
    if path:
        return path
    if os.environ.get("CI"):
        pytest.fail("chromium is not installed: CI must run `apt-get install -y chromium` first")
    pytest.skip("chromium is not installed (Debian: apt-get update && apt-get install -y chromium)")


def screenshot(tools: DevTools) -> tuple[np.ndarray, bytes]:
    """The page as an RGB array, and the PNG it came from."""
    from PIL import Image

    data = tools.screenshot_png()
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB")), data


@contextlib.contextmanager
def page(url: str, profile: Path):
    """`prosip.tools.browser.open_page`, skipped without chromium; its errors fail the test."""
    chromium_binary()
    try:
        with open_page(url, profile) as tools:
            yield tools
    except ProsipError as exc:
        raise AssertionError(str(exc)) from None


def drive_page(url: str, profile: Path, min_frames: int = 20, status: bool = True) -> dict:
    """Load the viewer page, check frames arrive and the body moves, return what was seen."""
    with page(url, profile) as tools:
        return _inspect_page(tools, min_frames, status)


def drawn_after_click(tools: DevTools) -> None:
    """Wait until the page has drawn two more poses since a click (dispatched before this reads the counter):
    the screenshot then shows what the click changed, however few frames a second a busy Chromium draws."""
    drawn = tools.evaluate("window.prosip.drawn")
    tools.wait_for(f"window.prosip.drawn >= {drawn + 2}", timeout=30)


def _inspect_page(tools: DevTools, min_frames: int, status: bool) -> dict:
    """Frame counter, two screenshots, the stale rows and a side-view screenshot."""
    ready = f"window.prosip && window.prosip.webgl && window.prosip.frames > {min_frames}"
    assert tools.wait_for(ready, timeout=60) is True
    if status:  # the status topic comes once a second: wait until every sensor row shows it
        tools.wait_for("document.querySelectorAll('#sensors tr[data-rate]').length === 6", timeout=15)
    frames_a = tools.evaluate("window.prosip.frames")
    first, png = screenshot(tools)
    # The second screenshot: the one most different from the first of up to five, 0.6 s apart (a busy
    # 2-core machine renders headless Chromium at a few frames per second, and a looping capture can
    # come back to nearly the same pose).
    second, best = first, -1
    for _ in range(5):
        time.sleep(0.6)
        shot, _ = screenshot(tools)
        moved = int(moved_pixels(first, shot))
        if moved > best:
            second, best = shot, moved
        if best > 2 * MOVED_PIXELS:
            break
    frames_b = tools.evaluate("window.prosip.frames")
    stale_rows = tools.evaluate("[...document.querySelectorAll('#sensors tr.stale')].map(r => r.id)")
    sensor_text = tools.evaluate("document.getElementById('sensors').innerText")
    errors = tools.evaluate("window.prosip.errors")
    title = tools.evaluate("document.title")
    tools.click("#side")
    drawn_after_click(tools)
    side, _ = screenshot(tools)
    return {"frames": (frames_a, frames_b), "first": first, "second": second, "side": side, "png": png,
            "stale_rows": stale_rows, "title": title, "sensor_text": sensor_text, "errors": errors,
            "drawn": tools.evaluate("window.prosip.drawn")}


MOVED_PIXELS = 500  # pixels right of the status panel that must change when the body moves


def moved_pixels(a: np.ndarray, b: np.ndarray) -> int:
    changed = np.any(np.abs(a.astype(int) - b.astype(int)) > 30, axis=-1)
    return int(changed[:, 300:].sum())


def body_pixels(image: np.ndarray) -> np.ndarray:
    """Mask of pixels in the body's colours (blue left side, orange right side), panel excluded."""
    r, g, b = (image[..., i].astype(int) for i in range(3))
    mask = ((b > 180) & (r < 140)) | ((r > 190) & (g > 100) & (g < 170) & (b < 110))
    mask[:, :300] = False  # the status panel
    return mask


@pytest.mark.slow
def test_viewer_in_headless_chromium(tmp_path):
    with FakeDaemon(stale_slot=1) as daemon, ViewerThread(lambda: zmq_messages(daemon.endpoint)) as viewer:
        seen = drive_page(viewer.url, tmp_path / "profile")
    frames_a, frames_b = seen["frames"]
    assert frames_b > frames_a > 20, "pose frames keep arriving in the page"
    assert seen["drawn"] > 10 and seen["title"].endswith("frames"), "frames are drawn and counted"
    assert seen["errors"] == [], "no script error in the page"
    assert seen["stale_rows"] == ["sensor-1"], "the stale right-forearm sensor is highlighted"
    assert seen["sensor_text"].count("60 Hz") == 5 and "0 Hz" in seen["sensor_text"], seen["sensor_text"]
    first = body_pixels(seen["first"])
    assert first.sum() > 2000, "the body is drawn in the front view"
    assert moved_pixels(seen["first"], seen["second"]) > MOVED_PIXELS, "the body moved between the two screenshots"
    # front view: the body's left (blue) is on the screen's right, its right (orange) on the left
    blue = seen["first"][..., 2].astype(int) > 180
    cols = np.nonzero(first & blue)[1]
    orange_cols = np.nonzero(first & ~blue)[1]
    assert cols.mean() > orange_cols.mean(), "the front view shows the body facing the camera"
    # side view (the camera on the body's left): left and right limbs line up instead of lying side by side
    side = body_pixels(seen["side"])
    side_blue = seen["side"][..., 2].astype(int) > 180
    front_gap = cols.mean() - orange_cols.mean()
    side_gap = np.nonzero(side & side_blue)[1].mean() - np.nonzero(side & ~side_blue)[1].mean()
    assert abs(side_gap) < 0.5 * front_gap, f"the side button moves the camera (gap {side_gap:.0f} vs {front_gap:.0f})"
    (tmp_path / "viewer.png").write_bytes(seen["png"])
    keep = os.environ.get("PROSIP_VIEWER_SCREENSHOT")
    if keep:
        Path(keep).write_bytes(seen["png"])


@pytest.mark.slow
def test_viewer_plays_a_capture_in_chromium(tmp_path):
    from prosip.clients.viewer import capture_messages

    path = tmp_path / "wave.posestream"
    with FakeDaemon() as daemon:
        assert capture(daemon.endpoint, path, frames=90) == 90
    with ViewerThread(lambda: capture_messages(path), source="capture") as viewer:
        seen = drive_page(viewer.url, tmp_path / "profile", status=False)
    frames_a, frames_b = seen["frames"]
    assert frames_b > frames_a > 20
    assert seen["stale_rows"] == []
    assert moved_pixels(seen["first"], seen["second"]) > MOVED_PIXELS


def demo_recording(repo_root: Path) -> Path | None:
    path = repo_root / "prosip" / "assets" / "demo_recording.prosiprec"
    return path if path.is_file() else None


@pytest.mark.slow
def test_real_daemon_and_viewer_cli_in_chromium(tmp_path, tiny_model_path, repo_root):
    """prosip-replay of the bundled recording (else prosipd --device mock) -> prosip-view -> Chromium."""
    with RealDaemon(tiny_model_path, replay=demo_recording(repo_root)) as daemon:
        view_log = tmp_path / "view.log"
        with view_log.open("w") as log:
            view = subprocess.Popen([sys.executable, "-m", "prosip.clients.viewer", "--endpoint", daemon.endpoint,
                                     "--port", "0"], stdout=log, stderr=subprocess.STDOUT, text=True)
        try:
            deadline = time.monotonic() + 30
            while not (match := re.search(r"open (http://\S+)", view_log.read_text())):
                assert time.monotonic() < deadline and view.poll() is None, view_log.read_text()
                time.sleep(0.1)
            # the session starts with 3 s of T-pose (+1 s blend), then walks: wait until it does
            try:
                seen = drive_page(match.group(1), tmp_path / "profile", min_frames=300)
            except AssertionError as exc:
                raise AssertionError(f"{exc}\ndaemon log:\n{daemon.log()[-3000:]}\nviewer log:\n"
                                     f"{view_log.read_text()[-2000:]}") from None
        finally:
            view.terminate()
            view.wait(timeout=10)
    frames_a, frames_b = seen["frames"]
    assert frames_b > frames_a > 300
    assert seen["errors"] == [], "no script error in the page"
    assert seen["stale_rows"] == []
    assert seen["sensor_text"].count("60 Hz") == 6, seen["sensor_text"]
    assert body_pixels(seen["first"]).sum() > 2000, "the body is drawn"
    assert moved_pixels(seen["first"], seen["second"]) > MOVED_PIXELS, "the body moved between the two screenshots"
    (tmp_path / "daemon.png").write_bytes(seen["png"])
    keep = os.environ.get("PROSIP_VIEWER_DAEMON_SCREENSHOT")
    if keep:
        Path(keep).write_bytes(seen["png"])


@pytest.mark.slow
def test_viewer_skins_an_smpl_mesh(tmp_path):
    """--smpl: the page skins the model's mesh with the streamed rotations (toy SMPL-format file)."""
    from prosip.clients.viewer import mesh_payload

    model = tmp_path / "toy_smpl.npz"
    write_toy_smpl(model)
    mesh = mesh_payload(model)
    with FakeDaemon(frozen_at=0.4) as daemon, \
            ViewerThread(lambda: zmq_messages(daemon.endpoint), mesh=mesh) as viewer:
        with urllib.request.urlopen(viewer.url + "mesh.json") as resp:
            assert len(json.load(resp)["vertices"]) == 24 * 8 * 3
        with page(viewer.url, tmp_path / "profile") as tools:
            tools.wait_for("window.prosip.mesh && window.prosip.drawn > 5", timeout=60)
            time.sleep(0.3)
            boxes = np.array(tools.evaluate("[...Array(192).keys()].map(i => window.prosip.meshVertex(i))"))
            with_mesh, _ = screenshot(tools)
            tools.click("#mesh")
            drawn_after_click(tools)
            skeleton, _ = screenshot(tools)
            errors = tools.evaluate("window.prosip.errors")
    assert errors == []
    # every box is centred on its joint as the stream poses it: skinning matches the forward kinematics
    centres = boxes.reshape(24, 8, 3).mean(axis=1)
    np.testing.assert_allclose(centres, forward_kinematics(wave_pose(0.4)), atol=1e-3)
    assert not np.array_equal(with_mesh, skeleton), "the Mesh/Skeleton button switches the drawing"


def test_viewer_screenshot_tool_rejects_bad_arguments(tmp_path, capsys):
    from prosip.tools.viewer_screenshot import main

    assert main(["--recording", str(tmp_path / "none.prosiprec"), "-o", str(tmp_path / "x.png")]) != 0
    assert "none.prosiprec: recording not found" in capsys.readouterr().err
    assert main(["--size", "wide", "-o", str(tmp_path / "x.png")]) != 0
    assert "--size 'wide': expected WIDTHxHEIGHT" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.slow
def test_viewer_screenshot_tool_draws_the_replayed_recording(tmp_path, tiny_model_path, repo_root):
    """The docs' screenshot command: real prosip-replay -> capture -> prosip-view --play -> Chromium -> PNG."""
    from PIL import Image

    from prosip.tools.viewer_screenshot import main

    chromium_binary()
    recording = demo_recording(repo_root)
    if recording is None:
        pytest.skip("no bundled demo recording")
    out = tmp_path / "shots" / "side.png"
    capture = tmp_path / "replay.posestream"
    assert main(["--model", str(tiny_model_path), "--seconds", "1", "--view", "side", "--size", "800x600",
                 "--keep-capture", str(capture), "-o", str(out)]) == 0
    image = np.asarray(Image.open(out).convert("RGB"))
    assert image.shape == (600, 800, 3)
    assert body_pixels(image).sum() > 1000, "the body is drawn"
    from prosip.clients.posestream import read_capture

    assert len(read_capture(capture).poses) == 60
