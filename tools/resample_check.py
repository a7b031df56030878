"""What resampling a 24/30 fps capture to 60 Hz does to its synthetic accelerations, measured on CMU.

A 120 Hz CMU clip is taken down to 30 or 24 fps and back up to 60 Hz (slerp / lerp, as the importer
does for bandai and ReActIdle), and its virtual IMUs are compared with those of the clip at 60 Hz:
relative RMS difference of the accelerations and the ratio of their 99th percentiles. Orientations
are only interpolated, so they are not compared.

    python -m prosip.tools.resample_check [CMU_DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from prosip.motion.augment import resample
from prosip.motion.body import builtin_body
from prosip.motion.imu import synthesize
from prosip.motion.load import load_motion

TRIALS = ("02/02_01.amc", "16/16_01.bvh", "05/05_01.bvh")  # a walk, a jump, a dance


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    cmu = Path(args[0]) if args else Path(__file__).resolve().parents[2] / "shared" / "data" / "cmu"
    body = builtin_body()
    print("| trial | source rate | relative RMS difference of the accelerations | 99th percentile, resampled / 60 Hz |")
    print("|---|---|---|---|")
    for trial in TRIALS:
        clip = load_motion(cmu / trial)
        reference = synthesize(clip, body, None).acc
        for fps in (30.0, 24.0):
            again = synthesize(resample(resample(clip, fps), 60.0), body, None).acc
            n = min(len(again), len(reference))
            a, b = reference[8 : n - 8], again[8 : n - 8]
            rel = np.sqrt(((a - b) ** 2).sum(-1).mean()) / np.sqrt((a**2).sum(-1).mean())
            peak = np.percentile(np.linalg.norm(b, axis=-1), 99) / np.percentile(np.linalg.norm(a, axis=-1), 99)
            print(f"| {trial} | {fps:g} fps | {rel:.3f} | {peak:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
