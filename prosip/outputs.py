"""Output files and folders: checked before the work, written atomically, never over a recording.

Every tool that writes a file goes through here, so that

* an unusable output path (a directory given for a file, a file given for a folder, a folder that cannot
  be created or written) fails at once, in one line, *before* a capture the user stood for, a training or
  a benchmark runs (`check_output_file`, `check_output_folder`);
* a full disk, a crash or Ctrl-C never leaves a truncated file in place of the previous one
  (`atomic_output`: a temporary file beside the target, renamed over it only on success, removed on
  failure; an existing device or FIFO such as /dev/null is written in place, never replaced);
* nothing replaces a prosip recording or a pose-stream capture: what the user recorded cannot be made
  again (`refuse_recorded`).

Missing folders on the way to an output are created, as the tools always have, except directly at the
top of the filesystem: ``/runs/x`` typed for ``runs/x`` is refused instead of creating ``/runs``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import msgpack

from prosip.errors import ProsipError
from prosip.recording import MAGIC as RECORDING_MAGIC

#: Bytes read to recognise a recording or a capture (a capture's msgpack header is ~100 bytes).
_SNIFF_BYTES = 4096


class OutputPathError(ProsipError):
    """An output path the tool cannot write: one line naming the path and the reason."""

    def __init__(self, path: str | Path, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)


def recorded_kind(path: str | Path) -> str | None:
    """"a prosip recording" / "a pose-stream capture" when `path` is one, else None."""
    from prosip.clients.posestream import CAPTURE_FORMAT

    try:
        with Path(path).open("rb") as fh:
            head = fh.read(_SNIFF_BYTES)
    except OSError:
        return None
    if head.startswith(RECORDING_MAGIC):
        return "a prosip recording"
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=_SNIFF_BYTES)
    unpacker.feed(head)
    try:
        header = next(unpacker)
    except (StopIteration, ValueError, msgpack.UnpackException):
        return None
    if isinstance(header, dict) and header.get("format") == CAPTURE_FORMAT:
        return "a pose-stream capture"
    return None


def refuse_recorded(path: str | Path, what: str) -> None:
    """OutputPathError when `path` holds a recording or capture that writing `what` would replace."""
    kind = recorded_kind(path)
    if kind is not None:
        raise OutputPathError(path, f"exists and is {kind}, not {what}; refusing to overwrite it")


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _existing_folder(path: Path, target: Path) -> Path:
    """The nearest existing folder at or above `path` (absolute), where missing folders down to it would go."""
    folder = path
    while not folder.exists():
        if folder.parent == folder:
            break
        folder = folder.parent
    if not folder.is_dir():
        raise OutputPathError(target, f"{folder} is a file, not a folder")
    if folder != path and folder.parent == folder:
        missing = path.relative_to(folder).parts[0]
        raise OutputPathError(target, f"folder {folder / missing} does not exist "
                                      "(not creating a folder at the top of the filesystem)")
    return folder


def _probe(folder: Path, target: Path) -> None:
    """Create and remove a file in `folder`: the only test that holds for root and read-only mounts."""
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".prosip-probe-")
    except OSError as exc:
        raise OutputPathError(target, f"cannot write ({_reason(exc)})") from None
    os.close(fd)
    os.unlink(name)


def check_output_file(path: str | Path, what: str) -> Path:
    """Fail now, not after the work, when `path` cannot become a `what` file (see the module docstring)."""
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(path, f"is a directory, not {what}")
    if path.exists():
        if not path.is_file():
            return path  # a device or a FIFO: written in place
        refuse_recorded(path, what)
    _probe(_existing_folder(Path(os.path.realpath(path)).parent, path), path)
    return path


def check_output_folder(path: str | Path, what: str) -> Path:
    """Fail now, not after the work, when `path` cannot become (or be) the folder of `what`."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(path, f"is a file, not a folder for {what}")
    _probe(_existing_folder(Path(os.path.abspath(path)), path), path)
    return path


def make_output_folder(path: str | Path, what: str) -> Path:
    """`check_output_folder`, then create it (and missing parents); OSError becomes one line."""
    path = check_output_folder(path, what)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(path, f"cannot create the folder ({_reason(exc)})") from None
    return path


@contextmanager
def atomic_output(path: str | Path, what: str) -> Iterator[Path]:
    """Yield the path to write `what` to; it replaces `path` only when the block succeeds.

    The temporary file sits beside the target (same filesystem, so the rename is atomic) and keeps the
    target's suffix (writers such as matplotlib pick the format from it). An OSError in the block (ENOSPC,
    EACCES, …) becomes ``PATH: cannot write (reason)`` and the temporary file is removed.
    """
    path = check_output_file(path, what)
    if path.exists() and not path.is_file():
        try:
            yield path
        except OSError as exc:
            raise OutputPathError(path, f"cannot write ({_reason(exc)})") from None
        return
    target = Path(os.path.realpath(path))  # a symlink's target is replaced, not the link
    tmp = target.with_name(f".{target.stem}.tmp{os.getpid()}{target.suffix}")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)  # the data is on disk before the name points at it
        finally:
            os.close(fd)
        os.replace(tmp, target)
    except OSError as exc:
        raise OutputPathError(path, f"cannot write ({_reason(exc)})") from None
    finally:
        with suppress(OSError):
            tmp.unlink(missing_ok=True)


def write_text(path: str | Path, text: str, what: str) -> None:
    """Write `text` to `path` atomically (see `atomic_output`)."""
    with atomic_output(path, what) as tmp:
        tmp.write_text(text)


def write_bytes(path: str | Path, data: bytes | memoryview, what: str) -> None:
    """Write `data` to `path` atomically (see `atomic_output`)."""
    with atomic_output(path, what) as tmp:
        tmp.write_bytes(data)


def check_figure_file(path: str | Path, what: str = "a figure") -> Path:
    """`check_output_file`, and a suffix matplotlib can write (it takes the image format from the suffix)."""
    from matplotlib.backend_bases import FigureCanvasBase

    formats = FigureCanvasBase.get_supported_filetypes()
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in formats:
        raise OutputPathError(path, f"cannot write {what} as {'.' + suffix if suffix else 'a file without a suffix'} "
                                    f"(use one of {', '.join('.' + f for f in sorted(formats))})")
    return check_output_file(path, what)


def save_figure(fig: Any, path: str | Path, what: str = "a figure", **savefig: Any) -> Path:
    """Save a matplotlib figure atomically in the format its suffix names (`check_figure_file`)."""
    path = check_figure_file(path, what)
    with atomic_output(path, what) as tmp:
        fig.savefig(tmp, format=path.suffix.lower().lstrip("."), **savefig)
    return path
