"""prosip-view's command buttons: page -> WebSocket -> viewer -> the daemon's command socket and back.

A real websocket client plays the page, a real ZeroMQ REP socket (msgpack, as prosip.daemon.control
answers) stands in for the daemon's command socket, and FakeDaemon publishes the pose stream beside it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import time

import msgpack
import numpy as np
import pytest
import zmq
from clients_support import FakeDaemon, free_tcp_endpoint, pose_message, wave_pose
from test_clients_viewer import ViewerThread, page
from websockets.sync.client import ClientConnection, connect

from prosip.clients.posestream import CurveKeys, capture
from prosip.clients.viewer import (
    NO_CONTROL,
    NO_DAEMON_CAPTURE,
    PAGE_COMMANDS,
    ControlTarget,
    build_parser,
    control_from_args,
    hello_message,
    launch,
    zmq_messages,
)


class FakeControl:
    """A REP socket standing in for the daemon's command socket: records each request and answers it with
    the next of `answers` (then ``{"ok": True, "command": NAME}``). `hold`: answer only once `release` is set."""

    def __init__(self, answers: list[dict] | None = None, hold: bool = False, curve_secret: bytes | None = None):
        self._ctx = zmq.Context()
        self._sock = self._ctx.socket(zmq.REP)
        self._sock.setsockopt(zmq.LINGER, 0)
        if curve_secret is not None:  # encrypted like prosipd with CURVE keys (any client key)
            self._sock.curve_secretkey = curve_secret
            self._sock.curve_publickey = zmq.curve_public(curve_secret)
            self._sock.curve_server = True
        self._sock.bind("tcp://127.0.0.1:*")
        self.endpoint = self._sock.getsockopt(zmq.LAST_ENDPOINT).decode()
        self.answers = list(answers or [])
        self.requests: list[dict] = []
        self.received = threading.Event()
        self.release = threading.Event()
        if not hold:
            self.release.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> FakeControl:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self.release.set()
        self._thread.join(timeout=5)
        self._sock.close()
        self._ctx.term()

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self._sock.poll(20):
                continue
            request = msgpack.unpackb(self._sock.recv(), raw=False)
            self.requests.append(request)
            self.received.set()
            self.release.wait()
            if self._stop.is_set():
                return
            answer = self.answers.pop(0) if self.answers else {"ok": True, "command": request.get("command")}
            self._sock.send(msgpack.packb(answer, use_bin_type=True))


@contextlib.contextmanager
def live_viewer(control: ControlTarget | None, **kwargs):
    """FakeDaemon's pose stream through a viewer whose page commands go to `control`."""
    with FakeDaemon() as daemon, ViewerThread(lambda: zmq_messages(daemon.endpoint), control=control,
                                              **kwargs) as viewer:
        yield viewer


@contextlib.contextmanager
def page_socket(url: str):
    """The page's WebSocket, its hello already read (as `.hello`)."""
    with connect(url.replace("http", "ws") + "ws", open_timeout=5) as ws:
        ws.hello = json.loads(ws.recv(timeout=5))  # type: ignore[attr-defined]
        assert ws.hello["type"] == "hello"  # type: ignore[attr-defined]
        yield ws


def command(ws: ClientConnection, name, **extra) -> None:
    ws.send(json.dumps({"type": "command", "command": name, **extra}))


def next_result(ws: ClientConnection, timeout_s: float = 5.0) -> dict:
    """The next command_result on `ws` (poses and status messages in between are skipped)."""
    deadline = time.monotonic() + timeout_s
    while True:
        msg = json.loads(ws.recv(timeout=max(deadline - time.monotonic(), 0.01)))
        if msg["type"] == "command_result":
            return msg


def types_of_next(ws: ClientConnection, count: int) -> list[str]:
    return [json.loads(ws.recv(timeout=5))["type"] for _ in range(count)]


def test_reset_is_forwarded_and_answered_to_that_page_only():
    refusal = {"ok": False, "command": "reset", "error": "no translation stage: nothing to reset"}
    with FakeControl(answers=[{"ok": True, "command": "reset"}, refusal]) as daemon, \
            live_viewer(ControlTarget(daemon.endpoint, timeout_s=2.0)) as viewer, \
            page_socket(viewer.url) as page, page_socket(viewer.url) as other:
        assert page.hello["control"] is True and page.hello["control_note"] is None
        command(page, "reset")
        assert next_result(page) == {"type": "command_result", "ok": True, "command": "reset"}
        assert daemon.requests == [{"command": "reset"}]
        assert "command_result" not in types_of_next(other, 15), "the answer goes to the page that asked"
        command(page, "reset")  # the daemon's refusal reaches the page as it is
        assert next_result(page) == {"type": "command_result", **refusal}
        assert types_of_next(page, 3) == ["pose"] * 3, "the stream goes on"


def test_calibrate_is_forwarded_with_its_answer():
    answer = {"ok": True, "command": "calibrate", "frames_needed": 120, "seconds": 2.0}
    with FakeControl(answers=[answer]) as daemon, live_viewer(ControlTarget(daemon.endpoint)) as viewer, \
            page_socket(viewer.url) as page:
        command(page, "calibrate")
        assert next_result(page) == {"type": "command_result", **answer}
    assert daemon.requests == [{"command": "calibrate"}]


def test_a_slow_daemon_does_not_stall_the_stream():
    """While the daemon holds its answer, poses keep reaching every page, the asking one included."""
    with FakeControl(hold=True) as daemon, live_viewer(ControlTarget(daemon.endpoint, timeout_s=5.0)) as viewer, \
            page_socket(viewer.url) as page, page_socket(viewer.url) as other:
        command(page, "calibrate")
        assert daemon.received.wait(5), "the command reached the daemon"
        assert types_of_next(other, 20).count("pose") >= 18
        assert types_of_next(page, 20).count("pose") >= 18
        assert not any(json.loads(m)["type"] == "command_result" for m in _drain(page))
        daemon.release.set()
        assert next_result(page) == {"type": "command_result", "ok": True, "command": "calibrate"}


def test_record_and_stop_recording_are_forwarded_without_the_pages_fields():
    """The page never names a recording (nor anything else): only the command reaches the daemon."""
    started = {"ok": True, "command": "record", "path": "/tmp/rec/prosip-20250101-120000.prosiprec"}
    closed = {"ok": True, "command": "stop_recording", "path": started["path"], "records": 1234}
    with FakeControl(answers=[started, closed]) as daemon, live_viewer(ControlTarget(daemon.endpoint)) as viewer, \
            page_socket(viewer.url) as page:
        page.send(json.dumps({"type": "command", "command": "record", "name": "../../etc/x"}))
        assert next_result(page) == {"type": "command_result", **started}
        page.send(json.dumps({"type": "command", "command": "stop_recording", "name": "x", "path": "/etc/passwd"}))
        assert next_result(page) == {"type": "command_result", **closed}
    assert daemon.requests == [{"command": "record"}, {"command": "stop_recording"}]


def _drain(ws: ClientConnection) -> list[str]:
    """The messages already waiting on `ws`."""
    out = []
    with contextlib.suppress(TimeoutError):
        while True:
            out.append(ws.recv(timeout=0))
    return out


def test_page_may_send_only_its_commands_and_odd_messages_are_ignored(caplog):
    caplog.set_level(logging.DEBUG, logger="prosip-view")
    with FakeControl() as daemon, live_viewer(ControlTarget(daemon.endpoint)) as viewer, \
            page_socket(viewer.url) as page:
        for name in ("status", "shutdown", 7, None):
            command(page, name)
            result = next_result(page)
            assert result["ok"] is False and result["command"] == (name if isinstance(name, str) else None)
            assert ", ".join(PAGE_COMMANDS) in result["error"]
        for odd in ("not json", b"\x00binary", "[1, 2]", '{"type": "hello"}', '{"command": "reset"}'):
            page.send(odd)
        command(page, "reset")  # the connection outlived them, and they never reached the daemon
        assert next_result(page) == {"type": "command_result", "ok": True, "command": "reset"}
    assert daemon.requests == [{"command": "reset"}], "refused commands are never forwarded"
    ignored = [r for r in caplog.records if "ignoring a page message" in r.getMessage()]
    assert len(ignored) == 5 and [r.levelno for r in ignored].count(logging.WARNING) == 1, "one warning, no flood"


def test_no_daemon_answers_ok_false_naming_the_endpoint_within_the_timeout():
    endpoint = free_tcp_endpoint()  # nobody listens there
    with live_viewer(ControlTarget(endpoint, timeout_s=0.3)) as viewer, page_socket(viewer.url) as page:
        for _ in range(2):  # and again: one unanswered request leaves nothing behind
            started = time.monotonic()
            command(page, "reset")
            result = next_result(page)
            elapsed = time.monotonic() - started
            assert result["ok"] is False and result["command"] == "reset"
            assert endpoint in result["error"] and "no answer" in result["error"], result
            assert 0.25 < elapsed < 10.0, elapsed  # the 0.3 s timeout, not forever (a busy host answers late)
        assert "pose" in types_of_next(page, 5)


def test_commands_use_the_streams_curve_keys():
    server_public, server_secret = zmq.curve_keypair()
    client_public, client_secret = zmq.curve_keypair()
    keys = CurveKeys(server_public, client_public, client_secret)
    with FakeControl(curve_secret=server_secret) as daemon, \
            live_viewer(ControlTarget(daemon.endpoint, keys, timeout_s=2.0)) as viewer, \
            page_socket(viewer.url) as page:
        command(page, "calibrate")
        assert next_result(page)["ok"] is True
    assert daemon.requests == [{"command": "calibrate"}]


def test_without_control_the_hello_says_so_and_commands_are_refused():
    assert hello_message("x")["control"] is False and hello_message("x")["control_note"] == NO_CONTROL
    with live_viewer(None, no_control="commands are off here") as viewer, page_socket(viewer.url) as page:
        assert page.hello["control"] is False and page.hello["control_note"] == "commands are off here"
        command(page, "calibrate")
        assert next_result(page) == {"type": "command_result", "ok": False, "command": "calibrate",
                                     "error": "commands are off here"}


def test_cli_control_endpoint_and_keys():
    parse = build_parser().parse_args
    target, _ = control_from_args(parse([]), None)
    assert target == ControlTarget("tcp://127.0.0.1:5556", None, 3.0)
    target, _ = control_from_args(parse(["--endpoint", "tcp://127.0.0.1:6000"]), None)
    assert target is not None and target.endpoint == "tcp://127.0.0.1:6001"
    keys = CurveKeys(b"s" * 40, b"p" * 40, b"c" * 40)
    target, _ = control_from_args(parse(["--control", "tcp://127.0.0.1:7000", "--control-timeout", "0.5"]), keys)
    assert target == ControlTarget("tcp://127.0.0.1:7000", keys, 0.5)
    assert control_from_args(parse(["--play", "x.posestream"]), None) == (None, NO_DAEMON_CAPTURE)
    target, why = control_from_args(parse(["--no-control"]), None)
    assert target is None and "--no-control" in why


def _launched(**kwargs):
    """`launch` on a free port, terminated on exit."""
    proc, url = launch(port=0, **kwargs)

    @contextlib.contextmanager
    def running():
        try:
            yield url
        finally:
            proc.terminate()
            proc.wait(timeout=10)

    return running()


def test_capture_file_mode_reports_control_false_and_refuses(tmp_path):
    path = tmp_path / "wave.posestream"
    with FakeDaemon() as daemon:
        assert capture(daemon.endpoint, path, frames=30) == 30
    with _launched(play=path) as url, page_socket(url) as page:
        assert page.hello["control"] is False and page.hello["control_note"] == NO_DAEMON_CAPTURE
        command(page, "reset")
        assert next_result(page) == {"type": "command_result", "ok": False, "command": "reset",
                                     "error": NO_DAEMON_CAPTURE}


def test_launch_passes_the_daemons_command_socket():
    """launch(control=...) (the demo passes the daemon's bound command socket): the buttons reach it."""
    with FakeDaemon() as stream, FakeControl() as daemon, \
            _launched(endpoint=stream.endpoint, control=daemon.endpoint) as url, page_socket(url) as page:
        assert page.hello["control"] is True
        command(page, "reset")
        assert next_result(page) == {"type": "command_result", "ok": True, "command": "reset"}
    assert daemon.requests == [{"command": "reset"}]


# --- the page's buttons in headless Chromium ----------------------------------------------------------------------


async def walking_poses():
    """The test motion at 60 Hz with a translation (the body walks along x), as the translation stage sends."""
    seq = 0
    while True:
        t = seq / 60.0
        yield "pose", pose_message(seq, t, wave_pose(t), trans=np.array([0.01 * (seq % 100), 0.0, 0.0]))
        seq += 1
        await asyncio.sleep(1 / 60.0)


BUTTONS = ("['reset', 'calibrate', 'record']"
           ".map(id => [document.getElementById(id).disabled, document.getElementById(id).title])")


@pytest.mark.slow
def test_buttons_in_headless_chromium(tmp_path):
    calibrating = {"ok": True, "command": "calibrate", "frames_needed": 120, "seconds": 2.0}
    with contextlib.ExitStack() as stack:
        daemon = stack.enter_context(FakeControl(answers=[{"ok": True, "command": "reset"}, calibrating]))
        walking = stack.enter_context(ViewerThread(walking_poses, control=ControlTarget(daemon.endpoint)))
        stream = stack.enter_context(FakeDaemon())  # no translation in its poses
        standing = stack.enter_context(ViewerThread(lambda: zmq_messages(stream.endpoint),
                                                    control=ControlTarget(daemon.endpoint)))
        playing = stack.enter_context(ViewerThread(lambda: zmq_messages(stream.endpoint),
                                                   no_control=NO_DAEMON_CAPTURE))
        tools = stack.enter_context(page(walking.url, tmp_path / "profile"))
        shown = "document.getElementById('command-result').textContent"
        tools.wait_for("window.prosip.frames > 5 && !document.getElementById('reset').disabled", timeout=60)
        tools.click("#reset")
        assert tools.wait_for(f"window.prosip.commandResult && {shown}", timeout=15) == \
            "reset: the body is back at the origin"
        tools.wait_for("!document.getElementById('calibrate').disabled", timeout=10)
        tools.click("#calibrate")
        assert tools.wait_for(f"{shown}.startsWith('calibrating') && {shown}", timeout=15) == \
            "calibrating: stand still in a T-pose for 2 s"
        assert tools.evaluate("window.prosip.errors") == []
        seen = {}
        for name, viewer in (("standing", standing), ("playing", playing)):
            tools.call("Page.navigate", url=viewer.url)
            tools.wait_for(f"location.href === {json.dumps(viewer.url)} && window.prosip && window.prosip.frames > 5",
                           timeout=60)
            seen[name] = tools.evaluate(BUTTONS)
    assert daemon.requests == [{"command": "reset"}, {"command": "calibrate"}]
    # no translation in the stream: nothing to reset, calibrate still on
    assert seen["standing"][0][0] is True and "no translation" in seen["standing"][0][1]
    assert seen["standing"][1][0] is False and seen["standing"][2][0] is False
    # a capture plays: all off, the reason as their tooltip
    assert seen["playing"] == [[True, NO_DAEMON_CAPTURE]] * 3


class ScriptedStatus:
    """Poses at 60 Hz plus, every 0.1 s, the status the test set last (`status`; None: no status yet)."""

    def __init__(self) -> None:
        self.status: dict | None = None

    async def messages(self):
        seq = 0
        while True:
            yield "pose", pose_message(seq, seq / 60.0, wave_pose(seq / 60.0))
            if seq % 6 == 0 and self.status is not None:
                yield "status", self.status
            seq += 1
            await asyncio.sleep(1 / 60.0)


def daemon_status(recording: dict | None = None, **calibration) -> dict:
    """The parts of prosipd's status the page's commands follow (calibrated, not recording, by default)."""
    cal = {"state": "calibrated", "from": "T-pose at start", "recalibrations": 0, "last_error": None,
           "capturing": None, **calibration}
    rec = {"active": False, "path": None, "records": None, "error": None, **(recording or {})}
    return {"state": "streaming", "calibration": cal, "recording": rec}


REC_PATH = "/tmp/rec/prosip-20250101-120000.prosiprec"
PANEL = ("(() => { const r = document.getElementById('record'), rec = document.getElementById('rec'); return "
         "[r.textContent, r.disabled, rec.hidden, getComputedStyle(rec).display !== 'none', rec.textContent, "
         "rec.title]; })()")


@pytest.mark.slow
def test_record_button_and_calibration_progress_in_headless_chromium(tmp_path):
    started = {"ok": True, "command": "record", "path": REC_PATH}
    closed = {"ok": True, "command": "stop_recording", "path": REC_PATH, "records": 1234}
    script = ScriptedStatus()
    script.status = daemon_status()
    shown = "document.getElementById('command-result').textContent"
    with FakeControl(answers=[started, closed]) as daemon, \
            ViewerThread(script.messages, control=ControlTarget(daemon.endpoint)) as viewer, \
            page(viewer.url, tmp_path / "profile") as tools:
        def panel_becomes(*expected) -> None:
            """Wait until the panel's first entries are `expected` (the status comes every 0.1 s)."""
            shown_now = f"JSON.stringify({PANEL}.slice(0, {len(expected)}))"
            want = json.dumps(list(expected), separators=(",", ":"), ensure_ascii=False)
            tools.wait_for(f"{shown_now} === {json.dumps(want)}", timeout=15)

        recording = ("Stop recording", False, False, True, "● REC")
        stopped = ("Record", False, True, False)

        tools.wait_for("window.prosip.frames > 5 && window.prosip.recording && "
                       "!document.getElementById('record').disabled", timeout=60)
        panel_becomes(*stopped)
        tools.click("#record")  # not recording: record, with no name
        assert tools.wait_for(f"window.prosip.commandResult && {shown}", timeout=15) == f"recording to {REC_PATH}"
        script.status = daemon_status({"active": True, "path": REC_PATH, "records": 300})
        panel_becomes(*recording, "recording to prosip-20250101-120000.prosiprec (300 records)")
        script.status = daemon_status()  # the label follows the status (here: stopped elsewhere)
        panel_becomes(*stopped)
        script.status = daemon_status({"active": True, "path": REC_PATH, "records": 900})
        panel_becomes(*recording, "recording to prosip-20250101-120000.prosiprec (900 records)")
        tools.click("#record")  # recording: stop_recording
        assert tools.wait_for(f"{shown}.includes('closed') && {shown}", timeout=15) == \
            "recording prosip-20250101-120000.prosiprec closed: 1234 records"
        script.status = daemon_status()
        panel_becomes(*stopped)
        assert daemon.requests == [{"command": "record"}, {"command": "stop_recording"}]

        progress = f"{shown}.startsWith('T-pose:') && {shown}"
        script.status = daemon_status(capturing={"frames": 30, "needed": 120})
        assert tools.wait_for(progress, timeout=15) == "T-pose: 30 / 120 frames — stand still"
        script.status = daemon_status(recalibrations=1)  # the capture ended with a new calibration
        assert tools.wait_for(f"{shown}.startsWith('calibrated') && {shown}", timeout=15) == \
            "calibrated (T-pose on command)"
        script.status = daemon_status(recalibrations=1, capturing={"frames": 60, "needed": 120})
        assert tools.wait_for(progress, timeout=15) == "T-pose: 60 / 120 frames — stand still"
        script.status = daemon_status(recalibrations=1, last_error="the sensors moved during the T-pose")
        assert tools.wait_for(f"{shown}.includes('moved') && {shown}", timeout=15) == \
            "T-pose refused: the sensors moved during the T-pose"
        script.status = {"state": "calibrating", "calibration": {"state": "capturing", "frames": 12, "needed": 120,
                                                                 "last_error": None}}  # at start-up
        assert tools.wait_for(f"{shown}.includes('12 /') && {shown}", timeout=15) == \
            "T-pose: 12 / 120 frames — stand still"
        script.status = daemon_status()  # the start T-pose taken: calibrated (no recalibration counted)
        assert tools.wait_for(f"{shown}.startsWith('calibrated') && {shown}", timeout=15) == \
            "calibrated (T-pose at start)"
        assert tools.evaluate("window.prosip.errors") == []
