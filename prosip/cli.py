"""What every prosip command shares: ``--version``, Ctrl-C at start-up, progress output.

* ``add_version_argument(parser)``: ``--version`` prints the package version and the model contract
  version (the ONNX metadata this build reads and writes, prosip.contract).
* ``positive_int``, ``non_negative_int``, ``finite_float``, ``positive_float``, ``non_negative_float``,
  ``float_in(low, high)``: argparse ``type=`` checks, so every command refuses a nonsense number alike.
* The console scripts of pyproject.toml point at the launchers below, not at each ``main``: a launcher
  imports its command inside a ``KeyboardInterrupt`` guard, so Ctrl-C while a command is still
  starting up (``prosip-train`` importing torch, say) exits 130 with one line instead of a traceback.
  Once ``main`` runs, ``prosip.errors.cli_entry`` does the same.
* ``progress_bar(...)``: a tqdm bar on a terminal; when stderr is a pipe or a file (CI logs, ``nohup``,
  ``2> log``) the same bar as one plain line every `interval` seconds (and at the start and the end),
  so a long step shows it is alive without filling the log with carriage returns.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from collections.abc import Callable
from typing import Any, TextIO

from prosip import __version__

#: Seconds between two progress lines when the output is not a terminal.
LOG_PROGRESS_INTERVAL_S = 30.0


def version_text(prog: str) -> str:
    """``prosip-eval 0.1.0 (model contract 1)``: what ``--version`` prints."""
    from prosip.contract import CONTRACT_VERSION

    return f"{prog} {__version__} (model contract {CONTRACT_VERSION})"


def add_version_argument(parser: argparse.ArgumentParser) -> None:
    """Give a command's parser ``--version`` (package version + model contract version)."""
    parser.add_argument("--version", action="version", version=version_text(parser.prog),
                        help="print the prosip version and the model contract version, then exit")


# --- option values ---------------------------------------------------------------------------
# ``type=`` functions shared by the commands, so a nonsense number ("--batch 0", "--fps nan") is refused by
# argparse in one line naming the option, and every command words the same check the same way.


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number")
    return value


def _bounded(parse: Callable[[str], float], ok: Callable[[float], bool], rule: str, doc: str) -> Callable[[str], Any]:
    """A ``type=`` that parses with `parse` and refuses values failing `ok` with "TEXT: must be RULE"."""
    def check(text: str):
        value = parse(text)
        if not ok(value):
            raise argparse.ArgumentTypeError(f"{text!r}: must be {rule}")
        return value

    check.__doc__ = doc
    check.__name__ = f"number that is {rule}"
    return check


positive_int = _bounded(_whole, lambda v: v >= 1, "at least 1", "A whole number >= 1 (counts, sizes, threads).")
non_negative_int = _bounded(_whole, lambda v: v >= 0, "0 or more",
                            "A whole number >= 0 (for options whose help says what 0 means).")
finite_float = _bounded(_finite, lambda v: True, "finite", "Any finite number (no nan, no inf).")
positive_float = _bounded(_finite, lambda v: v > 0, "a positive number",
                          "A finite number > 0 (rates, learning rates, durations).")
non_negative_float = _bounded(_finite, lambda v: v >= 0, "a finite number >= 0",
                              "A finite number >= 0 (for options whose help says what 0 means).")


def float_in(low: float, high: float, unit: str = "") -> Callable[[str], float]:
    """A ``type=`` for a finite number in low..high (inclusive), e.g. a body height in metres."""
    suffix = f" {unit}" if unit else ""

    def parse(text: str) -> float:
        value = _finite(text)
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text!r}: must be {low:g}..{high:g}{suffix}")
        return value

    parse.__name__ = f"number in {low:g}..{high:g}"
    return parse


# --- progress ----------------------------------------------------------------------------------


class _LineStream:
    """A text stream for tqdm off a terminal: every refresh becomes one line, no carriage returns."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        line = text.replace("\r", "").strip()
        if line:
            self._stream.write(line + "\n")
            self._stream.flush()
        return len(text)

    def flush(self) -> None:
        self._stream.flush()


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def progress_bar(iterable: Any = None, *, file: TextIO | None = None, disable: bool = False,
                 interval: float | None = None, **kwargs: Any):
    """A tqdm bar that also reports when `file` (default stderr) is not a terminal.

    `interval` (seconds between lines off a terminal) defaults to ``PROSIP_PROGRESS_INTERVAL`` from the
    environment, else LOG_PROGRESS_INTERVAL_S. `disable` turns it off (``--no-progress``, ``--quiet``).
    """
    from tqdm import tqdm

    stream = sys.stderr if file is None else file
    if disable or _is_terminal(stream):
        return tqdm(iterable, file=stream, disable=disable, **kwargs)
    if interval is None:
        try:
            interval = float(os.environ.get("PROSIP_PROGRESS_INTERVAL", LOG_PROGRESS_INTERVAL_S))
        except ValueError:
            interval = LOG_PROGRESS_INTERVAL_S
    for terminal_only in ("dynamic_ncols", "mininterval", "maxinterval", "miniters", "ascii"):
        kwargs.pop(terminal_only, None)
    kwargs["leave"] = True  # a log keeps the last line (a terminal bar may vanish when done)
    kwargs.setdefault("ncols", 100)
    return tqdm(iterable, file=_LineStream(stream), disable=False, mininterval=interval, maxinterval=interval,
                miniters=1, ascii=True, **kwargs)


# --- console-script launchers ----------------------------------------------------------------------


def _launcher(prog: str, target: str) -> Callable[[], int]:
    module_name, _, function = target.partition(":")

    def launch() -> int:
        try:
            main = getattr(importlib.import_module(module_name), function)
            return main()
        except KeyboardInterrupt:
            print(f"{prog}: interrupted", file=sys.stderr)
            return 130

    launch.__name__ = launch.__qualname__ = prog.replace("-", "_")
    launch.__doc__ = f"Console script {prog}: {target}, with Ctrl-C during start-up handled."
    return launch


#: Every console script (pyproject.toml [project.scripts] points each name at the launcher below).
COMMANDS: dict[str, str] = {
    "prosipd": "prosip.daemon.main:main",
    "prosip-replay": "prosip.daemon.main:replay_main",
    "prosip-calibrate": "prosip.calibration.cli:main",
    "prosip-train": "prosip.models.train:main",
    "prosip-export": "prosip.models.export:main",
    "prosip-eval": "prosip.evaluation.cli:main",
    "prosip-prepare": "prosip.motion.prepare:main",
    "prosip-render": "prosip.tools.render_clip:main",
    "prosip-hub-sim": "prosip.tools.hub_sim:main",
    "prosip-bench": "prosip.tools.bench:main",
    "prosip-keys": "prosip.tools.keys:main",
    "prosip-view": "prosip.clients.viewer:main",
    "prosip-vmc": "prosip.clients.vmc:main",
    "prosip-export-motion": "prosip.clients.export_motion:main",
    "prosip-train-translation": "prosip.models.translation:train_main",
    "prosip-export-translation": "prosip.models.translation:export_main",
    "prosip-eval-translation": "prosip.evaluation.translation:main",
    "prosip-control": "prosip.clients.control:main",
}

prosipd = _launcher("prosipd", COMMANDS["prosipd"])
replay = _launcher("prosip-replay", COMMANDS["prosip-replay"])
calibrate = _launcher("prosip-calibrate", COMMANDS["prosip-calibrate"])
train = _launcher("prosip-train", COMMANDS["prosip-train"])
export = _launcher("prosip-export", COMMANDS["prosip-export"])
evaluate = _launcher("prosip-eval", COMMANDS["prosip-eval"])
prepare = _launcher("prosip-prepare", COMMANDS["prosip-prepare"])
render = _launcher("prosip-render", COMMANDS["prosip-render"])
hub_sim = _launcher("prosip-hub-sim", COMMANDS["prosip-hub-sim"])
bench = _launcher("prosip-bench", COMMANDS["prosip-bench"])
keys = _launcher("prosip-keys", COMMANDS["prosip-keys"])
view = _launcher("prosip-view", COMMANDS["prosip-view"])
vmc = _launcher("prosip-vmc", COMMANDS["prosip-vmc"])
export_motion = _launcher("prosip-export-motion", COMMANDS["prosip-export-motion"])
train_translation = _launcher("prosip-train-translation", COMMANDS["prosip-train-translation"])
export_translation = _launcher("prosip-export-translation", COMMANDS["prosip-export-translation"])
eval_translation = _launcher("prosip-eval-translation", COMMANDS["prosip-eval-translation"])
control = _launcher("prosip-control", COMMANDS["prosip-control"])
