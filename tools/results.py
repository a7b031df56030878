"""Reproduce the tables of docs/RESULTS.md ("Pose quality: the default model") with one command.

    python -m prosip.tools.results [--model LABEL=MODEL ...] [--out docs/results] [--jobs 2]
    make results                      # the shipped model against the previous default (v1)

Prepares the evaluation caches that are missing (each dataset of ../shared/data as recorded: no
mirroring, speed changes or still poses; cache/<name>_eval.npz), then runs prosip-eval on

  * the CMU test subjects (02, 05, 08, 13) - the paper-style table, joint groups, reference rows
    (sensor copy, mean pose) and the static-pose check;
  * the validation split of every dataset (CMU 01/06/10, bandai's held-out styles, HDM05 actor mm,
    ReActIdle people 012/013);

and writes one prosip-eval report per evaluation into --out (results.md + results.json each) and the
summary table (one row per model and evaluation) to stdout and --out/summary.md.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import time
from pathlib import Path

from prosip.errors import ProsipError, cli_entry
from prosip.outputs import check_output_folder, write_text

DATA_DIR = Path("../shared/data")
#: (name, dataset folder, split) of every evaluation, in table order.
EVALUATIONS = (
    ("cmu_test", "cmu", "test"),
    ("cmu_val", "cmu", "val"),
    ("bandai_val", "bandai", "val"),
    ("hdm05_val", "hdm05", "val"),
    ("reactidle_val", "reactidle", "val"),
)


def eval_cache(dataset: str, jobs: int, data_dir: Path = DATA_DIR) -> Path:
    """cache/<dataset>_eval.npz, prepared if it is missing (the motions as recorded, noise model on)."""
    from prosip.motion.prepare import main as prepare_main

    path = Path("cache") / f"{dataset}_eval.npz"
    if not path.is_file():
        started = time.monotonic()
        print(f"prosip-prepare {data_dir / dataset} -o {path}", file=sys.stderr, flush=True)
        code = prepare_main([str(data_dir / dataset), "-o", str(path), "--jobs", str(jobs), "--no-progress"])
        if code:
            raise ProsipError(f"preparing {path} failed (exit {code})")
        print(f"  ({time.monotonic() - started:.0f} s)", file=sys.stderr)
    return path


def _parse_models(specs: list[str]) -> list[tuple[str, str]]:
    out = []
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise ProsipError(f"--model {spec!r}: expected LABEL=PATH")
        if not Path(path).is_file():
            raise ProsipError(f"--model {spec!r}: {path} not found")
        out.append((label, path))
    return out


def run(models: list[tuple[str, str]], out: Path, jobs: int, data_dir: Path = DATA_DIR, threads: int = 1
        ) -> list[dict]:
    from prosip.evaluation.cli import main as eval_main

    rows = []
    for name, dataset, split in EVALUATIONS:
        cache = eval_cache(dataset, jobs, data_dir)
        argv = [p for _, p in models] + sum((["--label", label] for label, _ in models), [])
        argv += ["--cache", str(cache), "--split", split, "--out", str(out / name), "--quiet", "--no-plots",
                 "--threads", str(threads)]
        if split != "test":
            argv += ["--no-static"]  # the static check does not depend on the cache: once is enough
        print(f"prosip-eval … --cache {cache} --split {split}", file=sys.stderr, flush=True)
        with contextlib.redirect_stdout(io.StringIO()):
            code = eval_main(argv)
        if code:
            raise ProsipError(f"prosip-eval on {cache} split {split} failed (exit {code})")
        for model in json.loads((out / name / "results.json").read_text())["models"]:
            pooled = model["pooled"]
            static = model.get("static_poses_deg") or {}
            rows.append({
                "evaluation": name, "label": model["label"], "reference": model.get("reference", False),
                "sequences": pooled["sequences"], "minutes": pooled["frames"] / 3600.0,
                "sip": pooled["sip"]["mean"], "jae": pooled["jae"]["mean"], "jpe": pooled["jpe"]["mean"],
                "jitter": pooled["jitter"]["mean"], "jitter_true": pooled["jitter_true"]["mean"],
                **{f"group:{k}": v for k, v in model["joint_groups_deg"].items()},
                "static_max": max((max(v.values()) for v in static.values()), default=None),
            })
    return rows


def summary_table(rows: list[dict]) -> str:
    lines = ["| evaluation | model | seqs | min | SIP (deg) | JAE (deg) | JPE (cm) | jitter (10² m/s³) | "
             "mocap's own jitter | sensored bones (deg) | other reduced (deg) | worst static-pose joint (deg) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        label = f"*{r['label']}*" if r["reference"] else r["label"]
        static = f"{r['static_max']:.1f}" if r["static_max"] is not None else ""
        lines.append(f"| {r['evaluation']} | {label} | {r['sequences']} | {r['minutes']:.1f} | {r['sip']:.2f} | "
                     f"{r['jae']:.2f} | {r['jpe']:.2f} | {r['jitter']:.2f} | {r['jitter_true']:.2f} | "
                     f"{r['group:sensored bones']:.2f} | "
                     f"{r['group:other reduced joints']:.2f} | {static} |")
    return "\n".join(lines) + "\n"


@cli_entry("prosip-results")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m prosip.tools.results", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", action="append", metavar="LABEL=MODEL",
                   help="a model to evaluate (repeat; default: default=models/default.onnx)")
    p.add_argument("--out", type=Path, default=Path("docs/results"), help="folder for the reports")
    p.add_argument("--jobs", type=int, default=2, help="prosip-prepare worker processes")
    p.add_argument("--data", type=Path, default=DATA_DIR, help="the shared data folder")
    p.add_argument("--threads", type=int, default=1, help="prosip-eval threads (the figures do not depend on it)")
    args = p.parse_args(argv)
    models = _parse_models(args.model or ["default=models/default.onnx"])
    check_output_folder(args.out, "the reports")  # before the caches are prepared and the models evaluated
    rows = run(models, args.out, args.jobs, args.data, args.threads)
    table = summary_table(rows)
    write_text(args.out / "summary.md", table, "a results summary")
    print(table, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
