"""How far a model's sensored bones stray from their sensors, and what capping that would do.

    python -m prosip.tools.sensor_caps --cache cache/cmu_eval.npz --split val [--model M.onnx] [--caps 3,5,8,12,20]

The five sensored bones (forearms, lower legs, head) are the network's correction of its calibrated sensor
readings; `prosip-eval --sensor-cap DEG` keeps each within DEG of its sensor copy. The model runs once per
sequence (online protocol), every cap is applied to the same outputs, and the table gives each sensored bone's
global angular error (mean over frames, then over sequences: `prosip-eval`'s "sensored bones" group), for the
sensor copy, the model and each cap, over the split and per subject (docs/RESULTS.md, "After v7").
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np

from prosip.errors import cli_entry
from prosip.evaluation.protocol import cap_sensored_bones
from prosip.evaluation.references import SENSORED_OUTPUTS, sensor_copy
from prosip.features import pose_targets
from prosip.rotations import geodesic_angle

BONES = ("left forearm", "right forearm", "left shin", "right shin", "head")


def _bone_errors(estimate: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(5,) mean global angular error (deg) of each sensored bone over the frames."""
    return np.degrees(geodesic_angle(estimate, true)).mean(axis=0)


def sweep(model, sequences, caps: list[float]) -> tuple[list[str], dict[str, dict[str, np.ndarray]]]:
    """Row labels, and per row {"all" | subject: (5,) errors averaged over sequences}."""
    labels = ["sensor copy", "model"] + [f"cap {c:g}°" for c in caps]
    per_seq: dict[str, list[tuple[str, np.ndarray]]] = defaultdict(list)
    for seq in sequences:
        ori = np.asarray(seq.ori, dtype=np.float64)
        reduced = np.asarray(model.predict_reduced(seq.ori, seq.acc), dtype=np.float64)
        true = pose_targets(np.asarray(seq.pose)).astype(np.float64)[:, list(SENSORED_OUTPUTS)]
        rows = [sensor_copy(ori), reduced[:, list(SENSORED_OUTPUTS)]]
        rows += [cap_sensored_bones(reduced, ori, c)[:, list(SENSORED_OUTPUTS)] for c in caps]
        for label, estimate in zip(labels, rows, strict=True):
            per_seq[label].append((seq.subject, _bone_errors(estimate, true)))
    table = {}
    for label, items in per_seq.items():
        groups = {"all": [e for _, e in items]}
        for subject, err in items:
            groups.setdefault(subject, []).append(err)
        table[label] = {key: np.mean(errs, axis=0) for key, errs in groups.items()}
    return labels, table


def _caps(text: str) -> list[float]:
    try:
        caps = [float(c) for c in text.split(",") if c.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated degrees, got {text!r}") from None
    if not caps or any(not c > 0 for c in caps):
        raise argparse.ArgumentTypeError(f"each cap must be positive degrees, got {text!r}")
    return caps


def main(argv: list[str] | None = None) -> int:
    """`python -m prosip.tools.sensor_caps`: the sensored bones' error per cap, as a Markdown table."""
    from prosip.evaluation.cli import load_split
    from prosip.evaluation.evaluate import load_model

    parser = argparse.ArgumentParser(prog="python -m prosip.tools.sensor_caps", description=main.__doc__)
    parser.add_argument("--cache", required=True, help="prepared cache (prosip-prepare)")
    parser.add_argument("--split", default="test", help="split to evaluate (default: test)")
    parser.add_argument("--model", default=None, help="pose ONNX model (default: the packaged one)")
    parser.add_argument("--caps", type=_caps, default=[1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0], metavar="DEG,DEG",
                        help="caps to apply (degrees; default 1,2,3,5,8,12,20)")

    @cli_entry("sensor_caps")
    def run() -> int:
        args = parser.parse_args(argv)
        from prosip.daemon.pipeline import default_model_path

        model = load_model(args.model or default_model_path())
        sequences = load_split(args.cache, args.split)
        labels, table = sweep(model, sequences, args.caps)
        subjects = sorted(k for k in table["model"] if k != "all")
        print(f"{args.cache} split {args.split}: {len(sequences)} sequences; sensored bones' global angular error "
              "(deg), mean over frames then sequences")
        print("| estimate | " + " | ".join(BONES) + " | mean | " + " | ".join(f"subject {s}" for s in subjects) + " |")
        print("|---" * (len(BONES) + 2 + len(subjects)) + "|")
        for label in labels:
            row = table[label]
            cells = [f"{v:.2f}" for v in row["all"]] + [f"**{row['all'].mean():.3f}**"]
            cells += [f"{row[s].mean():.2f}" for s in subjects]
            print(f"| {label} | " + " | ".join(cells) + " |")
        return 0

    return run()


if __name__ == "__main__":
    raise SystemExit(main())
