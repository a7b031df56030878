"""prosip-view screenshots for the docs, made the way a user sees them.

    python -m prosip.tools.viewer_screenshot -o docs/viewer_tpose.png                   # the demo's opening T-pose
    python -m prosip.tools.viewer_screenshot --view side -o docs/viewer_tpose_side.png  # ... from its right

Plays a recording through the real daemon (`prosip-replay RECORDING --model MODEL`: every stage from
the frame assembler to the published pose), captures its first `--seconds` of poses
(`prosip.clients.posestream.capture`), plays the capture in a loop in `prosip-view --play` and
screenshots the page in headless Chromium once it has drawn `--min-frames` frames. The demo recording
opens with 3 s of a still T-pose, so the default 2.15 s show what a user sees right after strapping on
the sensors. Needs chromium and the viewer extra (websockets).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from prosip.cli import add_version_argument
from prosip.errors import ProsipError, cli_entry
from prosip.outputs import check_output_file, write_bytes
from prosip.tools.demo import demo_recording_path


def capture_replay(recording: Path, model: Path | None, seconds: float, out: Path) -> int:
    """The first `seconds` of poses that `prosip-replay recording` publishes, written to `out`."""
    from prosip.clients.posestream import capture
    from prosip.tools.soak import free_tcp_endpoint

    endpoint = free_tcp_endpoint()
    command = [sys.executable, "-c", "from prosip.daemon.main import replay_main; raise SystemExit(replay_main())",
               str(recording), "--endpoint", endpoint, "--log-level", "warning"]
    if model is not None:
        command += ["--model", str(model)]
    with tempfile.TemporaryFile(mode="w+") as log:
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log, text=True)
        try:
            poses = capture(endpoint, out, frames=round(seconds * 60), idle_timeout_s=30.0)
        finally:
            proc.terminate()
            proc.wait(timeout=20)
        if poses == 0:
            log.seek(0)
            lines = log.read().strip().splitlines()
            raise ProsipError(f"prosip-replay {recording} published no pose" + (f": {lines[-1]}" if lines else ""))
    return poses


def screenshot_capture(capture_path: Path, min_frames: int, window: tuple[int, int], view: str = "front") -> bytes:
    """PNG of prosip-view playing `capture_path` from the camera `view`, after the page drew `min_frames` frames."""
    from prosip.clients.viewer import launch
    from prosip.tools.browser import open_page

    viewer, url = launch(port=0, play=capture_path)
    try:
        with open_page(url, window=window) as page:
            page.set_viewport(*window)
            page.wait_for(f"window.prosip && window.prosip.webgl && window.prosip.frames > {min_frames}", timeout=60)
            errors = page.evaluate("window.prosip.errors")
            if errors:
                raise ProsipError(f"the viewer page reported errors: {errors}")
            page.click(f"#{view}")
            page.wait_for(f"window.prosip.drawn > {page.evaluate('window.prosip.drawn') + 2}", timeout=30)
            return page.screenshot_png()
    finally:
        viewer.terminate()
        viewer.wait(timeout=10)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m prosip.tools.viewer_screenshot",
                                     description=__doc__.splitlines()[0])
    add_version_argument(parser)
    parser.add_argument("--recording", type=Path, default=None,
                        help="a prosipd recording (default: the bundled demo recording)")
    parser.add_argument("--model", type=Path, help="pose model (default: prosipd's, the packaged default model)")
    parser.add_argument("--seconds", type=float, default=2.15,
                        help="how much of the recording's pose stream to capture and play (default 2.15 s)")
    parser.add_argument("--min-frames", type=int, default=30, help="frames the page draws before the screenshot")
    parser.add_argument("--view", choices=("front", "side", "back"), default="front",
                        help="the viewer's camera button to press before the screenshot (default front)")
    parser.add_argument("--size", default="1000x700", help="the page's size in pixels, WIDTHxHEIGHT (default 1000x700)")
    parser.add_argument("--keep-capture", type=Path, metavar="FILE", help="also keep the captured pose stream")
    parser.add_argument("-o", "--output", type=Path, required=True, help="PNG to write")
    return parser


@cli_entry("viewer_screenshot")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.recording = args.recording or demo_recording_path()
    if not args.recording.is_file():
        raise ProsipError(f"{args.recording}: recording not found")
    if args.model is not None and not args.model.is_file():
        raise ProsipError(f"{args.model}: model not found")
    if not 0 < args.seconds <= 600:
        raise ProsipError(f"--seconds {args.seconds:g}: expected more than 0 and at most 600")
    try:
        window = tuple(int(v) for v in args.size.lower().split("x"))
        if len(window) != 2 or min(window) < 100:
            raise ValueError
    except ValueError:
        raise ProsipError(f"--size {args.size!r}: expected WIDTHxHEIGHT, each at least 100") from None
    check_output_file(args.output, "a screenshot")  # before the replay and the browser run
    with tempfile.TemporaryDirectory(prefix="prosip-screenshot-") as tmp:
        capture_path = args.keep_capture or Path(tmp) / "replay.posestream"
        poses = capture_replay(args.recording, args.model, args.seconds, capture_path)
        png = screenshot_capture(capture_path, args.min_frames, window, args.view)
    write_bytes(args.output, png, "a screenshot")
    print(f"viewer_screenshot: {poses} poses of {args.recording.name} "
          f"({args.model or 'the packaged default model'}) -> {args.output} ({len(png):,} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
