"""prosip-eval: the field's metrics for one or more models on a prepared cache (Table 1, Fig. 4, 5, 7).

    prosip-eval MODEL [MODEL ...] --cache cache.npz [--split test] [--online|--offline]
                [--smpl SMPL_male.pkl] [--out DIR] [--threads N] [--label NAME ...]

MODEL is an exported ONNX file (run through the daemon's own poser) or a training checkpoint.
The table goes to stdout; with --out, DIR gets results.md, results.json and the figures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from prosip.cli import add_version_argument, non_negative_int, positive_float, positive_int
from prosip.errors import InputFileError, ProsipError, cli_entry, refuse_directory
from prosip.evaluation import plots
from prosip.evaluation.evaluate import check_protocol, evaluate_sequences, load_model
from prosip.evaluation.metrics import root_relative
from prosip.evaluation.protocol import KNEE_HINGE_KEEPS, KneeHinged, MirrorAveraged, SensorCapped, TiltUpright
from prosip.evaluation.report import ModelEvaluation, full_report, write_outputs
from prosip.outputs import check_output_folder
from prosip.types import ImuSequence


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="prosip-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version_argument(p)
    p.add_argument("models", nargs="+", metavar="MODEL", help="exported .onnx model(s) or training checkpoint(s)")
    p.add_argument("--cache", required=True, help="prepared cache file (prosip-prepare)")
    p.add_argument("--split", default="test", help="which split of the cache to evaluate (default: test; all: every "
                                                   "sequence)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--online", dest="protocol", action="store_const", const="online",
                      help="20 past / 1 current / 5 future frames per output, the paper's Table 1 (default)")
    mode.add_argument("--offline", dest="protocol", action="store_const", const="offline",
                      help="whole sequence through the bidirectional network at once")
    p.set_defaults(protocol="online")
    p.add_argument("--smpl", help="SMPL model file (.pkl/.npz) for the mesh vertex error; skipped without it")
    p.add_argument("--out", help="folder for results.md, results.json and the figures")
    p.add_argument("--label", action="append", default=None,
                   help="name of each model in tables and plots (repeat once per MODEL; default: file name)")
    p.add_argument("--threads", type=positive_int, default=1, help="CPU threads per model (default 1)")
    p.add_argument("--sequence", help="sequence for the error-over-time and skeleton figures (default: longest)")
    p.add_argument("--only", action="store_true", help="evaluate only the --sequence (quick figures of one motion)")
    p.add_argument("--histogram", metavar="LABEL,LABEL",
                   help="models (by label) in the error histogram, e.g. learned vs fixed prior (default: all)")
    p.add_argument("--render-frames", type=positive_int, default=5, help="frames in the skeleton figure (default 5)")
    p.add_argument("--prior-samples", type=non_negative_int, default=0, metavar="S",
                   help="also draw S poses from the learned prior of the first model (a checkpoint, not an .onnx; "
                        "needs --out; Fig. 7; default 0: none)")
    p.add_argument("--mirror-average", action="store_true",
                   help="test-time augmentation: every model also on the left/right mirrored input, the two poses "
                        "averaged (twice the inference; not what the daemon runs)")
    p.add_argument("--knee-hinge", choices=KNEE_HINGE_KEEPS,
                   help="experiment: every predicted knee made a pure hinge, keeping the shin or the thigh as "
                        "predicted (not what the daemon runs)")
    p.add_argument("--sensor-cap", type=positive_float, metavar="DEG",
                   help="experiment: every sensored bone kept within DEG degrees of its calibrated sensor "
                        "(not what the daemon runs)")
    p.add_argument("--tilt-upright", action="store_true",
                   help="ablation: every model given readings turned so that the pelvis tilt reads upright (the "
                        "root-relative values unchanged): what a prosip63 model's tilt input brings")
    p.add_argument("--no-plots", action="store_true", help="write only the table and the JSON")
    p.add_argument("--no-references", action="store_true",
                   help="leave out the reference rows (sensor copy, mean pose of the cache's train split)")
    p.add_argument("--no-static", action="store_true", help="leave out the static-pose check")
    p.add_argument("--no-per-trial", action="store_true", help="leave the per-trial table out of stdout")
    p.add_argument("--limit", type=non_negative_int, default=0,
                   help="evaluate only the first N sequences (quick checks; default 0: all)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def load_body(smpl: str | None):
    """The mesh body from an SMPL file when given, else the built-in skeleton (VPE then skipped)."""
    from prosip.motion.body import builtin_body, load_smpl

    if smpl:
        return load_smpl(smpl), f"SMPL ({Path(smpl).name}, mean shape, no pose blendshapes)"
    return builtin_body(), "built-in SMPL-24 skeleton (no mesh)"


def load_split(cache: str, split: str, limit: int = 0) -> list[ImuSequence]:
    from prosip.motion.cache import load_sequences

    path = Path(cache)
    refuse_directory(path, "prosip cache")
    if not path.is_file():
        raise InputFileError(path, "cache file not found (build one with prosip-prepare)")
    try:
        sequences = list(load_sequences(path, None if split == "all" else split))
    except InputFileError as exc:  # a cache prepared without a split: say how to get one, or how to use it whole
        if "no sequences in split" not in exc.problem:
            raise
        raise InputFileError(path, f"{exc.problem}; evaluate every sequence with --split all, or prepare the "
                                   "cache with a test split (prosip-prepare ... --test-subjects A,B)") from None
    if not sequences:
        raise InputFileError(path, f"split {split!r} has no sequences")
    sequences.sort(key=lambda s: (s.subject, s.name))
    return sequences[:limit] if limit > 0 else sequences


def _labels(args: argparse.Namespace) -> list[str]:
    if args.label is None:
        labels = [Path(m).stem for m in args.models]
    elif len(args.label) != len(args.models):
        raise ProsipError(f"--label given {len(args.label)} time(s) for {len(args.models)} model(s)")
    else:
        labels = list(args.label)
    if len(set(labels)) != len(labels):
        raise ProsipError(f"model labels must differ (got {', '.join(labels)}); use --label")
    return labels


def _render_frames(num_frames: int, count: int) -> list[int]:
    """Evenly spread frames, away from the very start and end."""
    count = max(1, min(count, num_frames))
    return [int(x) for x in np.linspace(0.1 * (num_frames - 1), 0.9 * (num_frames - 1), count).round()]


def write_figures(evaluations: list[ModelEvaluation], poses: dict[str, dict[str, np.ndarray]],
                  focus: ImuSequence, body, out: Path, render_frames: int,
                  histogram: list[str] | None = None) -> list[Path]:
    """Fig. 5 histogram, per-joint bars, error over time and Fig. 4 skeletons into out/."""
    written = []
    per_frame = {ev.label: np.concatenate([s.frame_jae for s in ev.sequences]) for ev in evaluations
                 if not histogram or ev.label in histogram}
    written.append(plots.error_histogram(per_frame, out / "error_histogram.png",
                                         title="Per-frame JAE, all test frames (cf. paper Fig. 5)"))
    per_joint = {ev.label: {"angle_deg": np.mean([s.joint_jae for s in ev.sequences], axis=0),
                            "position_cm": np.mean([s.joint_jpe for s in ev.sequences], axis=0)}
                 for ev in evaluations}
    written.append(plots.per_joint_bars(per_joint, out / "per_joint_error.png"))
    curves = {}
    for ev in evaluations:
        seq_result = next(s for s in ev.sequences if s.name == focus.name)
        curves[ev.label] = {"jae": seq_result.frame_jae, "jpe": seq_result.frame_jpe}
    written.append(plots.error_over_time(curves, focus.fps, out / "error_over_time.png",
                                         title=f"Error over time: {focus.name} (subject {focus.subject})"))
    _, true_joints = body.forward(root_relative(focus.pose))
    predicted = {label: body.forward(root_relative(p[focus.name]))[1] for label, p in poses.items()}
    written.append(plots.skeleton_frames(true_joints, predicted, _render_frames(len(focus), render_frames),
                                         focus.fps, out / "skeletons.png",
                                         title=f"{focus.name}: true (grey) vs predicted, {evaluations[0].protocol}"))
    return written


def write_prior_samples(model_path: str, focus: ImuSequence, body, out: Path, num_samples: int,
                        threads: int) -> Path:
    """Fig. 7: poses decoded from z ~ p_φ(z|X) at one frame of the focus sequence."""
    from prosip.evaluation.adapters import sample_prior_poses

    frame = _render_frames(len(focus), 1)[0]
    mean_pose, samples = sample_prior_poses(model_path, focus, frame, num_samples, threads=threads)
    _, true_joints = body.forward(root_relative(focus.pose[frame : frame + 1]))
    _, mean_joints = body.forward(root_relative(mean_pose[None]))
    _, sample_joints = body.forward(root_relative(samples))
    return plots.prior_samples(true_joints[0], mean_joints[0], sample_joints, out / "prior_samples.png",
                               title=f"{focus.name}, t = {frame / focus.fps:.2f} s: samples from p(z|X) "
                                     "(whole-sequence context)")


def static_pose_errors(model, body) -> dict[str, np.ndarray]:
    """Per static pose: (24,) global angular error of each joint, averaged over the held frames."""
    from prosip.evaluation.metrics import frame_errors
    from prosip.evaluation.protocol import predict_pose
    from prosip.evaluation.static_poses import static_pose_sequences

    out = {}
    for seq in static_pose_sequences():
        errors = frame_errors(predict_pose(model, seq, "online"), seq.pose, body, fps=seq.fps, with_mesh=False)
        out[seq.name.removeprefix("static/")] = errors.angle_deg.mean(axis=0)
    return out


def reference_evaluations(args: argparse.Namespace, sequences: list[ImuSequence], body,
                          body_name: str) -> list[ModelEvaluation]:
    """The sensor-copy and mean-pose rows, on the same sequences (mean pose of the cache's train split)."""
    from prosip.evaluation.references import MeanPoseModel, SensorCopyModel, mean_pose
    from prosip.motion.cache import cache_summary, load_sequences

    splits = cache_summary(args.cache)["splits"]
    source = "train" if "train" in splits else args.split
    pose = mean_pose(load_sequences(args.cache, source) if source != args.split else sequences)
    out = []
    for label, model in (("sensor copy", SensorCopyModel(pose)), ("mean pose", MeanPoseModel(pose))):
        ev, _ = evaluate_sequences(model, sequences, body, protocol=args.protocol, label=label,
                                   model_path=f"{model.contract.graph} (mean pose of split {source!r})",
                                   split=args.split, cache=str(args.cache), body_name=body_name)
        ev.reference = True
        out.append(ev)
    return out


@cli_entry("prosip-eval")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.prior_samples > 0 and Path(args.models[0]).suffix == ".onnx":
        raise ProsipError(f"--prior-samples needs a training checkpoint as the first MODEL; {args.models[0]} is an "
                          "ONNX export, which has no prior to sample")
    if args.prior_samples > 0 and (not args.out or args.no_plots):
        raise ProsipError("--prior-samples draws a figure: give --out DIR (and leave out --no-plots)")
    if args.out:
        check_output_folder(args.out, "the evaluation results")  # before evaluating, not after it
    labels = _labels(args)
    histogram = [h.strip() for h in args.histogram.split(",")] if args.histogram else None
    unknown = sorted(set(histogram or []) - set(labels))
    if unknown:
        raise ProsipError(f"--histogram names unknown label(s) {', '.join(unknown)} (labels: {', '.join(labels)})")
    models = [load_model(m, threads=args.threads) for m in args.models]
    check_protocol(models, args.models, args.protocol)
    if args.mirror_average:
        models = [MirrorAveraged(m) for m in models]
    if args.knee_hinge:
        models = [KneeHinged(m, args.knee_hinge) for m in models]
    if args.sensor_cap:
        models = [SensorCapped(m, args.sensor_cap) for m in models]
    if args.tilt_upright:
        models = [TiltUpright(m) for m in models]
    sequences = load_split(args.cache, args.split, args.limit)
    body, body_name = load_body(args.smpl)
    if args.sequence:
        matches = [s for s in sequences if s.name == args.sequence]
        if not matches:
            raise ProsipError(f"--sequence {args.sequence!r} is not in split {args.split!r} of {args.cache}")
        focus = matches[0]
        if args.only:
            sequences = [focus]
    elif args.only:
        raise ProsipError("--only needs --sequence NAME")
    else:
        focus = max(sequences, key=len)
    evaluations, poses = [], {}
    for label, path, model in zip(labels, args.models, models, strict=True):
        ev, kept = evaluate_sequences(model, sequences, body, protocol=args.protocol, label=label,
                                      model_path=str(path), split=args.split, cache=str(args.cache),
                                      body_name=body_name, keep_poses=lambda s: s.name == focus.name,
                                      progress=not args.quiet)
        evaluations.append(ev)
        poses[label] = kept
    if not args.no_static:
        for model, ev in zip(models, evaluations, strict=True):
            ev.static = static_pose_errors(model, body)
    if not args.no_references:
        for ref in reference_evaluations(args, sequences, body, body_name):
            evaluations.append(ref)
    print(full_report(evaluations, per_trial=not args.no_per_trial), end="")
    if args.out:
        out = Path(args.out)
        written = list(write_outputs(evaluations, out).values())
        if not args.no_plots:
            written += write_figures(evaluations, poses, focus, body, out, args.render_frames, histogram)
            if args.prior_samples > 0:
                written.append(write_prior_samples(args.models[0], focus, body, out, args.prior_samples,
                                                   args.threads))
        print("\nwrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
