"""prosipd configuration: a TOML file plus command-line overrides, checked strictly (docs/PROTOCOL.md).

Example (every key optional; `prosipd --help` lists the command-line equivalents)::

    log_level = "info"

    [model]
    path = "models/default.onnx"   # default: the packaged prosip.models/default.onnx
    threads = 1
    # expectations checked against the model's contract at start (mismatch: exit 2)
    input_layout = "prosip60"
    window = [20, 1, 5]

    [calibration]
    file = "calibration.json"      # absent: capture a T-pose when the stream starts
    method = "auto"                # auto: per_sensor_heading for trackers with their own headings, else gravity_heading
    heading_axis = "+z"            # pelvis sensor axis pointing forward (gravity_heading; every sensor's default)
    sensor_axes = { left_forearm = "-y" }   # per_sensor_heading: a sensor's own forward axis
    capture_seconds = 2.0

    [sites]                        # sensor id or SlimeVR tracker MAC -> body site, for every device
    "aa:bb:cc:dd:ee:01" = "head"

    [publisher]
    endpoint = "tcp://127.0.0.1:5555"
    allow_remote = false           # true is required to bind anything but loopback
    sndhwm = 1000
    status_interval = 1.0
    curve_secret_key = "server.key_secret"   # optional CURVE encryption (prosip-keys)
    curve_clients = "authorized_keys/"        # allowed client public keys (absent: any CURVE client)
    control = "tcp://127.0.0.1:5556"          # command socket (reset, calibrate, status); false: none

    [recording]
    path = "session.prosiprec"
    folder = "takes/"              # where the record command writes (default: the working directory)

    [assembler]
    fps = 60
    late_tolerance_ms = 50
    clock = "auto"                 # auto: device clock for one device, host-aligned for several

    [[devices]]
    spec = "/dev/ttyUSB0"          # hub protocol; sensors report their own sites
    [devices.sites]                # optional: sensor id -> body site
    "hub:0" = "left_forearm"

    [[devices]]
    spec = "witmotion:/dev/ttyUSB3"
    site = "head"                  # every sample of this device is the head sensor
"""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prosip.errors import InputFileError, ProsipError
from prosip.skeleton import FPS, SENSOR_SITES, WINDOW_FUTURE, WINDOW_PAST, site_index

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"
CAPTURE_METHODS = ("auto", "gravity_heading", "per_sensor_heading")
#: Devices that listen on the network: they take the --allow-remote opt-in, a SITE= and [sites] MACs.
NETWORK_SCHEMES = ("slimevr-udp",)
LOG_LEVELS = ("debug", "info", "warning", "error")
#: A config file is small; a larger "file" (/dev/zero, a log given by mistake) is refused before parsing.
MAX_CONFIG_BYTES = 1 << 20
#: Accepted ranges of the numeric settings (inclusive; every value must also be finite).
RANGES: dict[str, tuple[float, float]] = {
    "body_height": (0.5, 3.0),  # metres
    "calibration.capture_seconds": (0.5, 60.0),  # the T-pose check needs 30 frames (0.5 s at 60 Hz)
    "assembler.fps": (1.0, 1000.0),
    "assembler.late_tolerance_ms": (0.0, 1000.0),
    "publisher.status_interval": (0.01, 3600.0),
    "publisher.wait_subscriber": (0.0, 3600.0),
    "model.threads": (1, 256),
    "publisher.sndhwm": (1, 10_000_000),
}


class ConfigError(ProsipError):
    """A bad configuration value; the message names the file (or option) and the field."""


@dataclass
class DeviceConfig:
    spec: str
    site: int | None = None  # every sample of this device goes to this slot
    sensor_sites: dict[str, int] = field(default_factory=dict)  # sensor id -> slot
    options: dict[str, Any] = field(default_factory=dict)  # passed to the device factory


@dataclass
class DaemonConfig:
    devices: list[DeviceConfig] = field(default_factory=list)
    model: Path | None = None  # None: the packaged default model
    translation: Path | None = None  # None: the packaged translation model, with the packaged pose model only
    translation_enabled: bool = True  # false: no translation stage (poses stay root-relative, no `trans`)
    foot_lock: bool = True  # with the translation stage: pin feet in contact by bending the legs (FootLock)
    schema_version: int = 2  # pose messages as schema version 1 (no translation keys) for old subscribers
    threads: int = 1
    expect_layout: str | None = None
    expect_window: tuple[int, int, int] = (WINDOW_PAST, 1, WINDOW_FUTURE)
    calibration: Path | None = None
    calibrate_on_start: bool = False
    calibration_method: str = "auto"  # auto: per_sensor_heading when a device's sensors have their own headings
    sensor_axes: dict[int, str] = field(default_factory=dict)  # slot -> forward axis (per_sensor_heading)
    sites: dict[str, int] = field(default_factory=dict)  # [sites]: sensor id or tracker MAC -> slot
    heading_axis: str | None = None  # None: a device's own hint (the mock knows its mounting), else "+z"
    capture_seconds: float = 2.0
    endpoint: str = DEFAULT_ENDPOINT
    allow_remote: bool = False
    sndhwm: int = 1000
    status_interval: float = 1.0
    curve_secret_key: Path | None = None
    curve_clients: Path | None = None
    #: The command socket (prosip.control): "auto" = beside the pose stream, one port up (skipped with a warning
    #: when that is taken); an endpoint (refused at start when it cannot be bound); None: no command socket.
    control: str | None = "auto"
    record: Path | None = None
    record_dir: Path | None = None  # where the `record` command writes (None: the working directory)
    fps: float = FPS
    late_tolerance: float = 0.05
    clock: str = "auto"
    log_level: str = "info"
    wait_subscriber: float = 0.0  # seconds to wait for a first subscriber before reading devices
    body_height: float | None = None
    wait_for_devices: bool = True  # a device path that does not exist is waited for (False: exit 2)
    skip_frames: bool = True  # behind real time, infer only the newest frame (False: every frame, latency grows)
    source: str = "<command line>"


# --- parsing helpers ----------------------------------------------------------------------------
def _site(value: Any, where: str) -> int:
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < len(SENSOR_SITES):
        return value
    if isinstance(value, str):
        try:
            return site_index(value)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    raise ConfigError(f"{where}: expected a body site name ({', '.join(SENSOR_SITES)}) or slot 0..5")


def _typed(table: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    value = table[key]
    ok = isinstance(value, kind) and not (isinstance(value, bool) and kind in (int, float, (int, float)))
    if not ok:
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise ConfigError(f"{where}.{key}: expected {names}, got {value!r}")
    return value


def _check_keys(table: Any, allowed: set[str], where: str) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(allowed))})")
    return table


def parse_device_arg(text: str, where: str = "--device") -> DeviceConfig:
    """'SPEC' or 'SITE=SPEC' (a one-sensor device worn at SITE)."""
    text = text.strip()
    if not text:
        raise ConfigError(f"{where}: empty device spec")
    head, sep, rest = text.partition("=")
    if sep and head and "/" not in head and ":" not in head:
        return DeviceConfig(spec=rest.strip(), site=_site(head, f"{where} {text!r}"))
    return DeviceConfig(spec=text)


def load_config_file(path: str | Path) -> DaemonConfig:
    """Read a TOML config; any problem is a one-line ConfigError naming the file and the field."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise InputFileError(path, f"larger than {MAX_CONFIG_BYTES} bytes; not a prosipd config file")
        data = tomllib.loads(raw.decode("utf-8"))
    except FileNotFoundError:
        raise InputFileError(path, "config file not found") from None
    except IsADirectoryError:
        raise InputFileError(path, "cannot read config (is a directory)") from None
    except OSError as exc:
        raise InputFileError(path, f"cannot read config ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputFileError(path, f"not valid TOML ({' '.join(str(exc).split())})") from None
    except UnicodeDecodeError as exc:
        raise InputFileError(path, f"not valid TOML (not UTF-8 text: byte {exc.start})") from None
    except RecursionError:
        raise InputFileError(path, "not a usable config (tables or arrays nested too deeply)") from None
    try:
        cfg = config_from_dict(data, str(path))
        validate(cfg)
        share_device_context(cfg.devices, cfg.allow_remote, cfg.sites)
        return cfg
    except ConfigError as exc:
        raise InputFileError(path, str(exc)) from None


def config_from_dict(data: dict[str, Any], source: str = "config") -> DaemonConfig:
    cfg = DaemonConfig(source=source)
    top = _check_keys(data, {"log_level", "model", "calibration", "publisher", "recording", "assembler",
                             "devices", "body_height", "sites"}, "top level")
    if "log_level" in top:
        cfg.log_level = _typed(top, "log_level", str, "top level").lower()
    if "body_height" in top:
        cfg.body_height = float(_typed(top, "body_height", (int, float), "top level"))
    if "model" in top:
        t = _check_keys(top["model"], {"path", "threads", "input_layout", "window", "translation", "foot_lock"},
                        "[model]")
        if "path" in t:
            cfg.model = Path(_typed(t, "path", str, "model"))
        if "translation" in t:  # a translation model file, or false for none
            value = _typed(t, "translation", (str, bool), "model")
            if value is True:
                raise ConfigError("model.translation: expected a file name or false, got true")
            cfg.translation, cfg.translation_enabled = (Path(value), True) if value else (None, False)
        if "foot_lock" in t:
            cfg.foot_lock = _typed(t, "foot_lock", bool, "model")
        if "threads" in t:
            cfg.threads = _typed(t, "threads", int, "model")
        if "input_layout" in t:
            cfg.expect_layout = _typed(t, "input_layout", str, "model")
        if "window" in t:
            w = t["window"]
            if not (isinstance(w, list) and len(w) == 3 and all(isinstance(v, int) for v in w) and w[1] == 1):
                raise ConfigError(f"model.window: expected [past, 1, future], got {w!r}")
            cfg.expect_window = (w[0], w[1], w[2])
    if "calibration" in top:
        t = _check_keys(top["calibration"], {"file", "on_start", "method", "heading_axis", "capture_seconds",
                                             "sensor_axes"}, "[calibration]")
        if "file" in t:
            cfg.calibration = Path(_typed(t, "file", str, "calibration"))
        if "on_start" in t:
            cfg.calibrate_on_start = _typed(t, "on_start", bool, "calibration")
        if "method" in t:
            cfg.calibration_method = _typed(t, "method", str, "calibration")
        if "heading_axis" in t:
            cfg.heading_axis = _typed(t, "heading_axis", str, "calibration")
        if "capture_seconds" in t:
            cfg.capture_seconds = float(_typed(t, "capture_seconds", (int, float), "calibration"))
        if "sensor_axes" in t:
            axes = _typed(t, "sensor_axes", dict, "calibration")
            cfg.sensor_axes = {_site(k, f"calibration.sensor_axes.{k}"): _typed(axes, k, str, "calibration.sensor_axes")
                               for k in axes}
    if "sites" in top:
        sites = _typed(top, "sites", dict, "top level")
        cfg.sites = {str(k): _site(v, f"sites.{k}") for k, v in sites.items()}
    if "publisher" in top:
        t = _check_keys(top["publisher"], {"endpoint", "allow_remote", "sndhwm", "status_interval",
                                           "curve_secret_key", "curve_clients", "wait_subscriber",
                                           "schema_version", "control"}, "[publisher]")
        if "schema_version" in t:
            cfg.schema_version = _typed(t, "schema_version", int, "publisher")
        if "endpoint" in t:
            cfg.endpoint = _typed(t, "endpoint", str, "publisher")
        if "allow_remote" in t:
            cfg.allow_remote = _typed(t, "allow_remote", bool, "publisher")
        if "sndhwm" in t:
            cfg.sndhwm = _typed(t, "sndhwm", int, "publisher")
        if "status_interval" in t:
            cfg.status_interval = float(_typed(t, "status_interval", (int, float), "publisher"))
        if "curve_secret_key" in t:
            cfg.curve_secret_key = Path(_typed(t, "curve_secret_key", str, "publisher"))
        if "curve_clients" in t:
            cfg.curve_clients = Path(_typed(t, "curve_clients", str, "publisher"))
        if "control" in t:
            control = _typed(t, "control", (str, bool), "publisher")
            if control is True:
                raise ConfigError("publisher.control: give an endpoint, \"auto\" or false")
            cfg.control = control or None
        if "wait_subscriber" in t:
            cfg.wait_subscriber = float(_typed(t, "wait_subscriber", (int, float), "publisher"))
    if "recording" in top:
        t = _check_keys(top["recording"], {"path", "folder"}, "[recording]")
        if "folder" in t:
            cfg.record_dir = Path(_typed(t, "folder", str, "recording"))
        if "path" in t:
            cfg.record = Path(_typed(t, "path", str, "recording"))
    if "assembler" in top:
        t = _check_keys(top["assembler"], {"fps", "late_tolerance_ms", "clock"}, "[assembler]")
        if "fps" in t:
            cfg.fps = float(_typed(t, "fps", (int, float), "assembler"))
        if "late_tolerance_ms" in t:
            cfg.late_tolerance = float(_typed(t, "late_tolerance_ms", (int, float), "assembler")) / 1000.0
        if "clock" in t:
            cfg.clock = _typed(t, "clock", str, "assembler")
    if "devices" in top:
        devices = top["devices"]
        if not isinstance(devices, list):
            raise ConfigError("devices: expected an array of tables ([[devices]])")
        for i, entry in enumerate(devices):
            where = f"devices[{i}]"
            t = _check_keys(entry, {"spec", "site", "sites", "options"}, where)
            if "spec" not in t:
                raise ConfigError(f"{where}: missing key spec")
            dev = DeviceConfig(spec=_typed(t, "spec", str, where))
            if "site" in t:
                dev.site = _site(t["site"], f"{where}.site")
            if "sites" in t:
                sites = _check_keys(t["sites"], set(t["sites"]) if isinstance(t["sites"], dict) else set(),
                                    f"{where}.sites")
                dev.sensor_sites = {str(k): _site(v, f"{where}.sites.{k}") for k, v in sites.items()}
            if "options" in t:
                dev.options = dict(_check_keys(t["options"], set(t["options"]) if isinstance(t["options"], dict)
                                               else set(), f"{where}.options"))
                for key, value in dev.options.items():
                    _check_option(value, f"{where}.options.{key}")
            cfg.devices.append(dev)
    return cfg


def _check_option(value: Any, where: str, depth: int = 0) -> None:
    """Device options are passed to the driver as they are: plain values, finite numbers, shallow."""
    if depth > 4:
        raise ConfigError(f"{where}: nested too deeply")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}: {value} is not a finite number")
    if isinstance(value, dict):
        for key, item in value.items():
            _check_option(item, f"{where}.{key}", depth + 1)
    elif isinstance(value, list):
        for i, item in enumerate(value):
            _check_option(item, f"{where}[{i}]", depth + 1)


def _check_range(name: str, value: float | None) -> None:
    if value is None:
        return
    low, high = RANGES[name]
    if not (math.isfinite(value) and low <= value <= high):
        raise ConfigError(f"{name} = {value!r} is out of range (expected a finite number in {low:g}..{high:g})")


def endpoint_problem(endpoint: str) -> str | None:
    """Why a ZeroMQ endpoint is malformed (tcp port outside 1..65535: ZeroMQ would bind another port)."""
    scheme, sep, rest = endpoint.partition("://")
    if not sep or not rest:
        return "is not a ZeroMQ endpoint (tcp://HOST:PORT)"
    if scheme == "tcp":
        host, colon, port = rest.rpartition(":")
        if not colon or not host:
            return "needs a port (tcp://HOST:PORT)"
        if port != "*" and not (port.isdigit() and 1 <= int(port) <= 65535):
            return f"port {port[:20]!r} is not a TCP port (1..65535 or *)"
    elif scheme not in ("ipc", "inproc"):
        return f"transport {scheme[:20]!r} is not tcp, ipc or inproc"
    return None


def validate(cfg: DaemonConfig) -> None:
    """Cross-field checks; messages name the field (callers add the file or 'command line')."""
    if cfg.log_level not in LOG_LEVELS:
        raise ConfigError(f"log_level {cfg.log_level!r} is not one of {', '.join(LOG_LEVELS)}")
    if cfg.threads < 1:
        raise ConfigError(f"model.threads must be at least 1, got {cfg.threads}")
    if cfg.sndhwm < 1:
        raise ConfigError(f"publisher.sndhwm must be at least 1, got {cfg.sndhwm}")
    if cfg.schema_version not in (1, 2):
        raise ConfigError(f"publisher.schema_version must be 1 or 2, got {cfg.schema_version}")
    if not cfg.status_interval > 0:
        raise ConfigError("publisher.status_interval must be positive")
    if not cfg.fps > 0:
        raise ConfigError("assembler.fps must be positive")
    if not cfg.late_tolerance >= 0:
        raise ConfigError("assembler.late_tolerance_ms must not be negative")
    if cfg.clock not in ("auto", "device", "aligned"):
        raise ConfigError(f"assembler.clock {cfg.clock!r} is not one of auto, device, aligned")
    if cfg.calibration_method not in CAPTURE_METHODS:
        raise ConfigError(f"calibration.method {cfg.calibration_method!r} is not one of {', '.join(CAPTURE_METHODS)} "
                          "(the daemon captures a T-pose at start; make a held calibration with prosip-calibrate)")
    if not cfg.capture_seconds > 0:
        raise ConfigError("calibration.capture_seconds must be positive")
    if cfg.heading_axis is not None:
        from prosip.calibration.tpose import parse_axis

        try:
            parse_axis(cfg.heading_axis)
        except ValueError as exc:
            raise ConfigError(f"calibration.heading_axis: {exc}") from None
    for slot, text in cfg.sensor_axes.items():
        from prosip.calibration.tpose import parse_axis

        try:
            parse_axis(text)
        except ValueError as exc:
            raise ConfigError(f"calibration.sensor_axes.{SENSOR_SITES[slot]}: {exc}") from None
    problem = endpoint_problem(cfg.endpoint or "")
    if problem:
        raise ConfigError(f"publisher.endpoint {cfg.endpoint!r} {problem}")
    if cfg.record_dir is not None and not cfg.record_dir.is_dir():
        raise ConfigError(f"recording.folder {str(cfg.record_dir)!r} is not a directory")
    if cfg.control not in (None, "auto"):
        problem = endpoint_problem(cfg.control)
        if problem:
            raise ConfigError(f"publisher.control {cfg.control!r} {problem}")
        if cfg.control == cfg.endpoint:
            raise ConfigError(f"publisher.control {cfg.control!r} is the pose stream's endpoint: give another")
    _check_range("body_height", cfg.body_height)
    _check_range("calibration.capture_seconds", cfg.capture_seconds)
    _check_range("assembler.fps", cfg.fps)
    from prosip.calibration.tpose import CaptureLimits

    frames, needed = round(cfg.capture_seconds * cfg.fps), CaptureLimits().min_frames
    if frames < needed:
        raise ConfigError(f"calibration.capture_seconds {cfg.capture_seconds:g} s is {frames} frames at "
                          f"{cfg.fps:g} Hz; the T-pose check needs at least {needed}")
    _check_range("assembler.late_tolerance_ms", cfg.late_tolerance * 1000.0)
    _check_range("publisher.status_interval", cfg.status_interval)
    _check_range("publisher.wait_subscriber", cfg.wait_subscriber)
    _check_range("model.threads", cfg.threads)
    _check_range("publisher.sndhwm", cfg.sndhwm)
    check_device_sites(cfg.devices)


#: Device protocols that deliver all six sites themselves (every sample names its site).
WHOLE_BODY_SCHEMES = ("hub", "hub-usb", "mock", "replay")


def check_device_sites(devices: list[DeviceConfig]) -> None:
    """Refuse what can only mix two sensors into one site: two whole-body devices, or SITE= on one.

    Mixed set-ups (a whole-body device with a one-sensor device for a site it does not deliver) are
    legitimate; a site fed by two sensors at run time is caught by the frame assembler instead.
    """
    from prosip.drivers.base import split_spec
    from prosip.errors import DeviceError

    whole_body = []
    for dev in devices:
        try:
            scheme = split_spec(dev.spec)[0]
        except DeviceError:
            continue  # an unknown protocol: opening the device says so
        if scheme not in WHOLE_BODY_SCHEMES:
            continue
        if dev.site is not None:
            raise ConfigError(f"device {SENSOR_SITES[dev.site]}={dev.spec}: SITE= maps a one-sensor device, and "
                              f"{scheme} delivers all six sites itself (give it without SITE=)")
        whole_body.append(dev.spec)
    if len(whole_body) > 1:
        raise ConfigError(f"devices {whole_body[0]!r} and {whole_body[1]!r} both deliver all six sites: their "
                          "samples would mix in every site (give one whole-body device, or one-sensor devices "
                          "with SITE=)")


# --- command line -------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options prosipd shares with prosip-replay."""
    parser.add_argument("--config", type=Path, help="TOML configuration file")
    parser.add_argument("--model", type=Path, help="ONNX model (default: packaged models/default.onnx)")
    parser.add_argument("--translation-model", type=Path,
                        help="translation ONNX model (prosip-train-translation; default: the packaged one, used with "
                             "the packaged pose model)")
    parser.add_argument("--no-translation", action="store_true",
                        help="no translation stage: root-relative poses only, no trans/contact in pose messages")
    parser.add_argument("--no-foot-lock", action="store_true",
                        help="with the translation stage: leave the legs as the pose model gives them (feet in "
                             "contact may slide) instead of pinning planted feet")
    parser.add_argument("--schema-version", type=int, choices=(1, 2),
                        help="pose message schema (default 2; 1 for subscribers that accept only version 1)")
    parser.add_argument("--calibration", type=Path, help="calibration JSON made by prosip-calibrate")
    parser.add_argument("--calibrate-on-start", action="store_true",
                        help="capture a T-pose when the stream starts (even if a calibration file is set)")
    parser.add_argument("--heading-axis", help="pelvis sensor axis pointing forward, e.g. +z or 0,0,1")
    parser.add_argument("--record", type=Path, help="record raw samples + calibration to this file")
    parser.add_argument("--record-dir", type=Path, metavar="DIR",
                        help="where the record command writes its recordings (default: the working directory)")
    parser.add_argument("--endpoint", help=f"ZeroMQ PUB endpoint to bind (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow binding an endpoint other than loopback (logged)")
    parser.add_argument("--curve-secret-key", type=Path, metavar="FILE",
                        help="encrypt the stream with CURVE: the server's .key_secret file (from prosip-keys)")
    parser.add_argument("--curve-clients", type=Path, metavar="DIR",
                        help="with --curve-secret-key: folder of authorised client .key files (others are refused)")
    parser.add_argument("--control", metavar="ENDPOINT",
                        help="command socket for reset / calibrate / status (default: the pose endpoint's port + 1)")
    parser.add_argument("--no-control", action="store_true", help="no command socket")
    parser.add_argument("--threads", type=int, help="ONNX Runtime intra-op threads (default 1)")
    parser.add_argument("--sndhwm", type=int, help="ZeroMQ send high-water mark per subscriber (messages)")
    parser.add_argument("--wait-subscriber", type=float, metavar="SECONDS",
                        help="wait up to SECONDS for a first subscriber before reading the devices")
    parser.add_argument("--log-level", choices=LOG_LEVELS, help="logging level (default info)")
    parser.add_argument("--no-skip", action="store_true",
                        help="infer every frame even when the machine cannot keep up (latency then grows)")
    parser.add_argument("--no-wait", action="store_true",
                        help="exit with an error when a device path does not exist instead of waiting for it")


def build_config(args: argparse.Namespace, devices: list[DeviceConfig] | None = None) -> DaemonConfig:
    """Config file (if any) with the command line on top."""
    cfg = load_config_file(args.config) if args.config else DaemonConfig()
    if devices:
        cfg.devices = devices
    overrides = {
        "model": args.model, "calibration": args.calibration, "record": args.record, "endpoint": args.endpoint,
        "threads": args.threads, "sndhwm": args.sndhwm, "log_level": args.log_level,
        "heading_axis": args.heading_axis, "wait_subscriber": args.wait_subscriber,
        "curve_secret_key": getattr(args, "curve_secret_key", None),
        "curve_clients": getattr(args, "curve_clients", None),
        "translation": getattr(args, "translation_model", None),
        "schema_version": getattr(args, "schema_version", None),
        "control": getattr(args, "control", None),
        "record_dir": getattr(args, "record_dir", None),
    }  # fmt: skip
    for key, value in overrides.items():
        if value is not None:
            setattr(cfg, key, value)
    if args.calibrate_on_start:
        cfg.calibrate_on_start = True
    if getattr(args, "translation_model", None) is not None:
        cfg.translation_enabled = True
    if getattr(args, "no_translation", False):
        cfg.translation, cfg.translation_enabled = None, False
    if getattr(args, "no_foot_lock", False):
        cfg.foot_lock = False
    if args.allow_remote:
        cfg.allow_remote = True
    if getattr(args, "no_control", False):
        cfg.control = None
    if getattr(args, "no_wait", False):
        cfg.wait_for_devices = False
    if getattr(args, "no_skip", False):
        cfg.skip_frames = False
    cfg.source = str(args.config) if args.config else "command line"
    try:
        validate(cfg)
    except ConfigError as exc:
        raise ConfigError(f"command line: {exc}") from None
    if cfg.curve_clients is not None and cfg.curve_secret_key is None:
        raise ConfigError("command line: --curve-clients / publisher.curve_clients needs --curve-secret-key "
                          "(publisher.curve_secret_key)")
    share_device_context(cfg.devices, cfg.allow_remote, cfg.sites)
    if not cfg.devices:
        raise ConfigError("no device given (use --device SPEC, e.g. --device mock or --device /dev/ttyUSB0)")
    return cfg


def share_device_context(devices: list[DeviceConfig], allow_remote: bool, sites: dict[str, int]) -> None:
    """Hand network drivers what the daemon-wide settings say about them; `[sites]` to every device.

    A network device (slimevr-udp) gets the --allow-remote opt-in, the site of `SITE=slimevr-udp:MAC`
    (so it names the site of a quiet tracker) and the `[sites]` entries keyed by tracker MAC. Other
    `[sites]` keys are sensor ids, mapped for every device (a device's own `sites` table wins).
    """
    from prosip.drivers.slimevr_udp import normalise_mac

    macs: dict[str, int] = {}
    for key, slot in sites.items():
        text = key[len("slimevr-udp:"):] if key.lower().startswith("slimevr-udp:") else key
        if normalise_mac(text.partition("/")[0]) is not None:
            macs[text] = slot
        else:
            for dev in devices:
                dev.sensor_sites.setdefault(key, slot)
    for dev in devices:
        if dev.spec.strip().partition(":")[0] not in NETWORK_SCHEMES:
            continue
        dev.options["allow_remote"] = bool(allow_remote or dev.options.get("allow_remote", False))
        if dev.site is not None:
            dev.options.setdefault("site", dev.site)
        if macs:
            own = _tracker_pairs(dev.options.get("trackers") or {})
            if own is not None:  # the device's own mapping wins; merging again changes nothing
                dev.options["trackers"] = {**macs, **own}


def _tracker_pairs(trackers: Any) -> dict | None:
    """A device's `trackers` option as {key: site}, its "MAC=SITE,…" string form split; None when it is
    neither (the driver names the problem when it opens)."""
    if isinstance(trackers, dict):
        return trackers
    if not isinstance(trackers, str):
        return None
    items = [item.strip() for item in trackers.split(",") if item.strip()]
    if not all("=" in item for item in items):
        return None
    return dict(item.rpartition("=")[::2] for item in items)
