"""Headless Chromium driven over the DevTools protocol: the viewer's screenshots and its browser tests.

The smallest client that does the job (a few JSON messages over the page's WebSocket): evaluate an
expression in the page, wait for one to become true, take a PNG screenshot. Needs a Chromium binary
(Debian: `apt-get install chromium`) and the `websockets` package (the viewer extra).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

from prosip.errors import ProsipError

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--remote-debugging-port=0", "--remote-allow-origins=*",
]  # fmt: skip


def find_chromium() -> str | None:
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class DevTools:
    """One page's DevTools session: call(method, **params) -> result."""

    def __init__(self, ws) -> None:
        self._ws = ws
        self._id = 0

    def call(self, method: str, timeout: float = 30.0, **params):
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            msg = json.loads(self._ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise ProsipError(f"chromium: {method}: {msg['error']}")
                return msg["result"]

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 30.0):
        """The expression's first truthy value, polled every 0.2 s; ProsipError after `timeout` s."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.2)
        raise ProsipError(f"chromium: the page never satisfied {expression} within {timeout:g} s; "
                          f"state: {self.evaluate('JSON.stringify(window.prosip)')}")

    def set_viewport(self, width: int, height: int) -> None:
        """The page's size in CSS pixels (the window's size includes headless Chromium's own bars)."""
        self.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)

    def click(self, selector: str) -> None:
        """A left click in the middle of the element, as a user's mouse would (through the input pipeline,
        hit testing included, not a script's element.click())."""
        box = self.evaluate(f"(() => {{ const r = document.querySelector({json.dumps(selector)})"
                            ".getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()")
        if not box:
            raise ProsipError(f"chromium: no element {selector} on the page")
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=box[0], y=box[1], button="left", clickCount=1)

    def screenshot_png(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])


def start_chromium(url: str, profile: Path, window: tuple[int, int] = (1000, 700),
                   binary: str | None = None) -> tuple[subprocess.Popen, str]:
    """Chromium on `url` with its DevTools port open; returns the process and the page's DevTools URL."""
    binary = binary or find_chromium()
    if binary is None:
        raise ProsipError("chromium is not installed (Debian: apt-get install chromium)")
    proc = subprocess.Popen([binary, *CHROMIUM_FLAGS, f"--window-size={window[0]},{window[1]}",
                             f"--user-data-dir={profile}", url], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    port_file = profile / "DevToolsActivePort"
    deadline = time.monotonic() + 60
    while not port_file.is_file() or len(port_file.read_text().split()) < 2:
        if proc.poll() is not None or time.monotonic() > deadline:
            stop(proc)
            raise ProsipError("chromium did not open its DevTools port")
        time.sleep(0.1)
    port = int(port_file.read_text().split()[0])
    while True:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list") as resp:
            pages = [t for t in json.load(resp) if t["type"] == "page" and t["url"].startswith(url)]
        if pages or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    if not pages:
        stop(proc)
        raise ProsipError(f"chromium has no page for {url}")
    return proc, pages[0]["webSocketDebuggerUrl"]


def stop(proc: subprocess.Popen) -> None:
    """Stops the browser and every helper it started (its own process group): the renderer, GPU and
    crash-handler processes outlive the main one and keep writing into the profile."""
    def signal_group(sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)

    signal_group(signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=10)
    signal_group(signal.SIGKILL)
    proc.wait()


def remove_profile(profile: Path, attempts: int = 20) -> None:
    """Deletes a temporary profile, retrying while a dying helper still writes into it."""
    for _ in range(attempts - 1):
        try:
            shutil.rmtree(profile)
            return
        except FileNotFoundError:
            return
        except OSError:
            time.sleep(0.1)
    shutil.rmtree(profile, ignore_errors=True)


@contextlib.contextmanager
def open_page(url: str, profile: Path | None = None, window: tuple[int, int] = (1000, 700)) -> Iterator[DevTools]:
    """Headless Chromium showing `url`, as a DevTools session; the browser stops on exit.

    `profile`: Chromium's user-data directory (a temporary one when None).
    """
    try:
        from websockets.sync.client import connect
    except ImportError:
        raise ProsipError("driving Chromium needs the websockets package (pip install 'prosip[viewer]')") from None
    with contextlib.ExitStack() as stack:
        if profile is None:
            profile = Path(tempfile.mkdtemp(prefix="prosip-chromium-"))
            stack.callback(remove_profile, profile)
        proc, devtools_url = start_chromium(url, profile, window)
        stack.callback(stop, proc)
        with connect(devtools_url, max_size=None, open_timeout=20) as ws:
            yield DevTools(ws)
