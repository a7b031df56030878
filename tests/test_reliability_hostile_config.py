"""Hostile settings, calibrations, model contracts and web pages (issue 15): one line naming the file and
the field, exit 2; the viewer serves only its own page on loopback names."""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import json
import logging
import os
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from prosip.calibration.tpose import Calibration
from prosip.contract import ModelContract
from prosip.daemon.config import DaemonConfig, DeviceConfig, load_config_file, validate
from prosip.errors import ProsipError
from prosip.skeleton import SENSOR_SITES
from prosip.tools.soak import console_script, free_tcp_endpoint


def _one_line(err: pytest.ExceptionInfo, *needles: str) -> str:
    message = str(err.value)
    assert "\n" not in message and isinstance(err.value, ProsipError), message
    assert err.value.exit_code == 2
    for needle in needles:
        assert needle in message, message
    return message


# --- config -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("text", "field"), [
    ("body_height = inf\n", "body_height"),
    ("body_height = 0\n", "body_height"),
    ("body_height = -1.7\n", "body_height"),
    ("body_height = 1e300\n", "body_height"),
    ("[calibration]\ncapture_seconds = inf\n", "calibration.capture_seconds"),
    ("[calibration]\ncapture_seconds = nan\n", "calibration.capture_seconds"),
    ("[assembler]\nfps = inf\n", "assembler.fps"),
    ("[assembler]\nlate_tolerance_ms = 1e308\n", "assembler.late_tolerance_ms"),
    ("[publisher]\nstatus_interval = inf\n", "publisher.status_interval"),
    ("[publisher]\nwait_subscriber = -1\n", "publisher.wait_subscriber"),
    ("[publisher]\nsndhwm = 99999999999\n", "publisher.sndhwm"),
    ('[publisher]\nendpoint = "tcp://127.0.0.1:99999"\n', "port '99999'"),
    ('[publisher]\nendpoint = "tcp://127.0.0.1:0x10"\n', "publisher.endpoint"),
    ('[[devices]]\nspec = "replay:x"\n[devices.options]\nspeed = inf\n', "devices[0].options.speed"),
    ('[[devices]]\nspec = "mock"\n[devices.options]\na = {b = {c = {d = {e = {f = 1}}}}}\n', "nested too deeply"),
    ("a = " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply"),
])
def test_bad_config_values_name_the_file_and_the_field(tmp_path: Path, text: str, field: str) -> None:
    path = tmp_path / "prosipd.toml"
    path.write_text(text)
    with pytest.raises(ProsipError) as err:
        load_config_file(path)
    _one_line(err, str(path), field)


def test_config_that_never_ends_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ProsipError) as err:
        load_config_file("/dev/zero")
    _one_line(err, "/dev/zero", "larger than")


def test_unknown_device_option_is_named_with_the_config_file(tmp_path: Path, tiny_model_path: Path) -> None:
    from prosip.daemon.pipeline import Pipeline

    path = tmp_path / "prosipd.toml"
    path.write_text('[[devices]]\nspec = "mock"\n[devices.options]\ncolour = "red"\n')
    cfg = load_config_file(path)
    cfg.model = tiny_model_path
    with pytest.raises(ProsipError) as err:
        Pipeline(cfg)
    _one_line(err, str(path), "devices[0].options", "colour")
    cfg = DaemonConfig(devices=[DeviceConfig("replay:nowhere.prosiprec", options={"colour": 1})], model=tiny_model_path)
    with pytest.raises(ProsipError) as err:
        Pipeline(cfg)
    _one_line(err, "devices[0].options", "colour")


def test_a_config_accepted_before_is_still_accepted() -> None:
    cfg = DaemonConfig(devices=[DeviceConfig("mock")], body_height=1.8, capture_seconds=2.0,
                       endpoint="tcp://127.0.0.1:*")
    validate(cfg)
    validate(DaemonConfig(endpoint="ipc:///tmp/prosip.sock"))


# --- calibration ----------------------------------------------------------------------------------------
def _calibration_dict() -> dict:
    eye = np.eye(3).tolist()
    return {"format": "prosip-calibration", "version": 1, "method": "gravity_heading", "quality": {},
            "sensors": [{"slot": i, "site": site, "sensor_id": None, "r_mi": eye, "r_sb": eye,
                         "acc_offset": [0.0, 0.0, 0.0]} for i, site in enumerate(SENSOR_SITES)]}


def _edited(edit) -> dict:
    data = _calibration_dict()
    edit(data)
    return data


@pytest.mark.parametrize(("data", "field"), [
    (_edited(lambda d: d.update(quality=[1])), "field quality"),
    (_edited(lambda d: d.update(quality="good")), "field quality"),
    (_edited(lambda d: d["sensors"][0].update(r_mi=[["1", "0", "0"], ["0", "1", "0"], ["0", "0", "1"]])),
     "sensors[0].r_mi"),
    (_edited(lambda d: d["sensors"][1].update(acc_offset=["0", "0", "0"])), "sensors[1].acc_offset"),
    (_edited(lambda d: d["sensors"][2].update(acc_offset=[1e300, 0, 0])), "sensors[2].acc_offset"),
    (_edited(lambda d: d["sensors"][2].update(acc_offset=[True, 0, 0])), "sensors[2].acc_offset"),
    (_edited(lambda d: d["sensors"][3].update(slot=True)), "sensors[3].slot"),
    (_edited(lambda d: d.update(created=["x"])), "field created"),
])
def test_bad_calibration_fields_are_named(tmp_path: Path, data: dict, field: str) -> None:
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ProsipError) as err:
        Calibration.load(path)
    _one_line(err, str(path), field)


def test_calibration_that_nests_or_never_ends_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ProsipError) as err:
        Calibration.load(path)
    _one_line(err, str(path), "nested too deeply")
    with pytest.raises(ProsipError) as err:
        Calibration.load("/dev/zero")
    _one_line(err, "/dev/zero", "larger than")
    Calibration.load(_write(tmp_path / "good.json", _calibration_dict()))  # the valid one still loads


def _write(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data))
    return path


# --- model contracts --------------------------------------------------------------------------------------
POSE_CONTRACT_CASES = [
    ("fps", "60"), ("fps", 0), ("fps", float("inf")), ("fps", True), ("acc_scale", 0), ("acc_scale", -1.0),
    ("acc_scale", "30"), ("window_past", 1.5), ("window_future", -1), ("sensor_joints", "18,19"),
    ("output_time_index", "20"), ("model", [1]),
]
#: The translation stage's contract is read as strictly as the pose model's (a string fps was a TypeError).
TRANSLATION_CONTRACT_CASES = [
    ("fps", "60"), ("fps", 0), ("window_past", "20"), ("window_future", -1), ("acc_scale", 0),
    ("input_layout", ["x"]), ("sensor_sites", None), ("output_time_index", "3"), ("contact_name", 5),
    ("contact_rule", []),
]


@pytest.mark.parametrize(("kind", "field", "value"), [("pose", *case) for case in POSE_CONTRACT_CASES]
                         + [("translation", *case) for case in TRANSLATION_CONTRACT_CASES])
def test_bad_contract_fields_are_named(kind: str, field: str, value) -> None:
    from prosip.translation import TranslationContract

    contract = ModelContract if kind == "pose" else TranslationContract
    data = json.loads(contract().to_json())
    data[field] = value
    with pytest.raises(ProsipError) as err:
        contract.from_json(json.dumps(data), source="m.onnx")
    _one_line(err, "m.onnx", field)


# --- the same through the real programs: one line, exit 2, no traceback ------------------------------------
def _contract_model(tmp_path: Path, tiny: Path, field: str, value) -> Path:
    import onnx

    model = onnx.load(str(tiny))
    for prop in model.metadata_props:
        if prop.key == "prosip_contract":
            data = json.loads(prop.value)
            data[field] = value
            prop.value = json.dumps(data)
    out = tmp_path / f"contract_{field}.onnx"
    onnx.save(model, str(out))
    return out


def test_hostile_settings_through_the_real_daemon(tmp_path: Path, tiny_model_path: Path) -> None:
    height = tmp_path / "height.toml"
    height.write_text("body_height = inf\n")
    cal = _write(tmp_path / "quality.json", _edited(lambda d: d.update(quality=[1])))
    fps_model = _contract_model(tmp_path, tiny_model_path, "fps", "60")
    scale_model = _contract_model(tmp_path, tiny_model_path, "acc_scale", 0)
    tiny = str(tiny_model_path)
    cases = [  # (arguments, what the error line names)
        (["--config", "/dev/zero"], ["/dev/zero", "larger than"]),
        (["--config", str(height)], [str(height), "body_height"]),
        (["--calibration", str(cal), "--model", tiny], [str(cal), "quality"]),
        (["--model", str(fps_model)], [str(fps_model), "fps"]),
        (["--model", str(scale_model)], [str(scale_model), "acc_scale"]),
        (["--endpoint", "tcp://127.0.0.1:99999"], ["publisher.endpoint", "99999"]),
        (["--curve-clients", str(tmp_path)], ["--curve-clients", "--curve-secret-key"]),
    ]
    procs = []
    for args, _ in cases:
        endpoint = [] if "--endpoint" in args else ["--endpoint", free_tcp_endpoint()]
        procs.append(subprocess.Popen([console_script("prosipd"), "--device", "mock", *endpoint, *args],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      env={**os.environ, "PYTHONWARNINGS": "ignore"}))
    for (args, named), proc in zip(cases, procs, strict=True):
        try:
            _, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail(f"prosipd {args}: did not exit")
        errors = [line for line in err.splitlines() if line.startswith("prosipd: error:")]
        assert proc.returncode == 2 and len(errors) == 1 and "Traceback" not in err, f"{args}:\n{err}"
        assert all(n in errors[0] for n in named), f"{args}:\n{err}"


# --- CURVE ------------------------------------------------------------------------------------------------
def test_curve_without_a_client_folder_is_logged_and_keys_name_real_flags(tmp_path: Path, caplog) -> None:
    from prosip.daemon.publisher import Publisher
    from prosip.tools.keys import main as keys_main

    out = subprocess.run([console_script("prosip-keys"), "server", "-d", str(tmp_path)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "--curve-clients DIR" in out.stdout and "--curve-secret-key" in out.stdout
    assert keys_main is not None
    help_text = subprocess.run([console_script("prosipd"), "--help"], capture_output=True, text=True, timeout=60)
    assert "--curve-clients" in help_text.stdout and "--curve-secret-key" in help_text.stdout
    with caplog.at_level(logging.WARNING, logger="prosip.daemon.publisher"):
        pub = Publisher("tcp://127.0.0.1:*", curve_secret_key=tmp_path / "server.key_secret")
        pub.close()
    assert any("any client that knows this server's public key" in r.getMessage() for r in caplog.records)


# --- the viewer -------------------------------------------------------------------------------------------
class _Viewer:
    """run_viewer on a free loopback port in a background loop, with no messages."""

    def __init__(self, **kwargs) -> None:
        from prosip.clients.viewer import run_viewer

        self.url: str | None = None
        ready = threading.Event()

        async def nothing():
            await asyncio.Event().wait()
            yield  # pragma: no cover - never reached

        def on_ready(url: str) -> None:
            self.url = url
            ready.set()

        self._loop = asyncio.new_event_loop()
        self._task = self._loop.create_task(run_viewer("127.0.0.1", 0, nothing(), "test", on_ready, **kwargs))
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert ready.wait(10)
        self.port = int(self.url.rstrip("/").rsplit(":", 1)[1])

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        with contextlib.suppress(asyncio.CancelledError):
            self._loop.run_until_complete(self._task)

    def get(self, path: str, host: str | None = None) -> tuple[int, bytes]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=5)
        conn.putrequest("GET", path, skip_host=True)
        conn.putheader("Host", f"127.0.0.1:{self.port}" if host is None else host)
        conn.endheaders()
        resp = conn.getresponse()
        body = resp.read()
        conn.close()
        return resp.status, body

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._task.cancel)
        self._thread.join(5)


@pytest.fixture
def viewer():
    v = _Viewer()
    yield v
    v.close()


def test_viewer_http_answers_only_loopback_host_names(viewer: _Viewer) -> None:
    for host in (f"127.0.0.1:{viewer.port}", f"localhost:{viewer.port}", f"[::1]:{viewer.port}", "LOCALHOST"):
        status, body = viewer.get("/", host)
        assert status == 200 and b"app.js" in body, host
    for host in (f"evil.example:{viewer.port}", "attacker.test", f"127.0.0.1.evil.example:{viewer.port}", ""):
        status, body = viewer.get("/", host)
        assert status == 403 and b"forbidden" in body, host  # DNS rebinding gets nothing


def test_viewer_websocket_refuses_other_origins(viewer: _Viewer) -> None:
    ws_url = f"ws://127.0.0.1:{viewer.port}/ws"
    for origin in ("http://evil.example", f"http://evil.example:{viewer.port}", "null",
                   f"http://127.0.0.1:{viewer.port + 1}"):
        with pytest.raises(InvalidStatus, match="403"):
            connect(ws_url, origin=origin, open_timeout=5).close()
    for origin in (f"http://127.0.0.1:{viewer.port}", f"http://localhost:{viewer.port}", None):
        with connect(ws_url, origin=origin, open_timeout=5) as ws:  # the page itself, or a local program
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"


def test_viewer_allows_origins_and_hosts_the_user_configures() -> None:
    from prosip.clients.viewer import AccessPolicy

    v = _Viewer(policy=AccessPolicy(extra_hosts=("studio.local",), extra_origins=("http://studio.local:9000",)))
    try:
        assert v.get("/", "studio.local:9000")[0] == 200
        with connect(f"ws://127.0.0.1:{v.port}/ws", origin="http://studio.local:9000", open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "hello"
    finally:
        v.close()


def test_a_very_long_url_is_a_clean_error_not_a_traceback(viewer: _Viewer, caplog) -> None:
    with caplog.at_level(logging.DEBUG):
        status, _ = viewer.get("/" + "a" * 8000)
        assert status == 414
        status, _ = viewer.get("/" + "a" * 300)  # under the limit but longer than a file name may be
        assert status == 404
        assert viewer.get("/")[0] == 200  # still serving
    assert not [r for r in caplog.records if r.exc_info]


@pytest.mark.parametrize(("args", "problem"), [
    (["--host", "0.0.0.0"], "needs --allow-remote"),
    (["--host", "192.168.1.20"], "needs --allow-remote"),
    (["--port", "99999"], "not a TCP port"),
    (["--allow-origin", "evil.example"], "--allow-origin"),
])
def test_viewer_cli_refuses_exposure_without_opt_in(args: list[str], problem: str) -> None:
    res = subprocess.run([console_script("prosip-view"), *args], capture_output=True, text=True, timeout=60)
    errors = [line for line in res.stderr.splitlines() if line.startswith("prosip-view: error:")]
    assert res.returncode == 2 and len(errors) == 1 and problem in errors[0] and "Traceback" not in res.stderr
