"""The prepared-data cache: many ImuSequences in one compact ``.npz`` that training and evaluation read.

Layout (format ``prosip-imu-cache`` version 1), all frames of all sequences concatenated:

    pose_quat (T, 24, 4) float32   true SMPL local rotations as unit quaternions (w, x, y, z)
    ori_quat  (T, 6, 4)  float32   calibrated sensor orientations R_MB (canonical slot order)
    acc       (T, 6, 3)  float32   global free acceleration in M, m/s²
    trans     (T, 3)     float32   pelvis position in M, metres (zeros where the dataset has none)
    index     0-d str              JSON: {"format", "version", "info", "sequences": [{"name", "subject",
                                   "source", "fps", "split", "start", "length", "meta"}, ...]}

Quaternions halve the size of 3×3 matrices; float32 keeps rotations orthonormal to ~1e-7. The file
holds no pickled objects (it is read with ``allow_pickle=False``).
"""

from __future__ import annotations

import bisect
import json
import math
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from prosip.errors import InputFileError, refuse_directory
from prosip.outputs import atomic_output
from prosip.rotations import matrix_to_quat, quat_to_matrix
from prosip.types import ImuSequence

CACHE_FORMAT = "prosip-imu-cache"
CACHE_VERSION = 1
DEFAULT_SPLIT = "train"
_ARRAYS = {"pose_quat": (24, 4), "ori_quat": (6, 4), "acc": (6, 3), "trans": (3,)}


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (set, frozenset)):
        return sorted(value, key=str)
    return str(value)  # Paths and anything else: kept readable rather than failing a long preparation


def split_of(seq: ImuSequence, splits: Mapping[str, str]) -> str:
    """A sequence's split: by its name if listed, else by its subject, else DEFAULT_SPLIT."""
    if seq.name in splits:
        return str(splits[seq.name])
    return str(splits.get(seq.subject, seq.meta.get("split", DEFAULT_SPLIT)))


def save_cache(path: str | Path, sequences: Sequence[ImuSequence], splits: Mapping[str, str] | None = None,
               info: Mapping[str, Any] | None = None) -> Path:
    """Write `sequences` to one .npz; `splits` maps subject (or sequence name) -> "train"/"test"/…

    Written to a temporary file first and renamed, so a crash never leaves a half-written cache.
    """
    path = Path(path)
    splits = splits or {}
    entries, start = [], 0
    for seq in sequences:
        n = len(seq)
        entries.append({
            "name": seq.name, "subject": seq.subject, "source": seq.source, "fps": float(seq.fps),
            "split": split_of(seq, splits), "start": start, "length": n,
            "meta": {k: v for k, v in seq.meta.items() if k != "split"},
        })
        start += n

    def cat(get, width: tuple[int, ...]) -> np.ndarray:
        if not sequences:
            return np.zeros((0, *width), dtype=np.float32)
        return np.concatenate([np.asarray(get(s), dtype=np.float32) for s in sequences]).reshape(-1, *width)

    index = {"format": CACHE_FORMAT, "version": CACHE_VERSION, "info": dict(info or {}), "sequences": entries}
    arrays = {
        "pose_quat": cat(lambda s: matrix_to_quat(s.pose), (24, 4)),
        "ori_quat": cat(lambda s: matrix_to_quat(s.ori), (6, 4)),
        "acc": cat(lambda s: s.acc, (6, 3)),
        "trans": cat(lambda s: s.trans, (3,)),
        "index": np.array(json.dumps(index, default=_jsonable)),
    }
    with atomic_output(path, "a prosip cache") as tmp, tmp.open("wb") as f:
        np.savez(f, **arrays)
    return path


def _read(path: Path, with_arrays: bool) -> tuple[dict, dict[str, np.ndarray]]:
    """Open and validate a cache; every failure is a one-line InputFileError naming the file."""
    if not path.is_file():
        refuse_directory(path, "prosip cache")
        raise InputFileError(path, "cache file not found" if not path.exists() else "not a file")
    from prosip.npz_limits import check_npz

    check_npz(path, "prosip cache")
    try:
        with np.load(path, allow_pickle=False) as data:
            if "index" not in data.files:
                raise InputFileError(path, "not a prosip cache (no index; build one with prosip-prepare)")
            index = json.loads(str(data["index"][()]))
            arrays = {k: data[k] for k in _ARRAYS} if with_arrays else {}
    except InputFileError:
        raise
    except KeyError as exc:
        raise InputFileError(path, f"corrupt prosip cache: array {exc} missing") from None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, json.JSONDecodeError) as exc:
        raise InputFileError(path, f"not a readable prosip cache ({type(exc).__name__}: {exc})") from None
    if not isinstance(index, dict) or index.get("format") != CACHE_FORMAT:
        raise InputFileError(path, "not a prosip cache (wrong format tag; build one with prosip-prepare)")
    if index.get("version") != CACHE_VERSION:
        raise InputFileError(path, f"cache version {index.get('version')} is not supported (expected "
                                   f"{CACHE_VERSION}); rebuild it with prosip-prepare")
    entries = index.get("sequences")
    if not isinstance(entries, list):
        raise InputFileError(path, "corrupt prosip cache: sequence index missing")
    total = _check_entries(path, entries)
    for name, width in _ARRAYS.items():
        if with_arrays and arrays[name].shape != (total, *width):
            raise InputFileError(path, f"corrupt prosip cache: {name} has shape {arrays[name].shape}, "
                                       f"expected {(total, *width)}")
    if with_arrays:
        _check_values(path, entries, arrays)
    return index, arrays


#: Fields of every sequence entry of the index and their JSON types (meta may also be null).
_ENTRY_TYPES: dict[str, type | tuple[type, ...]] = {"name": str, "subject": str, "source": str, "split": str,
                                                   "start": int, "length": int, "fps": (int, float)}
#: A stored quaternion shorter than this (|q|² below it) holds no rotation; normalising it gives garbage.
_MIN_QUAT_NORM2 = 1e-4
#: Frames per block of the quaternion-length check (bounds its temporary array on GB-sized caches).
_CHECK_BLOCK_FRAMES = 1 << 18


def _check_entries(path: Path, entries: list) -> int:
    """Every index entry typed and in order (one line naming the sequence otherwise); returns the total frames."""
    expected_start = 0
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise InputFileError(path, f"corrupt prosip cache: sequence #{i} of the index is not an object")
        label = repr(e["name"]) if isinstance(e.get("name"), str) else f"#{i}"
        for key, kind in _ENTRY_TYPES.items():
            if key not in e:
                raise InputFileError(path, f"corrupt prosip cache: sequence {label} has no {key}")
            if not isinstance(e[key], kind) or isinstance(e[key], bool):
                raise InputFileError(path, f"corrupt prosip cache: sequence {label} has {key} {e[key]!r} "
                                           "of the wrong type")
        if not (math.isfinite(e["fps"]) and e["fps"] > 0):
            raise InputFileError(path, f"corrupt prosip cache: sequence {label} has fps {e['fps']!r} "
                                       "(must be positive)")
        if not isinstance(e.get("meta") or {}, dict):
            raise InputFileError(path, f"corrupt prosip cache: sequence {label} has a meta that is not an object")
        if e["start"] != expected_start or e["length"] < 0:
            raise InputFileError(path, f"corrupt prosip cache: bad offsets for sequence {label}")
        expected_start += e["length"]
    return expected_start


def _check_values(path: Path, entries: list[dict], arrays: dict[str, np.ndarray]) -> None:
    """No NaN/inf in any array and no zero-length quaternion: else metrics come out as silent garbage.

    One float64 sum per array finds any non-finite value without a temporary array (finite float32 values
    cannot overflow it); only a failing array is searched for its first bad frame.
    """
    starts = [e["start"] for e in entries]

    def where(frame: int) -> str:
        e = entries[bisect.bisect_right(starts, frame) - 1]
        return f"sequence {e['name']!r}, frame {frame - e['start']}"

    for name, values in arrays.items():
        if not math.isfinite(float(values.sum(dtype=np.float64))):
            bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
            raise InputFileError(path, f"corrupt prosip cache: {name} holds non-finite values "
                                       f"({where(int(np.flatnonzero(bad)[0]))})")
    for name in ("pose_quat", "ori_quat"):
        quats = arrays[name]
        for first in range(0, len(quats), _CHECK_BLOCK_FRAMES):
            block = quats[first:first + _CHECK_BLOCK_FRAMES]
            short = (np.einsum("...i,...i->...", block, block) < _MIN_QUAT_NORM2).any(axis=-1)
            if short.any():
                raise InputFileError(path, f"corrupt prosip cache: {name} holds a zero-length quaternion "
                                           f"({where(first + int(np.flatnonzero(short)[0]))})")


def load_sequences(path: str | Path, split: str | None = None) -> list[ImuSequence]:
    """The cached sequences of one split ("train", "test", …; None = all), float32, in stored order."""
    path = Path(path)
    index, arrays = _read(path, with_arrays=True)
    entries = index["sequences"]
    if split is not None:
        available = sorted({e["split"] for e in entries})
        if split not in available:
            raise InputFileError(path, f"no sequences in split {split!r} (splits here: "
                                       f"{', '.join(available) or 'none'})")
        entries = [e for e in entries if e["split"] == split]
    out = []
    for e in entries:
        sl = slice(e["start"], e["start"] + e["length"])
        meta = dict(e.get("meta") or {})
        meta["split"] = e["split"]
        out.append(ImuSequence(
            name=e["name"],
            ori=quat_to_matrix(arrays["ori_quat"][sl]).astype(np.float32),
            acc=arrays["acc"][sl],
            pose=quat_to_matrix(arrays["pose_quat"][sl]).astype(np.float32),
            trans=arrays["trans"][sl],
            fps=float(e["fps"]),
            subject=e["subject"],
            source=e["source"],
            meta=meta,
        ))
    return out


def cache_summary(path: str | Path) -> dict[str, Any]:
    """What a cache holds: totals, per split and per source (sequences, frames, minutes, subjects)."""
    path = Path(path)
    index, _ = _read(path, with_arrays=False)

    def tally(entries: list[dict]) -> dict[str, Any]:
        minutes = sum(e["length"] / e["fps"] for e in entries if e["fps"] > 0) / 60.0
        return {"sequences": len(entries), "frames": int(sum(e["length"] for e in entries)),
                "minutes": round(minutes, 3), "subjects": sorted({e["subject"] for e in entries})}

    entries = index["sequences"]
    summary = tally(entries)
    summary["path"] = str(path)
    summary["splits"] = {s: tally([e for e in entries if e["split"] == s])
                         for s in sorted({e["split"] for e in entries})}
    summary["sources"] = {s: tally([e for e in entries if e["source"] == s])
                          for s in sorted({e["source"] for e in entries})}
    summary["info"] = index.get("info", {})
    return summary
