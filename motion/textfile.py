"""Text motion files, plain or compressed: ``.xz``, ``.gz`` and ``.bz2`` are read transparently.

The shared datasets ship their BVH/AMC files xz-compressed; every reader goes through read_text so
that a compressed file is handled wherever a plain one is.
"""

from __future__ import annotations

import bz2
import gzip
import lzma
from pathlib import Path

from prosip.errors import InputFileError

COMPRESSIONS = {".xz": lzma.open, ".gz": gzip.open, ".bz2": bz2.open}


def motion_suffix(path: str | Path) -> str:
    """The format suffix under any compression suffix ("walk.bvh.xz" -> ".bvh"), lower case."""
    path = Path(path)
    if path.suffix.lower() in COMPRESSIONS:
        path = path.with_suffix("")
    return path.suffix.lower()


def motion_stem(path: str | Path) -> str:
    """The file name without its format and compression suffixes ("walk.bvh.xz" -> "walk")."""
    path = Path(path)
    if path.suffix.lower() in COMPRESSIONS:
        path = path.with_suffix("")
    return path.stem


def read_text(path: str | Path, encoding: str = "utf-8") -> str:
    """The decoded text of a plain or compressed file; undecodable bytes become U+FFFD.

    HDM05's AMC files carry a Latin-1 byte in a comment: replacing it keeps every number intact.
    """
    path = Path(path)
    opener = COMPRESSIONS.get(path.suffix.lower())
    try:
        if opener is None:
            return path.read_text(encoding=encoding, errors="replace")
        with opener(path, "rt", encoding=encoding, errors="replace") as fh:
            return fh.read()
    except OSError as exc:
        raise InputFileError(path, f"cannot read: {exc.strerror or exc}") from None
    except (lzma.LZMAError, EOFError, ValueError) as exc:
        raise InputFileError(path, f"cannot decompress ({path.suffix[1:]}): {exc}") from None
