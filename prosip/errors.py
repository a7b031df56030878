"""User-facing errors: one line that names the file, field or sensor, and a non-zero exit."""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

F = TypeVar("F", bound=Callable[..., int | None])


class ProsipError(Exception):
    """A problem the user can fix (bad file, bad argument, missing device).

    The message must be one line and name what is wrong; CLIs print it without a traceback.
    """

    exit_code = 2


class InputFileError(ProsipError):
    """A file the user gave us is unreadable, truncated or of the wrong kind."""

    def __init__(self, path: str | Path, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)
        self.problem = problem


def refuse_directory(path: str | Path, what: str) -> None:
    """Raise "PATH: is a directory, not a WHAT" for a folder given as a file ("not found" would mislead)."""
    if Path(path).is_dir():
        raise InputFileError(path, f"is a directory, not a {what}")


class ContractError(ProsipError):
    """A model or calibration does not match what the pipeline was configured for."""


class DeviceError(ProsipError):
    """A device could not be opened or spoke an unexpected protocol."""


def cli_entry(prog: str) -> Callable[[F], F]:
    """Wrap a console-script main so user mistakes print one line and exit non-zero."""

    def decorate(main: F) -> F:
        @functools.wraps(main)
        def wrapper(*args, **kwargs):
            try:
                code = main(*args, **kwargs)
            except ProsipError as exc:
                print(f"{prog}: error: {exc}", file=sys.stderr)
                return exc.exit_code
            except KeyboardInterrupt:
                logging.getLogger(prog).info("interrupted")
                return 130
            return 0 if code is None else code

        return wrapper  # type: ignore[return-value]

    return decorate
