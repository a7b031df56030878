"""Nobody in: loopback by default, remote binds explicit and logged, CURVE with an authorised-keys folder
(keys from the real prosip-keys), and no pickle anywhere that could run code."""

from __future__ import annotations

import ast
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq
import zmq.auth

from prosip.daemon.config import DEFAULT_ENDPOINT, DaemonConfig
from prosip.errors import InputFileError
from prosip.tools.soak import PoseCollector, console_script, free_tcp_endpoint

REPO = Path(__file__).resolve().parents[1]
SOURCE_DIRS = ["prosip", "motion", "models", "evaluation", "drivers", "calibration", "daemon", "clients", "tools"]


def _outside_address() -> str | None:
    """This machine's address on a non-loopback interface (no packet is sent), or None."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.254.254.254", 1))
            address = s.getsockname()[0]
        except OSError:
            return None
    return None if address.startswith("127.") else address


def _prosipd(model: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([console_script("prosipd"), "--device", "mock", "--model", str(model), *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    return proc.communicate(timeout=20)[1]


def test_default_endpoint_is_loopback_and_unreachable_from_outside(tiny_model_path: Path) -> None:
    assert DaemonConfig().endpoint == DEFAULT_ENDPOINT == "tcp://127.0.0.1:5555"
    endpoint = free_tcp_endpoint()
    port = int(endpoint.rsplit(":", 1)[1])
    proc = _prosipd(tiny_model_path, "--endpoint", endpoint)
    collector = PoseCollector(endpoint)
    try:
        assert collector.wait_for(lambda c: c.statuses, 30), "no status on loopback"
        outside = _outside_address()
        if outside is not None:  # the same port on the machine's LAN address: nobody listens there
            with socket.socket() as s, pytest.raises(ConnectionRefusedError):
                s.settimeout(3)
                s.connect((outside, port))
    finally:
        collector.close()
        err = _stop(proc)
    assert "reachable from other machines" not in err


def test_binding_other_interfaces_needs_allow_remote_and_is_logged(tiny_model_path: Path) -> None:
    port = free_tcp_endpoint().rsplit(":", 1)[1]
    refused = _prosipd(tiny_model_path, "--endpoint", f"tcp://0.0.0.0:{port}")
    allowed = _prosipd(tiny_model_path, "--endpoint", f"tcp://0.0.0.0:{free_tcp_endpoint().rsplit(':', 1)[1]}",
                       "--allow-remote")
    _, err = refused.communicate(timeout=60)
    assert refused.returncode == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("prosipd: error: endpoint tcp://0.0.0.0:") and "allow-remote" in err
    time.sleep(1.0)
    err = _stop(allowed)
    assert allowed.returncode == 0, err
    assert "WARNING" in err and "reachable from other machines without encryption" in err


def test_curve_lets_an_authorised_client_in_and_keeps_others_out(tmp_path: Path, tiny_model_path: Path) -> None:
    keys, authorised = tmp_path / "keys", tmp_path / "authorised"
    run = subprocess.run([console_script("prosip-keys"), "server", "stage-pc", "stranger", "--dir", str(keys)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert (keys / "server.key_secret").stat().st_mode & 0o077 == 0  # the secret is owner-only
    authorised.mkdir()
    shutil.copy(keys / "stage-pc.key", authorised)  # only the stage PC is let in
    endpoint = free_tcp_endpoint()
    config = tmp_path / "prosipd.toml"
    config.write_text(f'[publisher]\nendpoint = "{endpoint}"\ncurve_secret_key = "{keys / "server.key_secret"}"\n'
                      f'curve_clients = "{authorised}"\n')
    server_public, _ = zmq.auth.load_certificate(str(keys / "server.key"))

    def client_keys(name: str) -> dict[str, bytes]:
        public, secret = zmq.auth.load_certificate(str(keys / f"{name}.key_secret"))
        return {"serverkey": server_public, "publickey": public, "secretkey": secret}

    proc = _prosipd(tiny_model_path, "--config", str(config))
    allowed = PoseCollector(endpoint, curve=client_keys("stage-pc"))
    stranger = PoseCollector(endpoint, curve=client_keys("stranger"))
    plain = PoseCollector(endpoint)
    try:
        assert allowed.wait_for(lambda c: len(c.statuses) >= 3, 30), "the authorised client got nothing"
        assert allowed.statuses[-1]["publisher"]["curve"] is True
    finally:
        err = _stop(proc)
        for c in (allowed, stranger, plain):
            c.close()
    assert proc.returncode == 0, err
    assert stranger.statuses == [] and stranger.seqs == []  # valid CURVE keys, but not authorised
    assert plain.statuses == [] and plain.seqs == []  # no encryption at all


@pytest.mark.parametrize("problem", ["not a key", "no keys"])
def test_an_unusable_client_key_folder_stops_the_daemon_with_one_line(tmp_path: Path, tiny_model_path: Path,
                                                                       problem: str) -> None:
    """ZeroMQ's authenticator only logs a bad key file and refuses that client; an empty folder refuses
    everyone. Both are set-up mistakes: prosipd says which file or folder, and exits 2."""
    keys, clients = tmp_path / "keys", tmp_path / "clients"
    run = subprocess.run([console_script("prosip-keys"), "server", "--dir", str(keys)], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    clients.mkdir()
    if problem == "not a key":
        (clients / "stage-pc.key").write_text("garbage\n")
        (clients / "other.key").write_bytes((keys / "server.key").read_bytes())
    proc = _prosipd(tiny_model_path, "--endpoint", free_tcp_endpoint(), "--curve-secret-key",
                    str(keys / "server.key_secret"), "--curve-clients", str(clients))
    err = proc.communicate(timeout=60)[1].strip().splitlines()
    assert proc.returncode == 2 and len(err) == 1, err
    expected = "stage-pc.key: not a CURVE public key" if problem == "not a key" else "no client .key files"
    assert expected in err[0], err


def test_a_refused_curve_set_up_leaves_no_thread_or_socket_behind(tmp_path: Path) -> None:
    """The authenticator thread starts before the client folder is checked: a refusal must stop it again."""
    import threading

    from prosip.daemon.publisher import EndpointError, Publisher

    zmq.auth.create_certificates(str(tmp_path), "server")
    (tmp_path / "clients").mkdir()
    before = set(threading.enumerate())
    with pytest.raises(EndpointError, match="no client .key files"):
        Publisher(free_tcp_endpoint(), curve_secret_key=tmp_path / "server.key_secret",
                  curve_clients=tmp_path / "clients")
    time.sleep(0.2)
    assert set(threading.enumerate()) - before == set()


# --- pickles -----------------------------------------------------------------------------------------------
class _Exploit:
    """Unpickling this runs a shell command (the classic pickle attack)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _malicious_pickle(path: Path, marker: Path, wrap) -> Path:
    with open(path, "wb") as f:
        pickle.dump(wrap(_Exploit(marker)), f, protocol=2)
    return path


@pytest.mark.parametrize("kind", ["dip", "totalcapture", "smpl", "safe_load_pickle"])
def test_malicious_pickles_are_refused_without_running_them(tmp_path: Path, kind: str) -> None:
    from prosip.motion.body import load_smpl
    from prosip.motion.dip import load_dip
    from prosip.motion.smpl_file import safe_load_pickle
    from prosip.motion.totalcapture import load_totalcapture

    marker = tmp_path / "pwned"
    loaders = {
        "dip": (load_dip, lambda x: {"imu_ori": x, "imu_acc": x, "gt": x}),
        "totalcapture": (load_totalcapture, lambda x: {"ori": x, "acc": x, "gt": x}),
        "smpl": (load_smpl, lambda x: {"v_template": x, "weights": x, "kintree_table": x}),
        "safe_load_pickle": (safe_load_pickle, lambda x: x),
    }
    load, wrap = loaders[kind]
    path = _malicious_pickle(tmp_path / f"s1_{kind}.pkl", marker, wrap)
    with open(path, "rb") as f:  # the attack is real: a plain pickle.load runs the command
        pickle.load(f)
    assert marker.exists()
    marker.unlink()
    with pytest.raises(InputFileError, match="unsafe pickle") as info:
        load(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert not marker.exists(), "the pickled command ran"


def test_torch_checkpoints_load_weights_only(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from prosip.models.checkpoint import read_checkpoint

    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"format": "prosip-checkpoint", "payload": _Exploit(marker)}, path)
    with pytest.raises(InputFileError, match="not a readable checkpoint"):
        read_checkpoint(path)
    assert not marker.exists()


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
            owner = func.value.id if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) else ""
            keywords = {k.arg: k.value for k in node.keywords}
            yield node, owner, name, keywords


def _true(node) -> bool:
    return isinstance(node, ast.Constant) and node.value is True


def test_no_unrestricted_unpickling_anywhere_in_the_code() -> None:
    """Every deserialiser that can run code is absent or restricted (AST scan of every source file)."""
    problems = []
    files = [p for d in SOURCE_DIRS for p in (REPO / d).rglob("*.py")]
    assert len(files) > 50
    for path in files:
        tree = ast.parse(path.read_text(), filename=str(path))
        where = path.relative_to(REPO)
        for node, owner, name, kw in _calls(tree):
            line = f"{where}:{node.lineno}"
            if owner in ("pickle", "cPickle", "dill", "marshal", "shelve", "joblib") and name in ("load", "loads",
                                                                                               "open"):
                problems.append(f"{line}: {owner}.{name}")
            if owner == "torch" and name == "load" and not _true(kw.get("weights_only")):
                problems.append(f"{line}: torch.load without weights_only=True")
            if name == "load" and owner in ("np", "numpy") and _true(kw.get("allow_pickle")):
                problems.append(f"{line}: np.load(allow_pickle=True)")
            if owner == "yaml" and name in ("load", "unsafe_load", "full_load"):
                problems.append(f"{line}: yaml.{name}")
            if name == "Unpickler" and where.as_posix() != "motion/smpl_file.py":
                problems.append(f"{line}: a pickle.Unpickler outside the restricted one")
    assert problems == [], "\n".join(problems)
    assert sys.modules.get("dill") is None
