"""Evaluation results: per-sequence metrics, per-subject and pooled summaries, Markdown table and JSON.

"Pooled" is the field's dataset figure: the unweighted mean over all sequences of the split
(conventions §8.2); a subject's figure is the same mean over that subject's sequences.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prosip.evaluation.metrics import JITTER_UNIT, METRICS, aggregate
from prosip.outputs import make_output_folder, write_text
from prosip.skeleton import JOINT_NAMES, REDUCED_JOINTS, SENSOR_JOINTS, SIP_JOINTS

#: Joint groups of the per-group table: the bones that carry a sensor, the other reduced joints the
#: network must infer, and the SIP joints (hips and shoulders).
SENSORED_JOINTS: tuple[int, ...] = tuple(SENSOR_JOINTS[:5])
JOINT_GROUPS: dict[str, tuple[int, ...]] = {
    "sensored bones": SENSORED_JOINTS,
    "other reduced joints": tuple(j for j in REDUCED_JOINTS if j not in SENSORED_JOINTS),
    "SIP joints": SIP_JOINTS,
}


@dataclass
class SequenceResult:
    """One evaluated sequence: its metrics plus the per-frame curves the plots need."""

    name: str
    subject: str
    frames: int
    metrics: dict[str, tuple[float, float]]
    frame_jae: np.ndarray  # (N,) mean angular error over the 24 joints per frame, deg
    frame_jpe: np.ndarray  # (N,) mean joint position error per frame, cm
    joint_jae: np.ndarray  # (24,) mean angular error per joint over the sequence, deg
    joint_jpe: np.ndarray  # (24,) mean position error per joint over the sequence, cm


@dataclass
class ModelEvaluation:
    """Everything prosip-eval measured for one model on one split under one protocol."""

    label: str
    model_path: str
    protocol: str
    split: str
    cache: str
    body: str
    mesh: bool
    sequences: list[SequenceResult] = field(default_factory=list)
    info: dict = field(default_factory=dict)  # model contract summary, timing, …
    reference: bool = False  # a reference row (sensor copy, mean pose), not a model
    static: dict[str, np.ndarray] = field(default_factory=dict)  # static pose -> (24,) joint error, deg

    def joint_errors(self) -> np.ndarray:
        """(24,) global angular error per joint: each sequence's mean, then the mean over sequences."""
        rows = [s.joint_jae for s in self.sequences if len(s.joint_jae)]
        return np.mean(rows, axis=0) if rows else np.full(len(JOINT_NAMES), np.nan)

    def group_errors(self) -> dict[str, float]:
        per_joint = self.joint_errors()
        return {name: float(per_joint[list(joints)].mean()) for name, joints in JOINT_GROUPS.items()}

    def subjects(self) -> list[str]:
        return sorted({s.subject for s in self.sequences})

    def pooled(self) -> dict[str, tuple[float, float]]:
        return aggregate([s.metrics for s in self.sequences])

    def per_subject(self) -> dict[str, dict[str, tuple[float, float]]]:
        return {subj: aggregate([s.metrics for s in self.sequences if s.subject == subj])
                for subj in self.subjects()}

    def frames(self, subject: str | None = None) -> int:
        return sum(s.frames for s in self.sequences if subject is None or s.subject == subject)

    def count(self, subject: str | None = None) -> int:
        return sum(1 for s in self.sequences if subject is None or s.subject == subject)

    def to_json(self) -> dict:
        def pairs(m: dict[str, tuple[float, float]]) -> dict[str, dict[str, float]]:
            return {k: {"mean": v[0], "std": v[1]} for k, v in m.items()}

        return {
            "label": self.label,
            "model": self.model_path,
            "protocol": self.protocol,
            "split": self.split,
            "cache": self.cache,
            "body": self.body,
            "vpe": "computed" if self.mesh else "skipped (no SMPL model file given: --smpl PATH)",
            "units": {k: unit for k, (_, unit) in METRICS.items()} | {"jitter_true": JITTER_UNIT},
            "aggregation": "per sequence mean / per-joint std, then unweighted mean over sequences",
            "info": self.info,
            "pooled": {"sequences": self.count(), "frames": self.frames(), **pairs(self.pooled())},
            "per_subject": {subj: {"sequences": self.count(subj), "frames": self.frames(subj), **pairs(m)}
                            for subj, m in self.per_subject().items()},
            "per_sequence": [{"name": s.name, "subject": s.subject, "frames": s.frames, **pairs(s.metrics),
                              "frame_jae": np.round(s.frame_jae, 3).tolist()}
                             for s in self.sequences],
            "reference": self.reference,
            "joint_groups_deg": self.group_errors() if self.sequences and len(self.sequences[0].joint_jae) else {},
            "per_joint_deg": ({n: float(v) for n, v in zip(JOINT_NAMES, self.joint_errors(), strict=True)}
                              if self.sequences and len(self.sequences[0].joint_jae) else {}),
            "static_poses_deg": {pose: {n: float(v) for n, v in zip(JOINT_NAMES, err, strict=True)}
                                 for pose, err in self.static.items()},
        }


def load_evaluations(path: Path) -> list[ModelEvaluation]:
    """Read back a results.json written by write_outputs (metrics and per-frame JAE; no per-joint data)."""
    try:
        models = json.loads(Path(path).read_text())["models"]
    except (OSError, ValueError, KeyError) as exc:
        from prosip.errors import InputFileError

        raise InputFileError(path, f"not a prosip-eval results.json ({type(exc).__name__})") from None
    out = []
    for m in models:
        ev = ModelEvaluation(label=m["label"], model_path=m["model"], protocol=m["protocol"], split=m["split"],
                             cache=m["cache"], body=m["body"], mesh=m["vpe"] == "computed", info=m.get("info", {}))
        for s in m["per_sequence"]:
            metrics = {k: (v["mean"], v["std"]) for k, v in s.items() if isinstance(v, dict)}
            frame_jae = np.asarray(s.get("frame_jae", []), dtype=float)
            ev.sequences.append(SequenceResult(name=s["name"], subject=s["subject"], frames=s["frames"],
                                               metrics=metrics, frame_jae=frame_jae, frame_jpe=np.zeros(0),
                                               joint_jae=np.zeros(0), joint_jpe=np.zeros(0)))
        out.append(ev)
    return out


def _cell(values: dict[str, tuple[float, float]], key: str) -> str:
    if key not in values:
        return "skipped"
    mean, std = values[key]
    if not np.isfinite(mean):
        return "n/a"
    return f"{mean:.2f} (± {std:.2f})" if np.isfinite(std) else f"{mean:.2f}"


def _header(with_subject: bool) -> list[str]:
    cols = ["Method"] + (["Subject", "Seqs", "Frames"] if with_subject else ["Seqs", "Frames"])
    cols += [f"{name} ({unit})" for name, unit in METRICS.values()]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    return lines


def markdown_tables(evaluations: list[ModelEvaluation]) -> str:
    """Table 1 style: pooled results per model, then the same per test subject."""
    if not evaluations:
        return ""
    first = evaluations[0]
    out = [f"Split `{first.split}` of `{first.cache}`, {first.protocol} protocol"
           + (" (20 past / 1 current / 5 future frames)" if first.protocol == "online" else "")
           + f", body model: {first.body}. Mean (± std): per sequence, then averaged over sequences.", ""]
    if not first.mesh:
        out += ["VPE skipped: no SMPL model file was given (`--smpl PATH`).", ""]
    out += ["**Pooled**", ""] + _header(False)
    for ev in evaluations:
        pooled = ev.pooled()
        out.append("| " + " | ".join([ev.label, str(ev.count()), str(ev.frames())]
                                     + [_cell(pooled, k) for k in METRICS]) + " |")
    truth = first.pooled().get("jitter_true")
    if truth is not None and np.isfinite(truth[0]):
        out += ["", f"Jitter of the ground truth itself (the mocap through the same forward kinematics): "
                    f"{_cell({'j': truth}, 'j')} {JITTER_UNIT}: a prediction's jitter reads against it (far above "
                    "it, the model adds noise)."]
    out += ["", "**Per subject**", ""] + _header(True)
    for ev in evaluations:
        for subj, m in ev.per_subject().items():
            out.append("| " + " | ".join([ev.label, subj, str(ev.count(subj)), str(ev.frames(subj))]
                                         + [_cell(m, k) for k in METRICS]) + " |")
    return "\n".join(out) + "\n"


def group_table(evaluations: list[ModelEvaluation]) -> str:
    """Global angular error per joint group (deg): where a model stands against what its sensors say."""
    cols = ["Method", *(f"{g} (deg)" for g in JOINT_GROUPS), "all 24 joints, JAE (deg)"]
    refs = [ev.model_path for ev in evaluations if ev.reference]
    lines = ["**Per joint group** (global angular error, mean over sequences; sensored bones = "
             + ", ".join(JOINT_NAMES[j] for j in SENSORED_JOINTS) + ")"
             + (f". Reference rows in italics: {'; '.join(refs)}" if refs else ""), "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for ev in evaluations:
        if not ev.sequences or not len(ev.sequences[0].joint_jae):
            continue
        groups = ev.group_errors()
        label = f"*{ev.label}*" if ev.reference else ev.label
        lines.append("| " + " | ".join([label, *(f"{groups[g]:.2f}" for g in JOINT_GROUPS),
                                        f"{ev.pooled()['jae'][0]:.2f}"]) + " |")
    return "\n".join(lines) + "\n"


def static_table(evaluations: list[ModelEvaluation]) -> str:
    """Per static pose: the worst joint, its error, and the errors of the joints a crouch shows in."""
    rows = [ev for ev in evaluations if ev.static]
    if not rows:
        return ""
    cols = ["Method", "Pose", "max joint error (deg)", "worst joint", "hips", "knees", "shoulders", "elbows",
            "mean JAE (deg)"]
    lines = ["**Static poses** (held 3 s, exact virtual IMUs, online protocol; per-joint global angular error)", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]

    def worst(err: np.ndarray, *names: str) -> str:
        return f"{max(err[JOINT_NAMES.index(n)] for n in names):.1f}"

    for ev in rows:
        for pose, err in ev.static.items():
            k = int(np.argmax(err))
            lines.append("| " + " | ".join([
                ev.label, pose, f"{err[k]:.1f}", JOINT_NAMES[k], worst(err, "left_hip", "right_hip"),
                worst(err, "left_knee", "right_knee"), worst(err, "left_shoulder", "right_shoulder"),
                worst(err, "left_elbow", "right_elbow"), f"{err.mean():.1f}"]) + " |")
    return "\n".join(lines) + "\n"


def per_trial_table(evaluations: list[ModelEvaluation]) -> str:
    """JAE / JPE of every sequence, one column pair per model (the JSON has every metric)."""
    if not evaluations:
        return ""
    cols = ["Sequence", "Subject", "Frames"] + [f"{ev.label} JAE (deg) / JPE (cm)" for ev in evaluations]
    lines = ["**Per trial**", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    by_name = [{s.name: s for s in ev.sequences} for ev in evaluations]
    for seq in evaluations[0].sequences:
        cells = []
        for table in by_name:
            other = table.get(seq.name)
            cells.append(f"{other.metrics['jae'][0]:.2f} / {other.metrics['jpe'][0]:.2f}" if other else "-")
        lines.append("| " + " | ".join([seq.name, seq.subject, str(seq.frames), *cells]) + " |")
    return "\n".join(lines) + "\n"


def full_report(evaluations: list[ModelEvaluation], per_trial: bool = True) -> str:
    """Everything prosip-eval prints: Table 1 style, joint groups, static poses, per trial."""
    parts = [markdown_tables(evaluations), group_table(evaluations), static_table(evaluations)]
    if per_trial:
        parts.append(per_trial_table(evaluations))
    return "\n".join(p for p in parts if p)


def write_outputs(evaluations: list[ModelEvaluation], out_dir: Path) -> dict[str, Path]:
    """results.md and results.json into out_dir, atomically (prosip.outputs); returns the paths written."""
    make_output_folder(out_dir, "the evaluation results")
    md = out_dir / "results.md"
    write_text(md, full_report(evaluations), "an evaluation table")
    js = out_dir / "results.json"
    write_text(js, json.dumps({"models": [ev.to_json() for ev in evaluations]}, indent=1), "evaluation results")
    return {"table": md, "json": js}
