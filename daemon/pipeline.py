"""The daemon's data flow: devices -> assembler -> calibration -> OnnxPoser -> publisher (+ recorder).

Threads: one reader per device (prosip.daemon.reader: opens it, reads Samples, reopens it with exponential
backoff when it vanishes) feeding one queue; the main loop does everything else in order, so the pipeline
is deterministic for a given sample sequence (a replay publishes identical poses every time).

What the daemon says about its sensors (docs/PROTOCOL.md, `state` in the status topic): poses start only
once every one of the six body sites has delivered a sample (`waiting for sensors` names the missing
ones); a site that delivers nothing for `stale_after` seconds while running is logged once and makes the
state `degraded`, no sample from any site makes it `stalled`. Status rates are measured on the host clock
between two status messages, so they fall to 0 in an outage.

Real time under load: each pass of the main loop takes everything queued, assembles it, and runs the
model only for frames that are not already `max_lag` behind real time while a newer frame waits
(paced sources only; a fast replay is never skipped, it waits for the pipeline instead). A skipped frame
still enters the window; the next pose carries the count (`skipped`), the status the total.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from prosip import skeleton
from prosip.calibration.tpose import Calibration, CalibrationError, calibrate_tpose, parse_axis, resolve_method
from prosip.control import control_endpoint_for
from prosip.daemon.assembler import FrameAssembler, SiteMapping
from prosip.daemon.config import DaemonConfig
from prosip.daemon.control import ControlServer
from prosip.daemon.publisher import EndpointError, Publisher, pose_payload, pose_payload_from_graph
from prosip.daemon.reader import END as _END
from prosip.daemon.reader import FAILED as _FAILED
from prosip.daemon.reader import DeviceReader, missing_path
from prosip.drivers.base import Device, open_device, split_spec
from prosip.errors import ContractError, DeviceError, InputFileError, ProsipError
from prosip.poser import OnnxPoser
from prosip.skeleton import NUM_SENSORS, SENSOR_SITES
from prosip.translation import FootLock, OnnxTranslator, RootFuser, default_translation_path
from prosip.types import Frame, PoseFrame, Sample, SampleFlag

log = logging.getLogger("prosip.daemon")

DEFAULT_MODEL_NAME = "default.onnx"
RECORDING_SUFFIX = ".prosiprec"
#: Reads (sample lists) queued between the device threads and the main loop. Bounded so that a source faster
#: than the pipeline (a replay --fast, or a pipeline that fell behind) waits instead of growing memory.
QUEUE_LIMIT = 256
COMMANDS_PER_PASS = 8  # requests answered per pass of the main loop (20 passes a second at least)


def default_model_path() -> Path:
    """The packaged model prosip.models/default.onnx (made by prosip-export)."""
    return Path(str(resources.files("prosip.models") / DEFAULT_MODEL_NAME))


def load_model(cfg: DaemonConfig) -> OnnxPoser:
    """Open the model and check its contract against the configuration (ContractError: exit 2)."""
    path = cfg.model or default_model_path()
    if not Path(path).is_file():
        hint = " (the default model is made by prosip-export; or pass --model)" if cfg.model is None else ""
        raise InputFileError(path, f"model file not found{hint}")
    poser = OnnxPoser(path, threads=cfg.threads)
    check_contract(poser, cfg)
    return poser


def check_contract(poser: OnnxPoser, cfg: DaemonConfig) -> None:
    c, src = poser.contract, str(poser.path)
    if abs(c.fps - cfg.fps) > 1e-6:
        raise ContractError(f"{src}: model runs at {c.fps} fps but the daemon is configured for {cfg.fps:g} Hz")
    window = (c.window_past, 1, c.window_future)
    if window != tuple(cfg.expect_window):
        raise ContractError(f"{src}: model window {list(window)} differs from the configured {list(cfg.expect_window)}")
    if cfg.expect_layout is not None and c.input_layout != cfg.expect_layout:
        raise ContractError(f"{src}: model input layout {c.input_layout!r} differs from the configured "
                            f"{cfg.expect_layout!r}")
    if list(c.sensor_sites) != list(skeleton.SENSOR_SITES) or list(c.sensor_joints) != list(skeleton.SENSOR_JOINTS):
        raise ContractError(f"{src}: model sensor order {c.sensor_sites} differs from the daemon's "
                            f"{list(skeleton.SENSOR_SITES)}")


def load_translation(cfg: DaemonConfig, poser: OnnxPoser) -> OnnxTranslator | None:
    """The translation stage's model: the configured one, else the packaged one beside the packaged pose model.

    None (the daemon streams root-relative poses) when disabled, or when a pose model of the user's own is
    run without --translation-model; the packaged pose models (default.onnx, commercial.onnx) get the packaged
    translation model. Its future (delay) must be the pose model's, so both output the same frame on every
    call; it may look further into the past.
    """
    if not cfg.translation_enabled:
        return None
    path = cfg.translation
    if path is None:
        packaged = default_translation_path()
        own_model = cfg.model is not None and Path(cfg.model).resolve().parent != packaged.resolve().parent
        if own_model or not packaged.is_file():
            return None
        path = packaged
    translator = OnnxTranslator(path, threads=cfg.threads)
    c = translator.contract
    if translator.delay != poser.delay:
        raise ContractError(f"{path}: translation model outputs the frame {translator.delay} frames before the newest, "
                            f"the pose model {poser.delay}: they cannot run in lockstep")
    if abs(c.fps - cfg.fps) > 1e-6:
        raise ContractError(f"{path}: translation model runs at {c.fps} fps but the daemon is configured for "
                            f"{cfg.fps:g} Hz")
    return translator


def recorded_calibration(path: Path) -> dict[str, Any] | None:
    """The first calibration stored in a recording (scans only up to it)."""
    from prosip.recording import iter_records

    for kind, item in iter_records(path):
        if kind == "calibration":
            return item
    return None


def heading_hint(device: Device) -> np.ndarray | None:
    """The pelvis sensor axis that points forward, when the source knows it.

    The mock simulator knows its own (random) mounting; a recording made by prosipd stores the axis its
    calibration used in the metadata (`heading_axis`). Real devices: None (configure `heading_axis`).
    """
    truth = getattr(device, "truth", None)
    r_sb = getattr(truth, "R_SB", None)
    if r_sb is not None:
        return np.asarray(r_sb)[skeleton.ROOT_SENSOR][:, 2]
    from prosip.drivers.replay import ReplayDevice

    if isinstance(device, ReplayDevice):
        from prosip.recording import iter_records

        _, meta = next(iter_records(device.path))
        axis = np.asarray(meta.get("heading_axis", []), dtype=np.float64)
        if axis.shape == (3,) and np.all(np.isfinite(axis)) and np.linalg.norm(axis) > 0:
            return axis / np.linalg.norm(axis)
    return None


def paced(device: Device) -> bool:
    """False for sources that run ahead of real time (mock --fast, replay --fast): never skip their frames."""
    if getattr(device, "fast", False):
        return False
    speed = getattr(device, "speed", None)
    return not (isinstance(speed, (int, float)) and speed <= 0)


@dataclass(slots=True)
class FrameTag:
    """What travels through the window with a frame, for the pose published `delay` frames later."""

    index: int
    time: float
    stale: np.ndarray  # (6,) bool
    flags: np.ndarray  # (6,) int: SampleFlag bits of each slot's newest sample (Xsens StatusWord)


class Pipeline:
    """Owns the devices, the stages and the sockets; `run()` until `stop()` or the sources end."""

    #: A site silent this long (s) while the others deliver makes the state `degraded` (all silent: `stalled`).
    stale_after = 0.5
    #: Missing sites are named this long (s) after the first sample, then every `missing_repeat` s.
    missing_grace = 1.0
    missing_repeat = 10.0

    def __init__(self, cfg: DaemonConfig, poser: OnnxPoser | None = None) -> None:
        from prosip.motion.body import builtin_body

        self.cfg = cfg
        self.poser = poser or load_model(cfg)
        self.window = self.poser.online_window()
        self.translator = load_translation(cfg, self.poser)
        self.translation = self.translator.stream() if self.translator is not None else None
        self.fuser = RootFuser(cfg.fps)
        self.foot_lock = FootLock(cfg.fps) if cfg.foot_lock else None
        self.foot_locked_poses = 0  # poses whose legs the foot lock bent
        self._reset_requested = False
        self.body = builtin_body(cfg.body_height)
        self.window.set_body(self.body.bone_offsets)
        self.devices = []
        for i, d in enumerate(cfg.devices):
            try:
                self.devices.append(open_device(d.spec, **d.options))
            except DeviceError as exc:
                where = f"devices[{i}].options" if d.options else f"devices[{i}]"
                raise DeviceError(f"{cfg.source}: {where}: {exc}") from None
        if not cfg.wait_for_devices:
            for d, device in zip(cfg.devices, self.devices, strict=True):
                path = missing_path(device)
                if path is not None:
                    raise DeviceError(f"device {d.spec}: {path} does not exist (plug it in; without --no-wait "
                                      "prosipd waits for it)")
        self.calibration: Calibration | None = None
        self.calibration_source = "none"
        self._load_calibration()
        heading = cfg.heading_axis
        hint = heading_hint(self.devices[0]) if heading is None else None
        self.heading_axis = parse_axis(heading) if heading is not None else (hint if hint is not None
                                                                             else parse_axis("+z"))
        # Trackers with a heading each (SlimeVR) need a per-sensor heading; refuse a method that cannot do it.
        independent = [d.name for d in self.devices if getattr(d, "independent_headings", False)]
        try:
            self.capture_method = resolve_method(cfg.calibration_method, independent)
        except CalibrationError:
            if self.calibration is None:
                raise  # a T-pose will be captured with a method that cannot calibrate these sensors
            self.capture_method = "per_sensor_heading"  # a calibration file is used: nothing is captured
        self.sensor_axes = {slot: parse_axis(text) for slot, text in cfg.sensor_axes.items()}
        clock = cfg.clock if cfg.clock != "auto" else ("device" if len(self.devices) == 1 else "aligned")
        device_sites = {i: d.site for i, d in enumerate(cfg.devices) if d.site is not None}
        sensor_sites = {k: v for d in cfg.devices for k, v in d.sensor_sites.items()}
        self.assembler = FrameAssembler(SiteMapping(device_sites, sensor_sites), fps=cfg.fps,
                                        late_tolerance=cfg.late_tolerance, clock=clock)
        self.queue: queue.Queue = queue.Queue(maxsize=QUEUE_LIMIT)
        self.stop_event = threading.Event()
        self.readers = [DeviceReader(i, d, dev, self.queue, self.stop_event)
                        for i, (d, dev) in enumerate(zip(cfg.devices, self.devices, strict=True))]
        self.publisher: Publisher | None = None
        self.control: ControlServer | None = None
        self.recorder = None
        self.recording_path: Path | None = None  # the recording being written, or the last one
        self.incomplete_recordings: list[tuple[Path, str]] = []  # every recording that stopped early, and why
        self.seq = 0
        self.state = "starting"
        self._capture: list[Frame] = []
        self._capture_needed = max(1, round(cfg.capture_seconds * cfg.fps))
        self.calibration_error: str | None = None
        self._recapture: list[Frame] | None = None  # a T-pose being captured on command (the `calibrate` command)
        self._new_calibration: Calibration | None = None  # captured; switched to at the end of the pass
        self.recalibrations = 0  # calibrations switched to while streaming (commands, or recorded ones replayed)
        # a replay's calibration records, applied where they are in the stream (per device: samples taken)
        self._taken = [0] * len(self.devices)
        self._marks = [getattr(dev, "calibration_marks", None) for dev in self.devices]
        self._ids_checked = False
        self._resyncs_seen = 0
        self._infer_ms_sum = 0.0
        self._infer_ms_max = 0.0
        self._latency_ms_max = 0.0
        self.nonfinite_dropped = 0  # poses with NaN/Inf that were not published
        self._last_arrival = math.nan
        self._started = time.monotonic()
        self.ended = False
        # sensor presence and freshness (host clock of the main loop)
        self._counts_seen = np.zeros(NUM_SENSORS, dtype=np.int64)
        self._slot_seen = np.full(NUM_SENSORS, -math.inf)  # when each slot last delivered
        self._flagged = np.zeros((NUM_SENSORS, 2), dtype=np.int64)  # samples filter-invalid / clipped per slot
        self._first_sample_at: float | None = None
        self._all_present = False
        self._missing_told: tuple[float, tuple[int, ...]] | None = None
        self._stale_slots: set[int] = set()
        self._conflicts_told: set[tuple[int, tuple[int, str]]] = set()  # (slot, refused source) logged
        self._stalled_since: float | None = None
        self._rate_mark = (time.monotonic(), np.zeros(NUM_SENSORS, dtype=np.int64))
        self._rates: list[float | None] = [None] * NUM_SENSORS
        # real time under load
        self.skip_allowed = cfg.skip_frames and all(paced(d) for d in self.devices)
        self.max_lag = 2.0 / cfg.fps  # s behind real time before a frame with a newer one waiting is skipped
        self._pending: list[Frame] = []
        self.skipped = 0
        self._skipped_since_pose = 0
        self._untranslated: list[np.ndarray | None] = []  # skipped frames' velocities, for the next root step

    # --- set-up -----------------------------------------------------------------------------------
    def _load_calibration(self) -> None:
        cfg = self.cfg
        if cfg.calibrate_on_start:
            return
        if cfg.calibration is not None:
            self.calibration = Calibration.load(cfg.calibration)
            self.calibration_source = str(cfg.calibration)
            return
        for d in cfg.devices:  # a recording carries the calibration it was made with
            scheme, address = split_spec(d.spec)
            if scheme == "replay":
                data = recorded_calibration(Path(address))
                if data is not None:
                    self.calibration = Calibration.from_dict(data, source=f"{address} (recorded calibration)")
                    self.calibration_source = f"recording {address}"
                    return

    def _start_recording(self, path: Path) -> None:
        from prosip.recording import RecordingWriter

        meta = {
            "created_by": "prosipd",
            "devices": [{"spec": d.spec, "site": d.site, "sites": d.sensor_sites} for d in self.cfg.devices],
            "fps": self.cfg.fps,
            "clock": self.assembler.clock,
            "model": self.poser.summary(),
            "translation": self.translator.summary() if self.translator is not None else None,
            "heading_axis": [float(v) for v in self.heading_axis],
        }
        self.recorder = RecordingWriter(path, meta)
        self.recording_path = path
        log.info("recording raw samples to %s", path)
        if self.calibration is not None:
            self._record(lambda r: r.write_calibration(self.calibration.to_dict()))

    @property
    def recording_error(self) -> str | None:
        """Why the last recording stopped early (None: it did not, or none was made)."""
        if self.incomplete_recordings and self.incomplete_recordings[-1][0] == self.recording_path:
            return self.incomplete_recordings[-1][1]
        return None

    def _record(self, action) -> None:
        if self.recorder is None:
            return
        try:
            action(self.recorder)
        except ProsipError as exc:  # RecordingError: disk full, path vanished — stop recording, keep streaming
            self.incomplete_recordings.append((self.recorder.path, str(exc)))
            log.error("recording stopped: %s", exc)
            with contextlib.suppress(ProsipError):
                self.recorder.close()
            self.recorder = None

    # --- per sample / per frame -------------------------------------------------------------------
    def _on_read(self, device: int, samples: list[Sample]) -> None:
        """One read of a device; a replay's calibration records take effect between the samples around them."""
        marks = self._marks[device]
        while marks:
            at, data = marks[0]
            cut = max(0, at - self._taken[device])
            if cut > len(samples):
                break
            self._on_samples(device, samples[:cut])
            samples = samples[cut:]
            self._process_pending()  # the frames before the record: with the calibration they were made with
            marks.popleft()
            self._apply_recorded_calibration(data)
        self._on_samples(device, samples)

    def _apply_recorded_calibration(self, data: dict[str, Any]) -> None:
        if self.cfg.calibration is not None or self.cfg.calibrate_on_start:
            return  # the user chose the calibration to replay with
        try:
            cal = Calibration.from_dict(data, source="a calibration recorded in the stream")
        except InputFileError as exc:
            log.warning("%s; keeping the calibration in use", exc)
            return
        if self.calibration is not None and self.calibration.calibrates_like(cal):
            return  # the calibration in use (a recording's first record, a looped replay's next pass)
        self._switch_calibration(cal, "recording (a calibration in the stream)")

    def _on_samples(self, device: int, samples: list[Sample]) -> None:
        """Record and assemble; the frames completed wait in `_pending` for `_process_pending`."""
        self._taken[device] += len(samples)
        for sample in samples:
            slot = self.assembler.slot_of(device, sample)
            if self.recorder is not None:
                rec = sample if slot < 0 or sample.site == slot else replace(sample, site=slot)
                self._record(lambda r, s=rec: r.write_sample(s))
            flags = sample.flags
            if flags and slot >= 0:
                self._flagged[slot] += (bool(flags & SampleFlag.FILTER_INVALID), bool(flags & SampleFlag.CLIPPED))
            frames = self.assembler.add(sample, device)
            if frames:
                self._pending.extend(frames)
        counts = self.assembler.samples
        changed = counts != self._counts_seen
        if changed.any():
            now = time.monotonic()
            self._slot_seen[changed] = now
            self._counts_seen = counts.copy()
            if self._first_sample_at is None:
                self._first_sample_at = now

    def _process_pending(self) -> None:
        """Run the frames assembled in this pass; behind real time, infer only the newest (skip the rest)."""
        frames, self._pending = self._pending, []
        last = len(frames) - 1
        for i, frame in enumerate(frames):
            infer = (i == last or not self.skip_allowed or not math.isfinite(frame.arrival)
                     or time.monotonic() - frame.arrival <= self.max_lag)
            self._on_frame(frame, infer)
        if self._new_calibration is not None:  # at the end of the pass, so that a replay switches where it did
            cal, self._new_calibration = self._new_calibration, None
            self._switch_calibration(cal, "T-pose on command")
            self._record(lambda r: r.write_calibration(cal.to_dict()))

    def _on_frame(self, frame: Frame, infer: bool = True) -> None:
        if not self._all_present:
            self._all_present = bool(np.all(self.assembler.samples > 0))
            if not self._all_present:
                return  # a site that never delivered is not a pose (the state names it)
            log.info("all six sites deliver; %s", "streaming poses" if self.calibration else "calibrating")
        if self.calibration is None:
            self._capture_frame(frame)
            return
        if not self._ids_checked and not frame.stale.any():
            self.calibration.check_sensor_ids(self.assembler.sensor_ids(), self.calibration_source)
            self._ids_checked = True
        if frame.epoch != self._resyncs_seen:  # the clock jumped before this frame (device reset, replay loop)
            self._resyncs_seen = frame.epoch
            self._restart_window()
        if self._recapture is not None:
            self._recapture_frame(frame)
        cal = self.calibration.apply(frame)
        tag = FrameTag(index=frame.index, time=cal.time, stale=cal.stale, flags=frame.flags)
        out = self.window.push(cal.ori, cal.acc, tag, infer=infer)
        # every frame enters the translation stage; a skipped one costs no inference there either (a streaming
        # graph steps its state anyway), and the root moves its frames' worth at the next pose (`_untranslated`)
        moved = self.translation.push(cal.ori, cal.acc, infer=infer) if self.translation is not None else None
        self._last_arrival = frame.arrival
        if out is not None:
            self._publish(out, frame.arrival, moved)
        elif not infer and self.window.pushed > self.window.delay:
            self.skipped += 1  # this frame's pose was skipped: the pipeline is behind real time
            self._skipped_since_pose += 1
            if self.translation is not None:
                self._untranslated.append(None if moved is None else moved.velocity)

    def _capture_frame(self, frame: Frame) -> None:
        if not self._capture:
            log.info("no calibration: stand still in a T-pose — capturing %.1f s", self._capture_needed / self.cfg.fps)
        self._capture.append(frame)
        if len(self._capture) < self._capture_needed:
            return
        frames, self._capture = self._capture, []
        try:
            cal = self._calibrate(frames, "prosipd T-pose at start")
        except CalibrationError as exc:
            self.calibration_error = str(exc)
            log.warning("calibration refused, trying again: %s", exc)
            return
        self.calibration = cal
        self.calibration_source = "T-pose at start"
        self.calibration_error = None
        self._ids_checked = True
        log.info("calibrated from a %d-frame T-pose; streaming poses", len(frames))
        self._record(lambda r: r.write_calibration(cal.to_dict()))

    def _calibrate(self, frames: list[Frame], source: str) -> Calibration:
        """A T-pose capture -> its calibration, with this daemon's method and axes (CalibrationError: refused)."""
        return calibrate_tpose(frames, method=self.capture_method, heading_axis=self.heading_axis,
                               sensor_axes=self.sensor_axes, sensor_ids=self.assembler.sensor_ids(), source=source)

    def _restart_window(self) -> None:
        """Finish the old stretch (its poses still owed) and start a fresh window; the root stays where it is."""
        self._flush_window()
        self.window.reset()
        if self.translation is not None:
            self.translation.reset()
            self.fuser.restart()
            self._untranslated.clear()  # a new stretch: no step from the old one's frames
            if self.foot_lock is not None:
                self.foot_lock.reset()

    def _recapture_frame(self, frame: Frame) -> None:
        """One frame of a T-pose captured on command; the poses go on with the calibration in use meanwhile."""
        assert self._recapture is not None
        self._recapture.append(frame)
        if len(self._recapture) < self._capture_needed:
            return
        frames, self._recapture = self._recapture, None
        try:
            self._new_calibration = self._calibrate(frames, "prosipd T-pose on command")
        except CalibrationError as exc:
            self.calibration_error = str(exc)
            log.warning("new T-pose refused, keeping the calibration in use: %s", exc)

    def _switch_calibration(self, cal: Calibration, source: str) -> None:
        """Stream on with another calibration: a fresh window, since the old frames were calibrated otherwise."""
        self._restart_window()
        self.calibration, self.calibration_source, self.calibration_error = cal, source, None
        self._ids_checked = True
        self.recalibrations += 1
        log.info("calibration switched (%s); streaming poses", source)

    # --- commands (prosip.control) ------------------------------------------------------------------
    def _serve_commands(self) -> None:
        """Answer every command waiting on the command socket; one that cannot be done now gets its reason."""
        if self.control is None:
            return
        for _ in range(COMMANDS_PER_PASS):  # a flood of requests must not hold up the frames
            if (request := self.control.take()) is None:
                break
            name = request["command"]
            try:
                answer = {"ok": True, "command": name, **self.command(name, request)}
            except ProsipError as exc:
                answer = {"ok": False, "command": name, "error": str(exc)}
            except Exception as exc:  # a bug in a command must not stop the stream, nor leave the client waiting
                log.exception("command %s failed", name)
                answer = {"ok": False, "command": name, "error": f"internal error ({type(exc).__name__}: {exc})"}
            self.control.reply(answer)

    def command(self, name: str, request: dict[str, Any] | None = None) -> dict[str, Any]:
        """Do one command of prosip.control.COMMANDS; a ProsipError says why it cannot be done now."""
        request = request or {}
        if name == "status":
            return {"status": self.status()}
        if name == "reset":
            if self.translator is None:
                raise ProsipError("no translation stage: the poses are root-relative, there is no position to reset")
            self.reset_translation()
            return {}
        if name == "calibrate":
            return self.request_calibration()
        if name == "record":
            return self.start_recording(request.get("name"))
        if name == "stop_recording":
            return self.stop_recording()
        raise ProsipError(f"unknown command {name!r}")

    def start_recording(self, name: Any = None) -> dict[str, Any]:
        """Record from now on into the recordings folder (the `record` command): `name` a plain file name
        (".prosiprec" added when it has no suffix), or none for a name from the date and time."""
        if self.recorder is not None:
            raise ProsipError(f"already recording to {self.recording_path} (stop_recording first)")
        folder = self.cfg.record_dir or Path.cwd()
        if not folder.is_dir():
            raise ProsipError(f"recording folder {folder} does not exist (recording.folder / --record-dir)")
        if name is None:
            name = time.strftime("prosip-%Y%m%d-%H%M%S") + RECORDING_SUFFIX
        if not isinstance(name, str) or not name or Path(name).name != name or name.startswith(".") or "\0" in name:
            raise ProsipError(f"recording name {str(name)[:60]!r} is not a plain file name (it is written into "
                              f"the recordings folder {folder})")
        path = folder / (name if Path(name).suffix else name + RECORDING_SUFFIX)
        self._start_recording(path)  # a RecordingError (an existing file, a read-only folder) is the answer
        return {"path": str(path)}

    def stop_recording(self) -> dict[str, Any]:
        """Close the recording being written (the `stop_recording` command); it stays a complete file."""
        if self.recorder is None:
            raise ProsipError("not recording" + (f" (the last recording, {self.recording_path}, stopped: "
                                                 f"{self.recording_error})" if self.recording_error else ""))
        records = self.recorder.records_written
        self._record(lambda r: r.close())
        self.recorder = None
        log.info("recording %s closed (%d records)", self.recording_path, records)
        return {"path": str(self.recording_path), "records": records}

    def request_calibration(self) -> dict[str, Any]:
        """Capture a new T-pose from the next frames and switch to it (the `calibrate` command)."""
        if not self._all_present:
            missing = [SENSOR_SITES[i] for i in range(NUM_SENSORS) if not self.assembler.samples[i]]
            raise ProsipError(f"waiting for sensors ({', '.join(missing) or 'no data yet'}): nothing to calibrate")
        if self.calibration is None:
            raise ProsipError("the start T-pose is being captured already: stand still in a T-pose")
        if self._recapture is not None:
            raise ProsipError(f"a T-pose is being captured already ({len(self._recapture)} of "
                              f"{self._capture_needed} frames)")
        self._recapture = []
        seconds = self._capture_needed / self.cfg.fps
        log.info("calibrate command: stand still in a T-pose — capturing %.1f s", seconds)
        return {"frames_needed": self._capture_needed, "seconds": round(seconds, 3)}

    def reset_translation(self) -> None:
        """Put the body back at the origin with the next pose (SIGUSR1; safe to call from a signal handler)."""
        self._reset_requested = True

    def _publish(self, out, arrival: float, moved=None) -> None:
        tag = out.tag
        graph = out.axis_angle is not None  # the graph did the local rotations, forward kinematics and axis-angle
        if graph:
            joints = np.asarray(out.joints, dtype=np.float64).reshape(-1, 3)
            finite = bool(np.isfinite(out.axis_angle).all() and np.isfinite(joints).all())
        else:  # an older model: the same in numpy
            _, joints = self.body.forward(out.local_rot)
            finite = bool(np.isfinite(out.local_rot).all() and np.isfinite(joints).all())
        if not finite:
            self.nonfinite_dropped += 1  # the last check on the hot path: a non-finite pose is never published
            if self.nonfinite_dropped in (1, 10, 100) or self.nonfinite_dropped % 1000 == 0:
                log.error("dropped a pose with non-finite values (%d so far; frame %d)", self.nonfinite_dropped,
                          tag.index)
            return
        root_pos = contact = None
        if moved is not None:  # the translation stage's estimate for the same frame (same window, same delay)
            if self._reset_requested:
                self._reset_requested = False
                self.fuser.reset()
                self._untranslated.clear()
                if self.foot_lock is not None:
                    self.foot_lock.reset()
                log.info("translation reset: the body is back at the origin")
            # the frames skipped since the last pose: the root moves by their mean velocity (the current one
            # for those a windowed translation graph did not run on), their number of frames
            known = [v for v in self._untranslated if v is not None] + [moved.velocity]
            velocity = moved.velocity if len(known) == 1 else np.mean(known, axis=0)
            root_pos = self.fuser.step(joints, moved.contact, velocity, frames=len(self._untranslated) + 1)
            self._untranslated.clear()
            contact = moved.contact
        local_rot, axis_angle, joints_out = out.local_rot, out.axis_angle, out.joints
        if self.foot_lock is not None and root_pos is not None:
            local_rot, joints, axis_angle, changed = self.foot_lock.step_with_axis_angle(
                local_rot, joints, axis_angle, root_pos, contact)
            if changed:
                self.foot_locked_poses += 1
                joints_out = joints.reshape(-1)
        if graph:
            payload = pose_payload_from_graph(self.seq, tag.time, axis_angle, joints_out, tag.stale,
                                              self.cfg.schema_version, root_pos, contact)
        else:
            pose = PoseFrame(seq=self.seq, time=tag.time, local_rot=local_rot, joints=joints, stale=tag.stale,
                             latency_ms=0.0, root_pos=root_pos, contact=contact)
            payload = pose_payload(pose, self.cfg.schema_version)
        payload["sensor_flags"] = tag.flags.tolist()
        payload["skipped"] = self._skipped_since_pose
        self._skipped_since_pose = 0
        # Added latency: newest sample's arrival -> this publish call. None when the arrival is not on
        # this host's clock (a fast replay runs on a virtual clock ahead of real time).
        latency = (time.monotonic() - arrival) * 1e3 if math.isfinite(arrival) else -1.0
        payload["latency_ms"] = round(latency, 4) if latency >= 0 else None
        assert self.publisher is not None
        self.publisher.publish_payload(payload)
        self.seq += 1
        self._infer_ms_sum += out.infer_ms
        self._infer_ms_max = max(self._infer_ms_max, out.infer_ms)
        if payload["latency_ms"] is not None:
            self._latency_ms_max = max(self._latency_ms_max, payload["latency_ms"])

    # --- what the sensors are doing -----------------------------------------------------------------
    def _report_conflicts(self) -> None:
        """One line per site and refused sensor: two sensors feeding one site is a set-up mistake."""
        for slot in np.flatnonzero(self.assembler.conflicts):
            pair = self.assembler.conflict(int(slot))
            if pair is None or (int(slot), pair[1]) in self._conflicts_told:
                continue
            self._conflicts_told.add((int(slot), pair[1]))
            (kept_dev, kept_id), (other_dev, other_id) = pair
            log.error("site %s gets samples from two sensors: %s (%s) and %s (%s); using the first, ignoring the "
                      "second (give each site one sensor: SITE= or [sites])", SENSOR_SITES[slot], kept_id,
                      self.devices[kept_dev].name, other_id, self.devices[other_dev].name)

    def _check_sensors(self, now: float) -> None:
        """Name missing sites, log sites going stale or coming back, and set the state accordingly."""
        if self.state == "ended":
            return
        self._report_conflicts()
        counts = self.assembler.samples
        if self._first_sample_at is None:
            self.state = "waiting for data"
            return
        if not self._all_present:
            missing = tuple(int(i) for i in np.flatnonzero(counts == 0))
            if missing:
                self.state = "waiting for sensors"
                told = self._missing_told
                due = now - self._first_sample_at >= self.missing_grace and (
                    told is None or told[1] != missing or now - told[0] >= self.missing_repeat)
                if due:
                    self._missing_told = (now, missing)
                    log.warning("waiting for sensors: no data from %s (%d of %d sites deliver); poses start when "
                                "all six do", ", ".join(SENSOR_SITES[i] for i in missing), NUM_SENSORS - len(missing),
                                NUM_SENSORS)
                return
        ages = now - self._slot_seen
        stale = {int(i) for i in np.flatnonzero(ages > self.stale_after)}
        if len(stale) == NUM_SENSORS:
            if self._stalled_since is None:
                self._stalled_since = now - float(ages.min())
                log.warning("stalled: no sample from any sensor for %.1f s", float(ages.min()))
            self.state = "stalled"
            return
        if self._stalled_since is not None:
            log.warning("data again after a %.1f s stall", now - self._stalled_since)
            self._stalled_since = None
        ids = self.assembler.sensor_ids()
        for slot in sorted(stale - self._stale_slots):
            log.warning("sensor %s (%s) stale: no sample for %.1f s", SENSOR_SITES[slot], ids[slot], ages[slot])
        for slot in sorted(self._stale_slots - stale):
            log.info("sensor %s (%s) delivers again", SENSOR_SITES[slot], ids[slot])
        self._stale_slots = stale
        if self.calibration is None:
            self.state = "calibrating"
        else:
            self.state = "degraded" if stale else "running"

    def _sensor_status(self, sensors: list[dict[str, Any]], now: float) -> list[dict[str, Any]]:
        """The assembler's per-sensor status with rates that decay in an outage, and ages.

        `rate_hz` is the device-timestamp rate while samples arrive, and the host-clock arrival rate once a
        site has been silent for `stale_after / 2` (so it falls to 0 in an outage instead of freezing)."""
        mark_time, mark_counts = self._rate_mark
        if now - mark_time >= 0.2:
            counts = self.assembler.samples.copy()
            self._rates = [round(float(c) / (now - mark_time), 1) for c in counts - mark_counts]
            self._rate_mark = (now, counts)
        for slot, entry in enumerate(sensors):
            device_rate = entry.get("rate_hz")  # smoothed from device timestamps: steady while data flow
            arrival_rate = self._rates[slot] if self.assembler.samples[slot] else None
            seen = self._slot_seen[slot]
            age = now - seen if math.isfinite(seen) else None
            flowing = age is not None and age < self.stale_after / 2
            entry["rate_hz"] = device_rate if flowing and device_rate is not None else arrival_rate
            entry["arrival_rate_hz"] = arrival_rate  # samples arrived per second since the previous status
            entry["age_s"] = round(age, 3) if age is not None else None
            entry["stale"] = slot in self._stale_slots or self.state == "stalled"
            entry["filter_invalid"] = int(self._flagged[slot, 0])
            entry["clipped"] = int(self._flagged[slot, 1])
        return sensors

    # --- status -----------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        now = time.monotonic()
        asm = self.assembler.status()
        cal: dict[str, Any]
        if self.calibration is not None:
            cal = {"state": "calibrated", "from": self.calibration_source, **self.calibration.summary(),
                   "recalibrations": self.recalibrations, "last_error": self.calibration_error,
                   "capturing": None if self._recapture is None else {"frames": len(self._recapture),
                                                                        "needed": self._capture_needed}}
        else:
            cal = {"state": "capturing", "frames": len(self._capture), "needed": self._capture_needed,
                   "last_error": self.calibration_error}
        rec = {"active": self.recorder is not None, "path": str(self.recording_path) if self.recording_path else None,
               "records": self.recorder.records_written if self.recorder is not None else None,
               "error": self.recording_error}
        return {
            "t": time.monotonic(),
            "uptime_s": round(time.monotonic() - self._started, 3),
            "state": self.state,
            "missing": [SENSOR_SITES[i] for i in range(NUM_SENSORS) if not self.assembler.samples[i]],
            "stale_sites": [SENSOR_SITES[i] for i in sorted(self._stale_slots)],
            "frames": asm["frames"],
            "poses": self.seq,
            "nonfinite_dropped": self.nonfinite_dropped,
            "skipped": self.skipped,
            "sensors": self._sensor_status(asm["sensors"], now),
            "assembler": {k: asm[k] for k in ("unmapped", "resyncs", "clock")},
            "devices": [r.status() for r in self.readers],
            # a streaming graph's fresh starts after more skipped frames than its ring holds (None: windowed)
            "model": {**self.poser.summary(), "stream_resyncs": getattr(self.window, "resyncs", None)},
            "translation": self.translation_status(),
            "inference_ms": {"mean": round(self._infer_ms_sum / self.seq, 4) if self.seq else None,
                             "max": round(self._infer_ms_max, 4)},
            "latency_ms_max": round(self._latency_ms_max, 4),
            "calibration": cal,
            "recording": rec,
            "publisher": self.publisher.status() if self.publisher is not None else None,
            "control": self.control.status() if self.control is not None else None,
        }

    def translation_status(self) -> dict[str, Any] | None:
        if self.translator is None:
            return None
        position = self.fuser.position
        return {**self.translator.summary(), "position": None if position is None else [round(float(v), 4)
                                                                                          for v in position],
                "distance_m": round(self.fuser.distance, 3), "resets": self.fuser.resets,
                "long_flight_poses": self.fuser.long_flight_frames,
                "foot_lock": self.foot_lock is not None, "foot_locked_poses": self.foot_locked_poses,
                "feet_pinned": [pin is not None for pin in self.foot_lock.pins] if self.foot_lock else None}

    # --- running ----------------------------------------------------------------------------------
    def stop(self) -> None:
        self.stop_event.set()

    def open_sockets(self) -> Publisher:
        if self.publisher is None:
            cfg = self.cfg
            self.publisher = Publisher(cfg.endpoint, sndhwm=cfg.sndhwm, allow_remote=cfg.allow_remote,
                                       curve_secret_key=cfg.curve_secret_key, curve_clients=cfg.curve_clients)
            try:
                self.control = self._open_control(self.publisher)
            except BaseException:
                self.publisher.close()
                self.publisher = None
                raise
        return self.publisher

    def _open_control(self, publisher: Publisher) -> ControlServer | None:
        """The command socket: the configured endpoint (it must bind), or beside the pose stream when free."""
        cfg = self.cfg
        if cfg.control is None:
            return None
        if cfg.control != "auto":
            return ControlServer(cfg.control, publisher, cfg.allow_remote)
        try:
            return ControlServer(control_endpoint_for(cfg.endpoint), publisher, cfg.allow_remote)
        except EndpointError as exc:
            log.warning("no command socket (reset, calibrate and status by command are off): %s", exc)
            return None

    def run(self) -> None:
        cfg = self.cfg
        publisher = self.open_sockets()
        log.info("publishing on %s (topics pose, status)", publisher.bound_endpoint)
        if self.control is not None:
            log.info("commands on %s (reset, calibrate, status: prosip-control)", self.control.bound_endpoint)
        log.info("model %s (%s, %s, threads %d)", self.poser.path, self.poser.contract.graph,
                 self.poser.contract.input_layout, self.poser.threads)
        log.info("calibration: %s", self.calibration_source if self.calibration else "T-pose capture at start")
        if self.translator is not None:
            log.info("translation %s (reset to the origin: prosip-control reset, or SIGUSR1)", self.translator.path)
        else:
            log.info("no translation stage: root-relative poses")
        try:
            if cfg.record is not None:
                self._start_recording(cfg.record)
            if cfg.wait_subscriber > 0 and not publisher.wait_for_subscriber(cfg.wait_subscriber):
                log.warning("no subscriber after %.1f s; starting anyway", cfg.wait_subscriber)
            self.state = "waiting for data"
            for reader in self.readers:
                reader.start()
            self._loop()
        finally:
            self.shutdown()

    def _take(self, timeout: float) -> list[tuple[int, Any]]:
        """Everything queued now (waiting up to `timeout` for the first item); bounded by the queue size."""
        try:
            items = [self.queue.get(timeout=timeout)]
        except queue.Empty:
            return []
        for _ in range(QUEUE_LIMIT):
            try:
                items.append(self.queue.get_nowait())
            except queue.Empty:
                break
        return items

    def _loop(self) -> None:
        finite_left = len(self.readers)
        next_status = next_check = time.monotonic()
        while not self.stop_event.is_set():
            ended = False
            for device, samples in self._take(0.05):
                if samples is _END:
                    finite_left -= 1
                    ended = finite_left == 0  # the last finite source (a replay) ended: stop
                elif samples is _FAILED:
                    reader = self.readers[device]
                    raise DeviceError(f"device {reader.spec.spec}: {reader.failed}")
                elif samples:
                    self._on_read(device, samples)
            self._process_pending()
            if ended:
                self._flush_window()
                self.ended = True
                self.state = "ended"
                break
            now = time.monotonic()
            if now >= next_check:  # 20 times a second is plenty to tell a stale site or a stall, or to answer
                self._check_sensors(now)
                self._serve_commands()
                next_check = now + 0.05
            if now >= next_status:
                self.publisher.publish_status(self.status())
                next_status = now + self.cfg.status_interval

    def _flush_window(self) -> None:
        """End of a finite source: pad the window so every assembled frame gets its pose."""
        if self.calibration is None:
            return
        outs = self.window.flush()
        moved = self.translation.flush() if self.translation is not None else [None] * len(outs)
        for out, move in zip(outs, moved, strict=True):
            self._publish(out, self._last_arrival, move)

    def shutdown(self) -> None:
        self.stop_event.set()
        for reader in self.readers:
            if reader.is_alive():
                reader.join(timeout=2.0)
        if self.publisher is not None:
            try:
                self.publisher.publish_status(self.status())
            finally:
                if self.control is not None:
                    self.control.close()
                    self.control = None
                self.publisher.close()
                self.publisher = None
        if self.recorder is not None:
            self._record(lambda r: r.close())
            self.recorder = None
            log.info("recording %s closed", self.recording_path)
