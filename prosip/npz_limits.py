"""Check a ``.npz`` archive's declared sizes before numpy allocates anything (zip and header bombs).

``np.load`` trusts two numbers from the file: the zip entry's uncompressed size and the ``.npy``
header's shape. A 1.6 MB archive of deflated zeros can declare 3.2 GB, and a 100-byte header can
declare an 8 TB array (MemoryError, or swapping). `check_npz` reads only the zip directory and each
member's ``.npy`` header and refuses, with one line naming the file and the member:

* an archive that is not a readable zip (truncated, damaged directory);
* a member whose array needs more bytes than the member holds (shape × itemsize must equal the
  member's size minus its header), or an object (pickled) array;
* a stored member larger than the file itself, or a deflated member that expands more than
  ``MAX_INFLATE_RATIO`` times beyond ``INFLATE_FREE_BYTES``;
* a member over ``MAX_MEMBER_BYTES`` or an archive over ``MAX_TOTAL_BYTES`` in total (uncompressed).
"""

from __future__ import annotations

import math
import os
import zipfile
from pathlib import Path

import numpy as np

from prosip.errors import InputFileError

MAX_MEMBER_BYTES = 4 << 30  # one array (a prepared CMU cache's largest array is ~0.5 GB)
MAX_TOTAL_BYTES = 8 << 30  # all arrays of one archive, uncompressed
MAX_INFLATE_RATIO = 200  # deflated members: uncompressed / compressed ...
INFLATE_FREE_BYTES = 64 << 20  # ... above this size (small arrays of zeros compress 1000x legitimately)
_MAX_HEADER = 1 << 16


def _read_header(f, version: tuple[int, int]):
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(f, max_header_size=_MAX_HEADER)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(f, max_header_size=_MAX_HEADER)
    reader = getattr(np.lib.format, "_read_array_header", None)
    if reader is None:
        raise ValueError(f"unsupported .npy format version {version}")
    return reader(f, version, max_header_size=_MAX_HEADER)


def check_npz(path: str | Path, kind: str = ".npz") -> None:
    """Raise InputFileError when the archive's declared sizes are inconsistent or beyond the limits.

    `kind` names the file in messages ("AMASS .npz", "prosip cache", …)."""
    path = Path(path)
    try:
        archive_size = os.stat(path).st_size
        with zipfile.ZipFile(path) as zf:
            total = 0
            for info in zf.infolist():
                where = f"member {info.filename[:80]!r}"
                size = info.file_size
                total += size
                if size > MAX_MEMBER_BYTES or total > MAX_TOTAL_BYTES:
                    raise InputFileError(path, f"{where} declares {size} bytes (limit {MAX_MEMBER_BYTES} per array, "
                                               f"{MAX_TOTAL_BYTES} per file)")
                if info.compress_type == zipfile.ZIP_STORED:
                    if size != info.compress_size or size > archive_size:
                        raise InputFileError(path, f"{where} declares {size} bytes but the file has {archive_size}")
                elif size > max(INFLATE_FREE_BYTES, MAX_INFLATE_RATIO * info.compress_size):
                    raise InputFileError(path, f"{where} declares {size} bytes from {info.compress_size} compressed "
                                               f"(over {MAX_INFLATE_RATIO}x: a zip bomb?)")
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    shape, _fortran, dtype = _read_header(f, version)
                    header = f.tell()
                if dtype.hasobject:
                    raise InputFileError(path, f"{where} is an object array (pickled data is not loaded)")
                need = math.prod(shape) * dtype.itemsize
                if need != size - header:
                    raise InputFileError(path, f"{where} declares shape {tuple(shape)} {dtype.str} ({need} bytes) "
                                               f"but holds {size - header} bytes")
    except InputFileError:
        raise
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except IsADirectoryError:
        raise InputFileError(path, f"is a directory, expected a {kind} file") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError, OSError, NotImplementedError,
            RuntimeError, OverflowError) as exc:
        text = " ".join(str(exc).split())[:160]
        raise InputFileError(path, f"unreadable or truncated {kind} ({type(exc).__name__}: {text})") from None
