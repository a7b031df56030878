"""Run the experiment arms of docs/RESULTS.md one after another: train -> export -> evaluate, resumable.

    python -m prosip.tools.experiments [--arms arm1_prosip,arm2_fixed_prior,...] [--threads 2]
    python -m prosip.tools.experiments --summary     # all finished arms in one table + the figures

Each arm is a config in models/configs/experiments/ and works in its [train] out_dir:
  train.log / export.log / eval.log   the output of each step (appended)
  best.pt, last.pt, log.csv           from prosip-train (a killed run resumes from last.pt)
  model.onnx                          prosip-export of best.pt (the deploy graph the daemon runs, fp32)
  eval/                               prosip-eval of model.onnx on the test split (online protocol)
  done.json                           the exact commands and how long each took; an arm with it is skipped
Kill it at any time and start it again: finished arms are skipped, a half-trained one resumes.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

from prosip.errors import InputFileError, ProsipError, cli_entry
from prosip.outputs import write_text

CONFIG_DIR = Path("models/configs/experiments")
#: Priority order: the default model first, then its ablations and the baseline, then the sweeps.
ARMS = ("arm1_prosip", "arm2_fixed_prior", "arm3_regressor", "arm4_transpose72", "arm5_kl1e-2", "arm5_kl1e-4")
EVAL_CACHE = "cache/cmu_eval.npz"
TRAIN_CACHE = "cache/cmu_train.npz"
CMU_DIR = "../shared/data/cmu"


def _log(message: str, log: Path) -> None:
    line = f"{time.strftime('%H:%M:%S')} {message}"
    print(line, flush=True)
    with log.open("a") as handle:
        handle.write(line + "\n")


def _run(command: list[str], log_file: Path, main_log: Path) -> float:
    """Run one step with its output appended to log_file; raise with the log's name if it fails."""
    _log("$ " + shlex.join(command), main_log)
    started = time.monotonic()
    with log_file.open("a") as handle:
        handle.write(f"\n$ {shlex.join(command)}\n")
        handle.flush()
        code = subprocess.call(command, stdout=handle, stderr=subprocess.STDOUT)
    elapsed = time.monotonic() - started
    if code != 0:
        raise ProsipError(f"step failed with exit code {code} after {elapsed:.0f} s; see {log_file}")
    return elapsed


def _bin(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def _training_state(out_dir: Path) -> str:
    """'none' (no checkpoint), 'running' (interrupted: resume) or the stop reason of a finished run."""
    last = out_dir / "last.pt"
    if not last.is_file():
        return "none"
    import torch

    state = torch.load(last, map_location="cpu", weights_only=True)
    return str((state.get("summary") or {}).get("stop_reason") or "running")


RESUME_MAX_MINUTES = 45.0


def _steps_done(out_dir: Path) -> int:
    import torch

    return int(torch.load(out_dir / "last.pt", map_location="cpu", weights_only=True)["trainer"]["step"])


def _max_steps(config: Path) -> int:
    return int(tomllib.loads(config.read_text())["train"]["max_steps"])


def _read_done(done: Path) -> dict:
    """A finished arm's done.json; one line (delete it to run the arm again) when it is not what run_arm wrote."""
    try:
        result = json.loads(done.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputFileError(done, f"unreadable ({exc}); delete it to run the arm again") from None
    if not isinstance(result, dict):
        raise InputFileError(done, "is not a finished arm's record; delete it to run the arm again")
    return result


def run_arm(arm: str, threads: int, main_log: Path, eval_cache: str, nice: int) -> dict:
    config = CONFIG_DIR / f"{arm}.toml"
    if not config.is_file():
        raise InputFileError(config, "experiment config not found")
    out_dir = Path(tomllib.loads(config.read_text())["train"]["out_dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    done = out_dir / "done.json"
    if done.is_file():
        _log(f"{arm}: done already ({done})", main_log)
        return _read_done(done)
    prefix = ["nice", "-n", str(nice)] if nice else []
    steps = {}
    state = _training_state(out_dir)
    train_cmd = [_bin("prosip-train"), "--config", str(config), "--threads", str(threads), "--no-progress"]
    if state == "running":
        train_cmd.append("--resume")
    train_cmds = [train_cmd]
    if state in ("none", "running"):
        steps["train"] = _run(prefix + train_cmd, out_dir / "train.log", main_log)
    # Every arm runs the same number of steps: a run the wall-time safety cap stopped early (a busy
    # moment on the shared machine) is resumed until max_steps.
    if _training_state(out_dir) == "max_minutes" and _steps_done(out_dir) < _max_steps(config):
        finish_cmd = [_bin("prosip-train"), "--config", str(config), "--threads", str(threads), "--no-progress",
                      "--resume", "--max-minutes", str(RESUME_MAX_MINUTES)]
        steps["train_finish"] = _run(prefix + finish_cmd, out_dir / "train.log", main_log)
        train_cmds.append(finish_cmd)
    onnx = out_dir / "model.onnx"
    # fp32: the arms are compared unquantised (prosip-export's deploy default too, passed explicitly)
    export_cmd = [_bin("prosip-export"), str(out_dir / "best.pt"), "-o", str(onnx), "--precision", "fp32"]
    steps["export"] = _run(prefix + export_cmd, out_dir / "export.log", main_log)
    eval_cmd = [_bin("prosip-eval"), str(onnx), "--cache", eval_cache, "--out", str(out_dir / "eval"),
                "--threads", str(threads), "--label", arm, "--quiet"]
    steps["eval"] = _run(prefix + eval_cmd, out_dir / "eval.log", main_log)
    result = {"arm": arm, "config": str(config), "seconds": {k: round(v, 1) for k, v in steps.items()},
              "commands": {"train": " && ".join(shlex.join(c) for c in train_cmds), "export": shlex.join(export_cmd),
                           "eval": shlex.join(eval_cmd)},
              "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
    write_text(done, json.dumps(result, indent=1), "an arm's done.json")
    _log(f"{arm}: finished ({result['seconds']})", main_log)
    return result


#: λ_KL of the arms that differ only in it (the Fig. 8 sweep).
KL_SWEEP = {"arm5_kl1e-4": 1e-4, "arm1_prosip": 1e-3, "arm5_kl1e-2": 1e-2}
SUMMARY_DIR = Path("runs/experiments/summary")
FIGURES_DIR = Path("docs/figures")


def training_table(arms: list[str]) -> str:
    """The budget each arm actually used, read from its checkpoints (steps, frames, wall time, stop)."""
    import torch

    rows = ["| Arm | Steps run | Best step (exported) | Training frames seen | Wall time (min) | Stop | "
            "Best val. angle (deg) |", "|---|---|---|---|---|---|---|"]
    for arm in arms:
        out_dir = Path("runs/experiments") / arm
        last = torch.load(out_dir / "last.pt", map_location="cpu", weights_only=True)
        best = torch.load(out_dir / "best.pt", map_location="cpu", weights_only=True)
        t, b = last["trainer"], best["trainer"]
        rows.append(f"| {arm} | {t['step']} | {b['step']} | {t['frames']:,} | {t['elapsed_s'] / 60:.1f} | "
                    f"{last['summary']['stop_reason']} | {b.get('best_val_angle_deg', float('nan')):.2f} |")
    return "\n".join(rows) + "\n"


def summarize(arms: list[str], threads: int, main_log: Path, eval_cache: str, nice: int) -> None:
    """The arms' own evaluations side by side (no re-run), Fig. 5 histogram, λ_KL sweep, Fig. 7 samples."""
    import shutil

    from prosip.evaluation import plots
    from prosip.evaluation.report import load_evaluations, markdown_tables

    finished = [a for a in arms if (Path("runs/experiments") / a / "eval" / "results.json").is_file()]
    if not finished:
        raise ProsipError("no evaluated arm to summarise (run the arms first)")
    SUMMARY_DIR.mkdir(parents=True, exist_ok=True)
    evaluations = [load_evaluations(Path("runs/experiments") / a / "eval" / "results.json")[0] for a in finished]
    write_text(SUMMARY_DIR / "results.md", markdown_tables(evaluations), "a results table")
    write_text(SUMMARY_DIR / "training.md", training_table(finished), "a training table")
    by_label = {ev.label: ev for ev in evaluations}
    hist = [a for a in ("arm1_prosip", "arm2_fixed_prior") if a in by_label]
    if hist:
        plots.error_histogram({a: np.concatenate([s.frame_jae for s in by_label[a].sequences]) for a in hist},
                              SUMMARY_DIR / "error_histogram.png",
                              title="Per-frame JAE on the CMU test subjects, online: learned vs fixed prior (Fig. 5)")
    sweep = [(lam, by_label[a].pooled()) for a, lam in KL_SWEEP.items() if a in by_label]
    if len(sweep) >= 2:
        plots.metric_sweep([lam for lam, _ in sweep],
                           {f"{name} ({unit})": [p[key][0] for _, p in sweep]
                            for key, name, unit in (("sip", "SIP", "deg"), ("jae", "JAE", "deg"),
                                                    ("jpe", "JPE", "cm"))},
                           SUMMARY_DIR / "kl_sweep.png", title="λ_KL sweep, CMU test subjects, online (cf. Fig. 8)")
    if "arm1_prosip" in by_label and not (SUMMARY_DIR / "prior_samples.png").is_file():
        fig7 = SUMMARY_DIR / "prior"
        focus = max(by_label["arm1_prosip"].sequences, key=lambda s: s.frames).name
        prefix = ["nice", "-n", str(nice)] if nice else []
        cmd7 = [_bin("prosip-eval"), "runs/experiments/arm1_prosip/best.pt", "--cache", eval_cache, "--out",
                str(fig7), "--sequence", focus, "--only", "--prior-samples", "5", "--threads", str(threads),
                "--quiet", "--label", "arm1_prosip"]
        _run(prefix + cmd7, SUMMARY_DIR / "eval.log", main_log)
        shutil.copy(fig7 / "prior_samples.png", SUMMARY_DIR / "prior_samples.png")
    FIGURES_DIR.mkdir(parents=True, exist_ok=True)
    for png in sorted(SUMMARY_DIR.glob("*.png")):
        shutil.copy(png, FIGURES_DIR / png.name)
    _log(f"summary: {SUMMARY_DIR}/results.md, figures copied to {FIGURES_DIR}", main_log)


@cli_entry("prosip-experiments")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="prosip-experiments", description=__doc__.split("\n\n")[0])
    p.add_argument("--arms", default=",".join(ARMS), help="comma-separated arm names, in the order to run")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--nice", type=int, default=10, help="niceness of the steps (0: none)")
    p.add_argument("--eval-cache", default=EVAL_CACHE, help="cache with the test split (no mirrors)")
    p.add_argument("--log", default="runs/experiments/experiments.log")
    p.add_argument("--summary", action="store_true", help="evaluate all finished arms together, make the figures")
    args = p.parse_args(argv)
    for cache, how in ((TRAIN_CACHE, "--mirror"), (args.eval_cache, "")):
        if not Path(cache).is_file():
            raise InputFileError(cache, f"missing; build it with: prosip-prepare {CMU_DIR} -o {cache} {how}".strip())
    main_log = Path(args.log)
    main_log.parent.mkdir(parents=True, exist_ok=True)
    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    if args.summary:
        summarize(arms, args.threads, main_log, args.eval_cache, args.nice)
        return 0
    failures = 0
    for arm in arms:
        try:
            run_arm(arm, args.threads, main_log, args.eval_cache, args.nice)
        except ProsipError as exc:  # one failed arm must not stop the others
            failures += 1
            _log(f"{arm}: FAILED: {exc}", main_log)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
