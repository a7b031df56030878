"""Faults: a silent sensor, an unplugged device, odd clocks and bad files never end a session badly.

Real parts: the daemon pipeline with ONNX Runtime and a ZeroMQ subscriber, recordings replayed through
`replay:FILE`, the hub protocol over a real pty (behind a symlink, as udev's /dev/serial/by-id links are),
and the real `prosipd` / `prosip-replay` processes for the start-up errors.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from prosip.calibration.tpose import Calibration
from prosip.daemon.assembler import FrameAssembler
from prosip.daemon.config import DaemonConfig, DeviceConfig
from prosip.daemon.pipeline import Pipeline
from prosip.drivers.hub import HubProtocol, HubReading, encode_frame
from prosip.drivers.mock import MockDevice
from prosip.skeleton import FPS, NUM_SENSORS
from prosip.tools.hub_sim import mock_frames
from prosip.tools.soak import PoseCollector, console_script, free_tcp_endpoint, write_mock_recording
from prosip.types import Sample

SILENT_SLOT = 2
SILENT_FRAMES = range(300, 420)  # 2 s at 60 Hz


def run_replay(path: Path, model: Path, timeout: float = 60.0) -> tuple[PoseCollector, Pipeline]:
    """The real pipeline on a recording (fast), every message collected by a real SUB socket."""
    cfg = DaemonConfig(devices=[DeviceConfig(f"replay:{path}", options={"speed": 0})], model=model,
                       endpoint=free_tcp_endpoint(), sndhwm=100_000, wait_subscriber=10.0)
    pipeline = Pipeline(cfg)
    collector = PoseCollector(pipeline.open_sockets().bound_endpoint, keep_payloads=True)
    errors: list[BaseException] = []

    def target() -> None:
        try:
            pipeline.run()
        except BaseException as exc:  # re-raised below
            errors.append(exc)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout)
    pipeline.stop()
    thread.join(5)
    collector.wait_for(lambda c: c.statuses and c.statuses[-1].get("state") == "ended", 3.0)
    collector.close()
    if errors:
        raise errors[0]
    return collector, pipeline


# --- one sensor silent for 2 s ------------------------------------------------------------------------
def test_silent_sensor_is_held_and_flagged_stale_then_recovers(tmp_path: Path, tiny_model_path: Path) -> None:
    frames = 600
    rec = tmp_path / "silent.prosiprec"
    write_mock_recording(rec, frames, drop=lambda k, slot: slot == SILENT_SLOT and k in SILENT_FRAMES)
    got, pipeline = run_replay(rec, tiny_model_path)
    assert pipeline.ended and len(got.seqs) == frames and got.seqs == list(range(frames))  # pose keeps publishing
    assert np.allclose(np.diff(got.times), 1 / FPS, atol=1e-6)
    stale = np.array(got.stale)
    silent = stale[:, SILENT_SLOT]
    # flagged stale while silent (the tick right after the last sample may still interpolate on it) ...
    assert silent[SILENT_FRAMES.start + 1 : SILENT_FRAMES.stop].all()
    # ... and fresh again as soon as it is back; the other sensors are never stale
    assert not silent[: SILENT_FRAMES.start].any() and not silent[SILENT_FRAMES.stop :].any()
    assert not np.delete(stale, SILENT_SLOT, axis=1).any()
    sensor = got.statuses[-1]["sensors"][SILENT_SLOT]
    assert 118 <= sensor["stale_frames"] <= 120 and sensor["samples"] == frames - len(SILENT_FRAMES)


def test_absurd_samples_in_a_replayed_recording_never_reach_the_model(tmp_path: Path, tiny_model_path: Path) -> None:
    """Sources without a parser (replay) are checked again by the assembler: NaN/Inf/non-unit samples are
    rejected and counted, the slot is held for those ticks, every pose stays finite."""
    from dataclasses import replace

    from prosip.recording import RecordingWriter
    from prosip.tools.soak import mock_calibration_dict

    device = MockDevice(fast=True, loop=True)
    rec = tmp_path / "absurd.prosiprec"
    bad = {100: {"quat": np.array([np.nan, 0, 0, 0])}, 101: {"acc": np.array([np.inf, 0, 0])},
           102: {"quat": np.array([3.0, 0, 0, 0])}}
    with RecordingWriter(rec, {}) as w:
        w.write_calibration(mock_calibration_dict(device))
        for k in range(300):
            for sample in device.frame_samples(k, 1000 + k / FPS):
                w.write_sample(replace(sample, **bad[k]) if k in bad and sample.site == 1 else sample)
    got, _ = run_replay(rec, tiny_model_path)
    assert len(got.seqs) == 300
    assert all(np.all(np.isfinite(p["pose"])) and np.all(np.isfinite(p["joints"])) for p in got.payloads)
    assert got.statuses[-1]["sensors"][1]["rejected"] == 3
    assert not any(p["stale"][1] for p in got.payloads[:100]) and not any(p["stale"][1] for p in got.payloads[104:])


def test_a_silent_slot_is_held_not_extrapolated() -> None:
    """The value of a stale slot is exactly its last sample (held), never a guess beyond it."""
    device = MockDevice(fast=True, loop=True, analytic=True)
    asm = FrameAssembler()
    out = []
    for k in range(120):
        for s in device.frame_samples(k, 1000 + k / FPS):
            if not (s.site == 0 and k >= 60):
                out += asm.add(s)
    last = device.frame_samples(59, 0)[0]
    held = [f for f in out if f.stale[0]]
    assert len(held) >= 55
    for f in held:
        assert np.array_equal(f.quat[0], last.quat) and np.array_equal(f.acc[0], last.acc)


# --- clock oddities -----------------------------------------------------------------------------------
def _hub_stream(t_us: list[int], seqs: list[int] | None = None) -> list[bytes]:
    device = MockDevice(fast=True, loop=True, analytic=True)
    out = []
    for k, t in enumerate(t_us):
        quat, acc, gyro = device.raw_frame(k)
        readings = [HubReading(quat[i], acc[i], gyro[i]) for i in range(NUM_SENSORS)]
        out.append(encode_frame(k if seqs is None else seqs[k], t & 0xFFFFFFFF, readings))
    return out


def _assemble(frames: list[bytes]) -> tuple[list, HubProtocol, FrameAssembler]:
    proto, asm = HubProtocol(), FrameAssembler()
    out = []
    for k, data in enumerate(frames):
        for s in proto.feed(data, 1000 + k / FPS):
            out += asm.add(s)
    return out, proto, asm


def test_device_clock_wrapping_is_unwrapped() -> None:
    start = 2**32 - 500_000  # the µs counter wraps 0.5 s in
    out, proto, asm = _assemble(_hub_stream([start + round(k * 1e6 / FPS) for k in range(180)]))
    assert len(out) >= 178 and asm.resyncs == 0 and proto.stats.clock_resets == 0
    assert [f.index for f in out] == list(range(len(out)))
    assert np.allclose(np.diff([f.time for f in out]), 1 / FPS, atol=1e-6)


def test_device_clock_jump_resynchronises_and_keeps_streaming() -> None:
    times = [round(k * 1e6 / FPS) for k in range(120)] + [10_000_000 + round(k * 1e6 / FPS) for k in range(120)]
    out, proto, asm = _assemble(_hub_stream(times))
    assert asm.resyncs == 1 and len(out) >= 236
    assert [f.index for f in out] == list(range(len(out)))  # frame numbers go on without a hole
    assert not any(f.stale.any() for f in out[2:-2])


def test_repeated_and_backward_device_times_are_counted_not_fatal() -> None:
    times = [round(k * 1e6 / FPS) for k in range(60)]
    times = times[:30] + [times[29]] * 3 + times[30:]  # a timestamp repeated (same frame re-sent)
    times += [0] + [round(k * 1e6 / FPS) for k in range(1, 60)]  # the hub rebooted: its clock restarts
    seqs = list(range(len(times)))
    out, proto, asm = _assemble(_hub_stream(times, seqs))
    assert proto.stats.clock_resets == 1
    assert asm.dropped.sum() >= 3 * NUM_SENSORS  # duplicates dropped and counted
    assert len(out) >= 115 and [f.index for f in out] == list(range(len(out)))
    assert np.all(np.diff([f.time for f in out]) > 0)


def test_host_time_hiccups_keep_the_aligned_grid() -> None:
    """Several devices (aligned clock): a 300 ms host stall, then a burst, does not break the 60 Hz grid."""
    device = MockDevice(fast=True, loop=True, analytic=True)
    asm = FrameAssembler(clock="aligned")
    out = []
    for k in range(600):
        host = 1000 + k / FPS + 0.002
        if 300 <= k < 318:
            host = 1000 + 318 / FPS  # the OS delivered nothing for 300 ms, then everything at once
        for s in device.frame_samples(k, host):
            s = Sample(s.sensor_id, s.site, 50 + k / FPS, host, s.quat, s.acc, s.acc_frame, s.acc_includes_gravity)
            out += asm.add(s, device=s.site)  # six one-sensor devices
    times = np.array([f.time for f in out])
    assert len(out) >= 590 and np.all(np.diff(times) > 0) and asm.resyncs == 0
    assert np.allclose(np.diff(times), 1 / FPS, atol=1e-6)


def test_clock_jump_in_a_replay_keeps_every_pose(tmp_path: Path, tiny_model_path: Path) -> None:
    """Through the real pipeline: the device clock jumps 10 s forward, then repeats a timestamp."""
    frames = 480

    def clock(k: int) -> float:
        k = k - 1 if k == 400 else k  # frame 400 repeats frame 399's timestamp (its samples are dropped)
        return k / FPS + (10.0 if k >= 240 else 0.0)

    rec = tmp_path / "jump.prosiprec"
    write_mock_recording(rec, frames, device_time=clock)
    got, pipeline = run_replay(rec, tiny_model_path)
    assert pipeline.ended and got.seqs == list(range(len(got.seqs)))  # pose stream without a hole
    assert len(got.seqs) == frames  # every tick gets its pose; the repeated sample is dropped, its tick interpolated
    status = got.statuses[-1]
    assert status["assembler"]["resyncs"] == 1
    assert sum(s["dropped"] for s in status["sensors"]) == NUM_SENSORS


def test_host_hiccup_without_a_device_clock_keeps_streaming() -> None:
    """SlimeVR has no device clock (arrival time is its clock): a 300 ms USB stall, then a burst, then normal."""
    from prosip.drivers import slimevr

    proto, asm = slimevr.SlimeVrHidProtocol(trackers={str(i): i for i in range(NUM_SENSORS)}), FrameAssembler()
    device = MockDevice(fast=True, loop=True, analytic=True)
    out = []
    for k in range(300):
        host = 1000 + k / FPS if not 120 <= k < 138 else 1000 + 138 / FPS  # stalled, then all at once
        quat, _, _ = device.raw_frame(k)
        for first in (0, 4):
            report = b"".join(slimevr.full_record(i, quat[i], np.array([0.0, 0.0, 0.1])) if i < NUM_SENSORS
                              else slimevr.registration_record(i, 0) for i in range(first, first + 4))
            for s in proto.feed(report, host):
                out += asm.add(s)
    times = np.array([f.time for f in out])
    assert len(out) >= 280 and np.all(np.diff(times) > 0) and asm.resyncs == 0
    assert [f.index for f in out] == list(range(len(out)))
    stale = np.array([f.stale.any() for f in out])
    assert stale.sum() <= 20  # only the ticks inside the stall are held


# --- device unplugged and plugged back --------------------------------------------------------------
class PluggableHub:
    """A hub on a pty behind a symlink; `unplug` closes the pty and removes the link, `plug` makes a new one."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.frames = mock_frames(loop=True)
        self.master = self.slave = -1
        self.plugged = threading.Event()
        self.sent = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.plug()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def plug(self) -> None:
        with self._lock:
            self.master, self.slave = os.openpty()
            tty.setraw(self.slave)
            os.set_blocking(self.master, False)
            self.link.unlink(missing_ok=True)
            self.link.symlink_to(os.ttyname(self.slave))
            self.plugged.set()

    def unplug(self) -> None:
        with self._lock:
            self.plugged.clear()
            self.link.unlink(missing_ok=True)
            for fd in (self.master, self.slave):
                os.close(fd)

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += 1 / FPS
            frame = next(self.frames)
            self.sent += 1
            if self.sent % 50 == 0:  # a glitching cable: garbage and a corrupted frame now and then
                frame = b"\x13\x37\xff" + frame[:20] + bytes([frame[20] ^ 0x40]) + frame[21:]
            with self._lock:
                if self.plugged.is_set():
                    with contextlib.suppress(BlockingIOError, OSError):  # nobody reading: bytes lost, as on a line
                        os.write(self.master, frame)
            time.sleep(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        if self.plugged.is_set():
            self.unplug()


def _hub_calibration(path: Path) -> None:
    truth = MockDevice(fast=True).truth  # mock_frames() streams MockDevice(seed=0)'s raw readings
    Calibration(r_mi=np.broadcast_to(truth.R_MI, (6, 3, 3)), r_sb=truth.R_SB, acc_offset=np.zeros((6, 3)),
                sensor_ids=[f"hub:{i}" for i in range(6)]).save(path)


def test_unplugged_device_is_reopened_with_backoff_and_reported(tmp_path: Path, tiny_model_path: Path) -> None:
    link = tmp_path / "serial-by-id-hub"
    cal = tmp_path / "cal.json"
    _hub_calibration(cal)
    hub = PluggableHub(link)
    endpoint = free_tcp_endpoint()
    collector = PoseCollector(endpoint)
    proc = subprocess.Popen([console_script("prosipd"), "--device", str(link), "--model", str(tiny_model_path),
                             "--calibration", str(cal), "--endpoint", endpoint],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert collector.wait_for(lambda c: len(c.seqs) > 60, 30), "no poses before the unplug"
        hub.unplug()
        assert collector.wait_for(lambda c: any(not s["devices"][0]["connected"] for s in c.statuses), 10)
        poses_unplugged = len(collector.seqs)
        time.sleep(1.5)
        assert proc.poll() is None, "the daemon died when its device vanished"
        hub.plug()
        assert collector.wait_for(lambda c: len(c.seqs) > poses_unplugged + 60, 20), "no poses after the replug"
        assert collector.wait_for(lambda c: c.statuses[-1]["devices"][0]["reconnects"] >= 1
                                  and c.statuses[-1]["devices"][0]["connected"], 5)
        counters = collector.statuses[-1]["devices"][0]["device"]  # the parser's error counters, in status
        assert counters["checksum_errors"] + counters["framing_errors"] >= 1 and counters["bytes_skipped"] > 0
        seen_down = [s["devices"][0] for s in collector.statuses if not s["devices"][0]["connected"]]
        assert seen_down and re.search("disconnected|No such file", seen_down[-1]["last_error"] or "")
    finally:
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=20)
        collector.close()
        hub.close()
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr
    assert re.search(r"device .* lost", stderr)
    # the vanished path is waited for with one line (hot-plug), and its return is noticed
    assert len(re.findall(r"does not exist; waiting for it to be plugged in", stderr)) == 1
    assert re.search(r"serial-by-id-hub appeared", stderr)
    assert "reopened (reconnect 1)" in stderr
    assert collector.gaps() == 0  # the stream's seq has no holes: poses simply paused while unplugged


# --- bad files at start -----------------------------------------------------------------------------------
def _write_models(tmp: Path, tiny: Path) -> dict[str, Path]:
    import onnx
    from onnx import TensorProto, helper

    files = {}
    files["truncated"] = tmp / "truncated.onnx"
    files["truncated"].write_bytes(tiny.read_bytes()[:5000])
    files["foreign"] = tmp / "foreign.onnx"
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    # stamped with the exporter's opset and IR version: a newer onnx package's defaults can be ahead of what the
    # installed ONNX Runtime loads, and this file must be a loadable model that is not a prosip export
    foreign = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    foreign.ir_version = 8
    onnx.save(foreign, files["foreign"])
    files["fps"] = tmp / "fps100.onnx"
    model = onnx.load(tiny)
    for prop in model.metadata_props:
        if prop.key.startswith("prosip"):
            prop.value = re.sub(r'"fps":\s*[0-9.]+', '"fps": 100.0', prop.value)
    onnx.save(model, files["fps"])
    return files


def test_bad_files_at_start_one_line_no_traceback(tmp_path: Path, tiny_model_path: Path) -> None:
    models = _write_models(tmp_path, tiny_model_path)
    from prosip.models.export import build_tiny_onnx

    other_layout = tmp_path / "transpose72.onnx"
    build_tiny_onnx(other_layout, layout="transpose72", seed=0)
    expects_prosip60 = tmp_path / "prosip60.toml"
    expects_prosip60.write_text(f'[model]\npath = "{other_layout}"\ninput_layout = "prosip60"\n')
    garbage_cal = tmp_path / "garbage_cal.json"
    garbage_cal.write_bytes(b"\x00\xffnot json")
    bad_matrix = tmp_path / "bad_matrix.json"
    _hub_calibration(bad_matrix)
    data = json.loads(bad_matrix.read_text())
    data["sensors"][0]["r_sb"][0][0] = 7.0  # not a rotation any more
    bad_matrix.write_text(json.dumps(data))
    other_sensors = tmp_path / "other_sensors.json"
    _hub_calibration(other_sensors)  # made for hub:0..5, but the mock's sensors are mock:0..5
    cfg_dir = tmp_path / "config_is_a_dir.toml"
    cfg_dir.mkdir()
    cfg_binary = tmp_path / "binary.toml"
    cfg_binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    cfg_unknown = tmp_path / "unknown_key.toml"
    cfg_unknown.write_text("[publisher]\nendpiont = 'tcp://127.0.0.1:5555'\n")
    key = tmp_path / "broken.key_secret"
    key.write_text("not a certificate\n")
    cfg_key = tmp_path / "curve.toml"
    cfg_key.write_text(f'[publisher]\ncurve_secret_key = "{key}"\n')
    recording = tmp_path / "garbage.prosiprec"
    recording.write_bytes(b"PROSIPR?" + os.urandom(100))
    tiny = str(tiny_model_path)
    mock = ["--device", "mock"]
    cases = [  # (program, arguments, file named in the error, what the error says)
        ("prosipd", [*mock, "--model", str(models["truncated"])], models["truncated"], "not a loadable ONNX model"),
        ("prosipd", [*mock, "--model", str(models["foreign"])], models["foreign"], "no 'prosip"),
        ("prosipd", [*mock, "--model", str(models["fps"])], models["fps"], "100"),
        ("prosipd", [*mock, "--config", str(expects_prosip60)], other_layout, "layout"),
        ("prosipd", [*mock, "--model", str(tmp_path / "missing.onnx")], tmp_path / "missing.onnx", "not found"),
        ("prosipd", [*mock, "--model", tiny, "--calibration", str(garbage_cal)], garbage_cal, "calibration"),
        ("prosipd", [*mock, "--model", tiny, "--calibration", str(bad_matrix)], bad_matrix, "r_sb"),
        ("prosipd", [*mock, "--model", tiny, "--calibration", str(other_sensors)], other_sensors, "hub:0"),
        ("prosipd", [*mock, "--model", tiny, "--config", str(cfg_dir)], cfg_dir, "cannot read"),
        ("prosipd", [*mock, "--model", tiny, "--config", str(cfg_binary)], cfg_binary, "TOML"),
        ("prosipd", [*mock, "--model", tiny, "--config", str(cfg_unknown)], cfg_unknown, "endpiont"),
        ("prosipd", [*mock, "--model", tiny, "--config", str(cfg_key)], key, "CURVE"),
        ("prosip-replay", [str(recording), "--model", tiny], recording, "not a prosip recording"),
    ]
    procs = []
    for prog, args, _, _ in cases:  # all at once: start-up time is paid in parallel
        cmd = [console_script(prog), *args, "--endpoint", free_tcp_endpoint()]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      env={**os.environ, "PYTHONWARNINGS": "ignore"}))
    log_line = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ (INFO|WARNING) ")
    for (prog, args, named, problem), proc in zip(cases, procs, strict=True):
        try:
            out, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail(f"{prog} {args}: did not exit")
        where = f"{prog} {' '.join(args)}:\n{err}"
        assert proc.returncode not in (0, None), where
        assert "Traceback" not in err and "Traceback" not in out, where
        errors = [line for line in err.splitlines() if line.startswith(f"{prog}: error:")]
        assert len(errors) == 1, where
        assert str(named) in errors[0] and problem in errors[0], where
        assert all(line in errors or log_line.match(line) for line in err.splitlines()), where
