"""Hostile data files (issue 15): memory-unsafe pickles, pickle/npz/zip bombs, a file that kills a worker.

Every payload is made here, in the test's tmp folder, and is only ever loaded through prosip's loaders
(never with a plain pickle.load: several of them would crash or exhaust the interpreter).
"""

from __future__ import annotations

import io
import os
import pickle
import resource
import signal
import struct
import sys
import time
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

from prosip.errors import InputFileError
from prosip.motion.amass import load_amass
from prosip.motion.body import load_smpl
from prosip.motion.dip import load_dip
from prosip.motion.smpl_file import MAX_DENSE_ELEMENTS, MAX_LOGICAL_ITEMS, safe_load_pickle
from prosip.motion.totalcapture import load_totalcapture
from prosip.rotations import random_rotations

_RECONSTRUCT = np.ndarray.__reduce__(np.zeros(1))[0]


class _PickledDtype:
    """Pickles as numpy.dtype(descr) followed by BUILD(state): the state is whatever the test says."""

    def __init__(self, descr: str = "f8", state: tuple | None = None, flags: int = 0) -> None:
        self.descr, self.state = descr, state or (3, "<", None, None, None, -1, -1, flags)

    def __reduce__(self):
        return (np.dtype, (self.descr, False, True), self.state)


class _PickledArray:
    """Pickles as numpy's _reconstruct(ndarray) + BUILD((1, shape, dtype, fortran, raw))."""

    def __init__(self, dtype, raw: bytes = b"\0" * 24, shape: tuple = (3,)) -> None:
        self.dtype, self.raw, self.shape = dtype, raw, shape

    def __reduce__(self):
        return (_RECONSTRUCT, (np.ndarray, (0,), b"b"), (1, self.shape, self.dtype, False, self.raw))


class _SparseBomb:
    """Pickles like a scipy COO matrix with a huge shape and no entries (129 bytes)."""

    __module__ = "scipy.sparse._coo"
    __qualname__ = "coo_matrix"

    def __init__(self) -> None:
        self._shape = (20000, 15000)
        self.row, self.col, self.data = [], [], []


@pytest.fixture
def fake_scipy(monkeypatch):
    """The pickler looks the class up by module name; register a stand-in module just while pickling."""
    for name in ("scipy", "scipy.sparse", "scipy.sparse._coo"):
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    sys.modules["scipy.sparse._coo"].coo_matrix = _SparseBomb


def _shared_list_bomb(levels: int = 30) -> list:
    x: list = [0.0] * 10
    for _ in range(levels):
        x = [x, x]  # pickled once per level thanks to the memo: 2**30 * 10 floats in ~330 bytes
    return x


def _deep_list(depth: int) -> bytes:
    return b"\x80\x02" + b"]" * depth + b"a" * (depth - 1) + b"."


def _self_referencing() -> bytes:
    loop: list = []
    loop.append(loop)
    return pickle.dumps(loop, protocol=2)


def _dip_payload(bad_value) -> dict:
    return {"imu_acc": bad_value, "imu_ori": np.zeros((3, 17, 3, 3)), "gt": np.zeros((3, 72))}


HOSTILE_PICKLES = {
    # memory-unsafe: a plain f8 dtype whose pickled state sets object flags (SIGSEGV before the fix)
    "object-flags-on-f8": lambda: pickle.dumps(_dip_payload(_PickledArray(_PickledDtype(flags=63))), protocol=2),
    # the probe that segfaulted the DIP, TotalCapture and SMPL loaders: an object field with flags 0, so
    # numpy reads the file's bytes as object pointers
    "object-field-with-flags-0": lambda: pickle.dumps(_dip_payload(_PickledArray(_PickledDtype(
        "V8", (3, "|", None, ("a",), {"a": (np.dtype("O"), 0)}, 8, 1, 0)), raw=b"\x41" * 24)), protocol=2),
    "object-dtype": lambda: pickle.dumps(_dip_payload(_PickledArray(_PickledDtype(
        "O8", (3, "|", None, None, None, -1, -1, 63)))), protocol=2),
    "structured-dtype-with-object-field": lambda: pickle.dumps(_dip_payload(_PickledArray(_PickledDtype(
        "V16", (3, "|", None, ("a", "b"), {"a": (np.dtype("f8"), 0), "b": (np.dtype("O"), 8)}, 16, 1, 27)),
        raw=b"\0" * 48)), protocol=2),
    "object-array": lambda: pickle.dumps(_dip_payload(np.array([1, "a"], dtype=object)), protocol=2),
    "array-bytes-shorter-than-shape": lambda: pickle.dumps(_dip_payload(_PickledArray(
        _PickledDtype(), raw=b"\0" * 8, shape=(10**6,))), protocol=2),
    "array-shape-2**70": lambda: pickle.dumps(_dip_payload(_PickledArray(
        _PickledDtype(), raw=b"\0" * 8, shape=(2**70,))), protocol=2),
    # bombs
    "memo-index-bomb": lambda: b"\x80\x02Nr\xff\xff\xff\x0f.",  # 9 bytes: LONG_BINPUT 268435455
    "bytes8-length-bomb": lambda: b"\x80\x04\x8e" + struct.pack("<Q", 2**40) + b"abc.",
    "shared-list-bomb": lambda: pickle.dumps(_dip_payload(_shared_list_bomb()), protocol=2),
    # hostile but loadable: RecursionError / IndexError / OverflowError / ValueError / TypeError before
    "deep-nesting": lambda: _deep_list(100_000),
    "self-reference": _self_referencing,
    "stack-underflow": lambda: b"\x80\x02a.",
    "huge-integer": lambda: pickle.dumps(_dip_payload(10**400), protocol=2),
    "ragged-list": lambda: pickle.dumps(_dip_payload([[1.0, 2.0], [3.0]]), protocol=2),
    "string-instead-of-array": lambda: pickle.dumps(_dip_payload("not numbers"), protocol=2),
    "dict-instead-of-array": lambda: pickle.dumps(_dip_payload({"a": 1}), protocol=2),
    "codec-with-int": lambda: b"\x80\x02c_codecs\nencode\nK\x01K\x02\x86R.",
    "not-a-dict": lambda: pickle.dumps([1, 2, 3], protocol=2),
}


@pytest.mark.parametrize("name", sorted(HOSTILE_PICKLES))
@pytest.mark.parametrize("loader", ["dip", "totalcapture", "smpl"])
def test_hostile_pickles_give_one_line_errors_without_crashing(tmp_path: Path, name: str, loader: str) -> None:
    path = tmp_path / f"s1_{name}.pkl"
    path.write_bytes(HOSTILE_PICKLES[name]())
    load = {"dip": load_dip, "totalcapture": load_totalcapture, "smpl": load_smpl}[loader]
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    started = time.monotonic()
    with pytest.raises(InputFileError) as err:
        load(path)
    message = str(err.value)
    assert message.startswith(str(path)) and "\n" not in message and len(message) < 400
    assert time.monotonic() - started < 5.0
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 200, f"{name}: peak memory grew by {grown_mb:.0f} MB"


def test_the_unsafe_dtype_is_refused_by_name(tmp_path: Path) -> None:
    path = tmp_path / "flags.pkl"
    path.write_bytes(HOSTILE_PICKLES["object-flags-on-f8"]())
    with pytest.raises(InputFileError, match="unsafe pickle: refusing a dtype state"):
        safe_load_pickle(path)
    path.write_bytes(HOSTILE_PICKLES["object-dtype"]())
    with pytest.raises(InputFileError, match="unsafe pickle: refusing dtype 'O8'"):
        safe_load_pickle(path)
    path.write_bytes(HOSTILE_PICKLES["memo-index-bomb"]())
    with pytest.raises(InputFileError, match="memory limit.*memo index 268435455"):
        safe_load_pickle(path)
    path.write_bytes(HOSTILE_PICKLES["shared-list-bomb"]())
    with pytest.raises(InputFileError, match=f"more than {MAX_LOGICAL_ITEMS} items"):
        safe_load_pickle(path)


def test_sparse_bomb_is_refused_before_allocating(tmp_path: Path, fake_scipy) -> None:
    path = tmp_path / "model.pkl"
    path.write_bytes(pickle.dumps({"J_regressor": _SparseBomb()}, protocol=2))
    assert path.stat().st_size < 200
    with pytest.raises(InputFileError, match=f"20000x15000 would expand beyond {MAX_DENSE_ELEMENTS}"):
        safe_load_pickle(path)


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_plain_arrays_of_every_allowed_kind_still_load(tmp_path: Path, protocol: int) -> None:
    arrays = {"f8": np.arange(6.0).reshape(2, 3), "f4": np.arange(4, dtype="<f4"), "big": np.arange(3, dtype=">i4"),
              "u1": np.arange(5, dtype=np.uint8), "bool": np.array([True, False]), "text": np.array(["ab", "c"]),
              "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)), "scalar": np.float64(2.5),
              "c16": np.array([1 + 2j])}
    path = tmp_path / "ok.pkl"
    path.write_bytes(pickle.dumps(arrays, protocol=protocol))
    loaded = safe_load_pickle(path)
    for key, value in arrays.items():
        np.testing.assert_array_equal(loaded[key], value)
        assert np.asarray(loaded[key]).dtype.isnative
    assert loaded["big"].dtype == np.int32 and loaded["text"].dtype.kind == "U"


# --- npz ---------------------------------------------------------------------------------------------
def _npy_header(shape: tuple, dtype: str = "<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def _zip_bomb(path: Path, megabytes: int = 80) -> None:
    """A deflated member of zeros, written in chunks: ~80 kB on disk, declaring 80 MB."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf, \
            zf.open("poses.npy", "w", force_zip64=True) as f:
        f.write(_npy_header((megabytes * 1024 * 1024 // 8,)))
        chunk = bytes(1024 * 1024)
        for _ in range(megabytes):
            f.write(chunk)


def _header_bomb(path: Path) -> None:
    """A stored member whose header declares an 8 TB array over 16 bytes of data."""
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("poses.npy", _npy_header((10**12,)) + bytes(16))
        zf.writestr("trans.npy", _npy_header((2, 3)) + bytes(48))


def _truncated(path: Path) -> None:
    buf = io.BytesIO()
    np.savez(buf, poses=np.zeros((50, 72)), trans=np.zeros((50, 3)), mocap_framerate=np.array(60.0))
    path.write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])


def _object_npz(path: Path) -> None:
    np.savez(path, poses=np.array([{"a": 1}], dtype=object), trans=np.zeros((1, 3)))


@pytest.mark.parametrize(("make", "problem"), [
    (_zip_bomb, "zip bomb"),
    (_header_bomb, r"declares shape \(1000000000000,\)"),
    (_truncated, "unreadable or truncated"),
    (_object_npz, "object array"),
])
def test_npz_bombs_are_refused_before_allocating(tmp_path: Path, make, problem: str) -> None:
    path = tmp_path / "walk_poses.npz"
    make(path)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for load in (load_amass, load_smpl):
        with pytest.raises(InputFileError, match=problem) as err:
            load(path)
        assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)
    from prosip.motion.cache import cache_summary

    with pytest.raises(InputFileError, match=problem):
        cache_summary(path)
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 60, f"peak memory grew by {grown_mb:.0f} MB"


# --- prosip-prepare: one bad file never takes the run down --------------------------------------------
def _dip_folder(root: Path, hostile: bytes) -> Path:
    rng = np.random.default_rng(0)
    for subject, n in (("s_01", 40), ("s_02", 35), ("s_03", 30)):
        (root / subject).mkdir(parents=True)
        data = {"imu_acc": rng.normal(size=(n, 17, 3)),
                "imu_ori": random_rotations(n * 17, rng).reshape(n, 17, 3, 3), "gt": rng.normal(0, 0.1, (n, 72))}
        (root / subject / "01.pkl").write_bytes(pickle.dumps(data, protocol=2))
    (root / "s_02" / "02.pkl").write_bytes(hostile)
    return root


def test_prepare_with_two_jobs_skips_the_memory_unsafe_file_by_name(tmp_path: Path, capsys) -> None:
    from prosip.motion.cache import load_sequences
    from prosip.motion.prepare import main

    src = _dip_folder(tmp_path / "dip", HOSTILE_PICKLES["object-field-with-flags-0"]())
    out = tmp_path / "dip.npz"
    assert main([str(src), "-o", str(out), "--jobs", "2", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "s_02/02.pkl: unsafe pickle: refusing dtype 'V8'" in printed and "skipped: 1 file(s)" in printed
    assert sorted(s.subject for s in load_sequences(out, "train")) == ["s_01", "s_02", "s_03"]


def _worker_that_dies_on_02(item):
    """A worker that is killed (as by a segfault or the OOM killer) on one file."""
    from prosip.motion.prepare import process_item

    if item.path.endswith("02.pkl"):
        os.kill(os.getpid(), signal.SIGKILL)
    return process_item(item)


def test_a_worker_killed_by_one_file_skips_that_file_and_keeps_the_others(tmp_path: Path) -> None:
    from prosip.motion.prepare import Options, discover, run_items

    src = _dip_folder(tmp_path / "dip", pickle.dumps({"imu_acc": np.zeros(3)}, protocol=2))
    options = Options(fmt="dip")
    items = discover(src, options)
    results = list(run_items(items, options, jobs=2, progress=False, worker=_worker_that_dies_on_02))
    assert [r.index for r in results] == [it.index for it in items]  # every file, in order
    skipped = [s for r in results for s in r.skipped]
    assert len(skipped) == 1 and skipped[0][0].endswith("s_02/02.pkl") and "worker process died" in skipped[0][1]
    assert sum(len(r.sequences) for r in results) == 3
