"""prosip-prepare: a folder of motion or IMU data -> one cache file for training and evaluation.

    prosip-prepare SRC -o cache.npz [--format auto|cmu|amass|dip|totalcapture] [--smpl PATH]
                   [--noise/--no-noise] [--mirror] [--speeds F,F] [--still] [--pose-offsets DEG] [--crouch]
                   [--jobs N] [--seed S] [--test-subjects A,B]

* cmu: a folder with ``index.tsv`` (../shared/data/cmu); motions via prosip.motion.load, virtual IMUs
  synthesised. Default split: test = subjects 02, 05, 08, 13 (the CMU README's suggestion).
* amass: a tree of AMASS ``*_poses.npz`` (subject = the file's folder path); all train by default.
* dip: DIP-IMU ``s_XX/*.pkl`` (real IMUs); test = s_09, s_10.
* totalcapture: DIP-format TotalCapture ``*.pkl`` (real IMUs), all test; ``--tc-positions`` adds the
  official translations.

Files are processed in parallel (``--jobs``) in a fixed order with a per-file seed, so the cache is
the same whatever the number of workers. A bad file is reported by name and skipped; sequences of
12 frames or fewer are left out. Synthetic sequences get the sensor error model unless ``--no-noise``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import re
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from prosip.cli import add_version_argument, float_in, progress_bar
from prosip.daemon.config import RANGES
from prosip.errors import ProsipError, cli_entry
from prosip.motion.augment import (
    change_speed,
    mirror,
    resample,
    with_crouch_hold,
    with_pose_offsets,
    with_still_segments,
)
from prosip.motion.body import BodyModel, load_body
from prosip.motion.cache import cache_summary, save_cache
from prosip.motion.imu import synthesize
from prosip.motion.sensor_noise import SensorNoise
from prosip.outputs import check_output_file
from prosip.rotations import geodesic_angle
from prosip.skeleton import FPS
from prosip.types import ImuSequence, MotionClip

MIN_FRAMES = 13  # sequences with <= 12 frames are left out
#: Leading frames that still blend from a converter's rest pose into the motion are cut: some BVH
#: conversions (the CMU "daz" rig) blend over ~4 frames at 120 Hz after the rest frame, which turns into
#: accelerations of ~1000 m/s². A frame is cut while some joint turns more than this per 60 Hz frame
#: (8° per frame = 480°/s; the blend decelerates 35°, 32°, 23°, 9°, then the capture moves 2–5°).
LEAD_JUMP_DEG = 8.0
LEAD_MAX_FRAMES = 10
#: A root that moves further than this between two 60 Hz frames (30 m/s) is a broken capture.
MAX_ROOT_STEP_M = 0.5
CMU_TEST_SUBJECTS = ("02", "05", "08", "13")
FORMATS = ("cmu", "amass", "dip", "totalcapture")


@dataclass(frozen=True)
class DatasetSplit:
    """How one motion-capture dataset of ../shared/data is split (its README says who/what is in it).

    ``test`` and ``val`` hold subjects (people); ``val_styles`` holds words of the trial name for
    datasets whose source names no people (bandai: a style, e.g. "elderly", held out whole).
    """

    rigs: tuple[str, ...]  # index rig labels that identify the dataset
    test: tuple[str, ...] = ()
    val: tuple[str, ...] = ()
    val_styles: tuple[str, ...] = ()

    def split_of(self, subject: str, trial: str) -> str:
        if subject in self.test:
            return "test"
        if subject in self.val or any(f"_{style}_" in f"_{trial}_" for style in self.val_styles):
            return "val"
        return "train"


#: The datasets of ../shared/data (index.tsv folders) and their held-out parts: CMU's test subjects
#: (its README's suggestion) and validation subjects (the ones earlier models validated on); one
#: HDM05 actor; two ReActIdle people; bandai's "elderly" (dataset-2) and "old" (dataset-1) styles.
DATASET_SPLITS: dict[str, DatasetSplit] = {
    "cmu": DatasetSplit(("cmu_asf", "cmu_amc2bvh", "cmu_mb2_renamed", "daz", "iclone_cc", "cmu_max"),
                        test=CMU_TEST_SUBJECTS, val=("01", "06", "10")),
    "hdm05": DatasetSplit(("hdm05_asf",), val=("mm",)),
    "reactidle": DatasetSplit(("reactidle",), val=("012", "013")),
    "bandai": DatasetSplit(("bandai",), val_styles=("elderly", "old")),
}


def dataset_of(rows: list[dict], folder: Path) -> str:
    """The dataset an index describes (by the rig labels most of its rows carry), else the folder name."""
    labels = [str(r.get("rig", "")) for r in rows]
    for name, split in DATASET_SPLITS.items():
        if labels and sum(label in split.rigs for label in labels) * 2 > len(labels):
            return name
    return folder.resolve().name


@dataclass(frozen=True)
class Options:
    fmt: str
    smpl: str | None = None
    height: float | None = None
    noise: bool = True
    mirror: bool = False
    speeds: tuple[float, ...] = ()
    seed: int = 0
    test_subjects: tuple[str, ...] | None = None
    val_subjects: tuple[str, ...] | None = None
    still: bool = False
    pose_offsets_deg: float = 0.0  # > 0: also each training clip with random pose offsets of this size
    crouch: bool = False  # also each training clip easing into a held crouch (`with_crouch_hold`)
    tc_positions: str | None = None
    #: SensorNoise fields changed from their defaults (`--noise-param NAME=VALUE`), as (name, value) pairs.
    noise_params: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class WorkItem:
    index: int
    path: str
    name: str
    subject: str
    extra: dict = field(default_factory=dict)


@dataclass
class ItemResult:
    index: int
    sequences: list[ImuSequence]
    skipped: list[tuple[str, str]]  # (file or sequence, reason)


# --- discovering the work ------------------------------------------------------------------
def detect_format(src: Path) -> str:
    if src.is_dir() and (src / "index.tsv").is_file():
        return "cmu"
    if src.is_file():
        if src.suffix.lower() == ".bvh":
            return "cmu"  # one motion-capture file: read like the CMU folder's files (rig detected)
        if src.suffix == ".npz":
            return "amass"
        if src.suffix.lower() != ".pkl":
            raise ProsipError(f"{src}: not a file prosip-prepare reads (.bvh, AMASS .npz, DIP-IMU or TotalCapture "
                              ".pkl); give one of those, or a data folder")
        return "dip" if re.fullmatch(r"s_\d+", src.parent.name) else "totalcapture"
    if next(iter(sorted(src.rglob("*.npz"))), None) is not None:
        return "amass"
    pkls = sorted(src.rglob("*.pkl"))
    if pkls:
        return "dip" if any(re.fullmatch(r"s_\d+", p.parent.name) for p in pkls) else "totalcapture"
    from prosip.motion.load import INDEX_HINT, SUFFIXES
    from prosip.motion.textfile import motion_suffix

    if any(motion_suffix(p) in SUFFIXES for p in src.rglob("*") if p.is_file()):
        raise ProsipError(f"{src}: no index.tsv; {INDEX_HINT}")
    raise ProsipError(f"{src}: no index.tsv, *.npz or *.pkl found; give --format or a data folder")


def _files(src: Path, pattern: str) -> list[Path]:
    return [src] if src.is_file() else sorted(p for p in src.rglob(pattern) if p.is_file())


def discover(src: Path, options: Options) -> list[WorkItem]:
    """The files to process, in a fixed (sorted) order."""
    if options.fmt == "cmu" and src.is_file():  # one BVH file, no index: rig detected, subject = its folder
        return [WorkItem(0, str(src), f"motion/{src.stem}", src.parent.name, {"row": {}})]
    if options.fmt == "cmu":
        from prosip.motion.load import load_cmu_index
        from prosip.motion.textfile import motion_stem

        rows = load_cmu_index(src)
        dataset = dataset_of(rows, src)
        return [WorkItem(i, str(src / row["file"]),
                         f"{dataset}/{(Path(row['file']).parent / motion_stem(row['file'])).as_posix()}",
                         str(row.get("subject", "")), {"row": dict(row), "dataset": dataset})
                for i, row in enumerate(rows)]
    if options.fmt == "amass":
        files = [p for p in _files(src, "*.npz") if p.name != "shape.npz"]
        base = src if src.is_dir() else src.parent
        return [WorkItem(i, str(p), str(p.relative_to(base).with_suffix("")).removesuffix("_poses"),
                         str(p.parent.relative_to(base)) if src.is_dir() else p.parent.name)
                for i, p in enumerate(files)]
    files = _files(src, "*.pkl")
    if options.fmt == "dip":
        return [WorkItem(i, str(p), f"dip/{p.parent.name}/{p.stem}", p.parent.name) for i, p in enumerate(files)]
    return [WorkItem(i, str(p), f"totalcapture/{p.stem}", "") for i, p in enumerate(files)]


# --- processing one file (runs in a worker) ------------------------------------------------
_BODY: BodyModel | None = None
_OPTIONS: Options | None = None


def _init_worker(options: Options) -> None:
    global _BODY, _OPTIONS
    _OPTIONS = options
    _BODY = load_body(options.smpl, height=options.height) if options.fmt in ("cmu", "amass") else None


_SHAPED: dict[bytes, BodyModel] = {}  # per worker: the SMPL model shaped by each subject's betas


def _body_for(clip: MotionClip, options: Options, body: BodyModel) -> BodyModel:
    """The clip's own shape (AMASS betas) when an SMPL file is given; the built-in skeleton has no shape space."""
    if not options.smpl or clip.betas is None or not np.any(clip.betas):
        return body
    key = np.asarray(clip.betas, dtype=np.float64).tobytes()
    if key not in _SHAPED:
        if len(_SHAPED) >= 64:  # AMASS has one shape per subject; bound the memory anyway
            _SHAPED.clear()
        _SHAPED[key] = load_body(options.smpl, betas=clip.betas)
    return _SHAPED[key]


def _split(subject: str, options: Options, default: str) -> str:
    """--test-subjects / --val-subjects replace the dataset's own test / validation subjects."""
    test = subject in options.test_subjects if options.test_subjects is not None else default == "test"
    val = subject in options.val_subjects if options.val_subjects is not None else default == "val"
    return "test" if test else "val" if val else "train"


def _default_split(item: WorkItem) -> str:
    rule = DATASET_SPLITS.get(item.extra.get("dataset", ""))
    trial = str(item.extra.get("row", {}).get("trial", "")) or Path(item.path).name
    return rule.split_of(item.subject, trial) if rule else "train"


def _load_clip(item: WorkItem, options: Options) -> MotionClip:
    if options.fmt == "amass":
        from prosip.motion.amass import load_amass

        return load_amass(item.path, name=item.name, subject=item.subject)
    from prosip.motion.load import load_motion
    from prosip.motion.rigs import RIGS

    row = item.extra["row"]
    label = str(row.get("rig") or "")
    known = any(label in (r.name, r.family) for r in RIGS.values())
    clip = load_motion(item.path, rig=label if known else None, skeleton=row.get("skeleton_path"),
                       fps=row.get("fps") or None, drop_rest_frame=bool(row.get("first_frame_is_rest_pose")))
    clip.meta["rig_detected"] = not known
    clip.name, clip.subject = item.name, item.subject
    clip.source = clip.source or f"cmu:{row.get('rig', '')}"
    return clip


def trim_leading_transition(clip: MotionClip, max_jump_deg: float = LEAD_JUMP_DEG,
                            max_frames: int = LEAD_MAX_FRAMES) -> MotionClip:
    """Drop leading frames whose joint rotations jump implausibly (a rest-pose blend-in), at most `max_frames`."""
    if len(clip) < 2:
        return clip
    head = np.asarray(clip.local_rot[: max_frames + 1])
    jump = np.degrees(geodesic_angle(head[1:], head[:-1])).max(axis=-1)  # (k,) per-frame max over joints
    cut = 0
    while cut < len(jump) and jump[cut] > max_jump_deg:
        cut += 1
    if cut == 0:
        return clip
    meta = dict(clip.meta, trimmed_leading_frames=cut)
    return dataclasses.replace(clip, local_rot=clip.local_rot[cut:], trans=clip.trans[cut:], meta=meta)


def _load_real(item: WorkItem, options: Options) -> ImuSequence:
    if options.fmt == "dip":
        from prosip.motion.dip import load_dip

        return load_dip(item.path, subject=item.subject, name=item.name)
    from prosip.motion.totalcapture import load_totalcapture, positions_file_for

    positions = positions_file_for(options.tc_positions, item.path) if options.tc_positions else None
    return load_totalcapture(item.path, positions_path=positions, name=item.name)


def process_item(item: WorkItem) -> ItemResult:
    """Load one file and turn it into its sequence(s); every failure becomes a named skip."""
    options, body = _OPTIONS, _BODY
    assert options is not None
    label = item.path
    try:
        if options.fmt in ("cmu", "amass"):
            assert body is not None
            clip = _load_clip(item, options)
            if not np.isclose(clip.fps, FPS):
                clip = resample(clip, FPS)
            if not (np.isfinite(clip.local_rot).all() and np.isfinite(clip.trans).all()):
                return ItemResult(item.index, [], [(label, "non-finite rotations or translation after import")])
            clip = trim_leading_transition(clip)
            step = np.linalg.norm(np.diff(clip.trans, axis=0), axis=-1)
            if step.size and step.max() > MAX_ROOT_STEP_M:
                k = int(step.argmax())
                return ItemResult(item.index, [], [(label, f"implausible motion: the root moves {step[k]:.2f} m "
                                                           f"between frames {k} and {k + 1}")])
            if len(clip) < MIN_FRAMES:
                return ItemResult(item.index, [], [(label, f"too short ({len(clip)} frames <= {MIN_FRAMES - 1})")])
            default = _default_split(item) if options.fmt == "cmu" else "train"
            clip.meta["split"] = _split(item.subject, options, default)
            noise = SensorNoise(**dict(options.noise_params)) if options.noise else None
            clips = [clip]
            if clip.meta["split"] == "train":  # test motions stay as recorded
                clips += [_at_speed(clip, factor) for factor in options.speeds]
                if options.still:
                    rng = np.random.default_rng([options.seed, item.index, 99])
                    clips += [with_still_segments(clip, rng)]
                if options.pose_offsets_deg > 0:
                    rng = np.random.default_rng([options.seed, item.index, 98])
                    clips += [with_pose_offsets(clip, rng, options.pose_offsets_deg)]
                if options.crouch:
                    rng = np.random.default_rng([options.seed, item.index, 97])
                    clips += [with_crouch_hold(clip, rng)]
            if options.mirror:
                clips += [mirror(c) for c in clips]
            shaped = _body_for(clip, options, body)
            sequences = [synthesize(c, shaped, noise, np.random.default_rng([options.seed, item.index, k]))
                         for k, c in enumerate(clips)]
        else:
            seq = _load_real(item, options)
            if len(seq) < MIN_FRAMES:
                return ItemResult(item.index, [], [(label, f"too short ({len(seq)} frames <= {MIN_FRAMES - 1})")])
            default = seq.meta.get("split", "train")
            seq.meta["split"] = _split(seq.subject, options, default)
            sequences = [seq, mirror(seq)] if options.mirror else [seq]
        return ItemResult(item.index, sequences, [])
    except ProsipError as exc:
        reason = str(exc)
        if reason.startswith(f"{label}: "):
            reason = reason[len(label) + 2:]
        return ItemResult(item.index, [], [(label, reason)])
    except Exception as exc:  # noqa: BLE001 - one bad file must not kill a long run
        return ItemResult(item.index, [], [(label, f"unexpected {type(exc).__name__}: {exc}")])


def _at_speed(clip: MotionClip, factor: float) -> MotionClip:
    faster = change_speed(clip, factor)
    return dataclasses.replace(faster, name=f"{clip.name}@{factor:g}x")


def run_items(items: list[WorkItem], options: Options, jobs: int, progress: bool = True,
              worker: Callable[[WorkItem], ItemResult] | None = None) -> Iterator[ItemResult]:
    """Results in item order (deterministic), computed by `jobs` worker processes (`worker`: process_item)."""
    worker = worker or process_item
    bar = progress_bar(total=len(items), desc="prosip-prepare", unit="file", disable=not progress)
    try:
        if jobs <= 1 or len(items) <= 1:
            _init_worker(options)
            results: Iterable[ItemResult] = map(worker, items)
            for result in results:
                bar.update(1)
                yield result
            return
        for result in _isolated_pool_results(items, options, jobs, worker):
            bar.update(1)
            yield result
    finally:
        bar.close()


@contextlib.contextmanager
def _pool(jobs: int, options: Options) -> Iterator[ProcessPoolExecutor]:
    """A worker pool that Ctrl-C (or closing the results early) stops at once.

    ``with ProcessPoolExecutor()`` waits for its workers on the way out; after a SIGINT that reached only
    this process (``kill -INT``, a supervisor's stop) a worker can block on its pipe for ever, and so did
    prosip-prepare. Here queued files are cancelled and the workers terminated instead.
    """
    pool = ProcessPoolExecutor(max_workers=jobs, initializer=_init_worker, initargs=(options,))
    try:
        yield pool
    except BaseException as exc:
        if not isinstance(exc, Exception):  # KeyboardInterrupt, GeneratorExit, SystemExit
            _stop_now(pool)
        raise
    finally:
        pool.shutdown()  # a no-op after _stop_now


def _stop_now(pool: ProcessPoolExecutor) -> None:
    workers = list((pool._processes or {}).values())  # no public way to stop the workers before Python 3.14
    pool.shutdown(wait=False, cancel_futures=True)
    for process in workers:
        process.terminate()
    for process in workers:
        process.join(timeout=5)
        if process.is_alive():
            process.kill()
            process.join(timeout=5)


def _crash_result(item: WorkItem) -> ItemResult:
    return ItemResult(item.index, [], [(item.path, "the worker process died reading this file (a crash or out of "
                                                   "memory); skipped")])


def _isolated_pool_results(items: list[WorkItem], options: Options, jobs: int,
                           worker: Callable[[WorkItem], ItemResult]) -> Iterator[ItemResult]:
    """Results in item order from `jobs` processes; a file that kills its worker is skipped, not the run.

    At most `jobs` files are in flight. When a worker dies (BrokenProcessPool), the files that were in
    flight are re-run one at a time in a fresh single-process pool: the one that kills it again is
    reported as skipped, the others give their results, and a new pool takes the rest.
    """
    done: dict[int, ItemResult] = {}
    order = [item.index for item in items]
    queue = list(reversed(items))  # pop() takes the next item in order
    emitted = 0

    def ready() -> Iterator[ItemResult]:
        nonlocal emitted
        while emitted < len(order) and order[emitted] in done:
            yield done.pop(order[emitted])
            emitted += 1

    while queue:
        in_flight: dict[Future, WorkItem] = {}
        try:
            with _pool(jobs, options) as pool:
                while queue or in_flight:
                    while queue and len(in_flight) < jobs:
                        item = queue.pop()
                        in_flight[pool.submit(worker, item)] = item
                    finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                    for future in finished:
                        result = future.result()  # BrokenProcessPool when a worker died
                        done[in_flight.pop(future).index] = result
                    yield from ready()
        except BrokenProcessPool:
            for item in sorted(in_flight.values(), key=lambda it: it.index):
                done[item.index] = _run_alone(item, options, worker)
            yield from ready()
    yield from ready()


def _run_alone(item: WorkItem, options: Options, worker: Callable[[WorkItem], ItemResult]) -> ItemResult:
    try:
        with _pool(1, options) as pool:
            return pool.submit(worker, item).result()
    except BrokenProcessPool:
        return _crash_result(item)


def check_subjects(options: Options, subjects: set[str]) -> None:
    """--test-subjects / --val-subjects must name subjects of the data: a typo would silently empty a split."""
    for option, chosen in (("--test-subjects", options.test_subjects), ("--val-subjects", options.val_subjects)):
        unknown = [s for s in chosen or () if s not in subjects]
        if unknown:
            raise ProsipError(f"{option}: subject(s) {', '.join(unknown)} not in the data (subjects: "
                              f"{', '.join(sorted(subjects))})")


def prepare(src: str | Path, output: str | Path, options: Options, jobs: int = 1,
            progress: bool = True) -> dict:
    """Build the cache; returns its summary plus the skipped files and the wall time."""
    src = Path(src)
    if not src.exists():
        raise ProsipError(f"{src}: no such file or folder")
    started = time.perf_counter()
    items = discover(src, options)
    if not items:
        raise ProsipError(f"{src}: no {options.fmt} files found")
    subjects_known = all(item.subject for item in items)  # TotalCapture's come from inside its files
    if subjects_known:
        check_subjects(options, {item.subject for item in items})
    sequences: list[ImuSequence] = []
    skipped: list[tuple[str, str]] = []
    rigs: dict[str, int] = {}
    for result in run_items(items, options, jobs, progress):
        sequences.extend(result.sequences)
        skipped.extend(result.skipped)
        if result.sequences and "rig" in result.sequences[0].meta:
            first = result.sequences[0].meta
            key = f"{first['rig']} ({'detected from the joint names' if first.get('rig_detected') else 'index'})"
            rigs[key] = rigs.get(key, 0) + 1
    if not sequences:
        detail = f"; first problem: {skipped[0][0]}: {skipped[0][1]}" if skipped else ""
        raise ProsipError(f"{src}: no usable sequences ({len(skipped)} files skipped){detail}")
    if not subjects_known:
        check_subjects(options, {seq.subject for seq in sequences})
    info = {
        "format": options.fmt, "src": str(src), "body": sequences[0].meta.get("body", "real"),
        "noise": bool(options.noise and options.fmt in ("cmu", "amass")), "mirror": options.mirror,
        "speeds": list(options.speeds), "seed": options.seed, "files": len(items),
        "skipped": [{"file": f, "reason": r} for f, r in skipped], "rigs": rigs, "still": options.still,
        **({"pose_offsets_deg": options.pose_offsets_deg} if options.pose_offsets_deg else {}),
        **({"crouch": True} if options.crouch else {}),
        **({"noise_params": dict(options.noise_params)} if options.noise_params else {}),
    }
    save_cache(output, sequences, {}, info=info)
    summary = cache_summary(output)
    summary["seconds"] = round(time.perf_counter() - started, 2)
    summary["skipped"] = skipped
    summary["rigs"] = rigs
    return summary


def format_summary(summary: dict) -> str:
    lines = [f"wrote {summary['path']}: {summary['sequences']} sequences, {summary['minutes']:.1f} min "
             f"({summary['frames']} frames) in {summary['seconds']:.1f} s"]
    for name, part in summary["splits"].items():
        lines.append(f"  {name}: {part['sequences']} sequences, {part['minutes']:.1f} min, "
                     f"subjects {', '.join(part['subjects'])}")
    if summary.get("rigs"):
        lines.append("  rigs: " + ", ".join(f"{name}: {n} file(s)" for name, n in sorted(summary["rigs"].items())))
    skipped = summary["skipped"]
    lines.append(f"  skipped: {len(skipped)} file(s)")
    lines += [f"    {path}: {reason}" for path, reason in skipped]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="prosip-prepare", description=__doc__.split("\n\n")[0])
    add_version_argument(p)
    p.add_argument("src", help="data folder (CMU with index.tsv, AMASS tree, DIP-IMU, TotalCapture) or one file")
    p.add_argument("-o", "--output", required=True, help="cache file to write (.npz)")
    p.add_argument("--format", choices=("auto", *FORMATS), default="auto")
    p.add_argument("--smpl", help="SMPL model file (.pkl/.npz); default: the built-in skeleton")
    low, high = RANGES["body_height"]  # the range prosipd accepts for its body_height
    p.add_argument("--height", type=float_in(low, high, "m"), metavar="METRES",
                   help=f"body height in metres for the built-in skeleton ({low:g}..{high:g}, as prosipd's "
                        "body_height)")
    p.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True,
                   help="apply the sensor error model to synthetic IMUs (default: on)")
    p.add_argument("--noise-param", action="append", default=[], metavar="NAME=VALUE",
                   help="change one term of the sensor error model (repeatable), e.g. mount_rot_deg=6; names: "
                        + ", ".join(NOISE_PARAMS) + " (docs/DATA.md §3)")
    p.add_argument("--mirror", action="store_true", help="also add the left/right mirror of every sequence")
    p.add_argument("--speeds", default="", metavar="F,F",
                   help="motion capture only: also add each training clip played F times as fast (e.g. 0.8,1.25)")
    p.add_argument("--jobs", type=int, default=min(4, os.cpu_count() or 1), help="worker processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test-subjects", help="comma-separated subjects for the test split (overrides the default; "
                                           "each must be in the data; \"\" for no test split)")
    p.add_argument("--val-subjects", help="comma-separated subjects for the validation split (overrides the default; "
                                          "each must be in the data; \"\" for none)")
    p.add_argument("--still", action="store_true",
                   help="motion capture only: also add each training clip with a still calibration T-pose "
                        "before it and a held pose inside it")
    p.add_argument("--pose-offsets", type=float, default=0.0, metavar="DEG",
                   help="motion capture only: also add each training clip with slowly changing random offsets "
                        "of up to DEG degrees on the hips, shoulders, spine and knees (docs/DATA.md)")
    p.add_argument("--crouch", action="store_true",
                   help="motion capture only: also add each training clip easing from its first frame into a "
                        "random crouch held 1-3 s and back (docs/DATA.md)")
    p.add_argument("--tc-positions", help="TotalCapture root with S1..S5/<motion>/gt_skel_gbl_pos.txt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


#: The sensor error model's terms `--noise-param` may change (SensorNoise's fields but its seed).
NOISE_PARAMS = tuple(f.name for f in fields(SensorNoise) if f.name != "seed")


def parse_noise_params(items: list[str]) -> tuple[tuple[str, float], ...]:
    """`NAME=VALUE` strings -> (name, value) pairs; a one-line error for an unknown name or a bad value."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or name not in NOISE_PARAMS:
            raise ProsipError(f"--noise-param {item!r}: expected NAME=VALUE with NAME one of {', '.join(NOISE_PARAMS)}")
        try:
            value = float(text)
        except ValueError:
            raise ProsipError(f"--noise-param {item!r}: {text!r} is not a number") from None
        if not (value >= 0 and np.isfinite(value)):
            raise ProsipError(f"--noise-param {item!r}: the value must be a finite number >= 0")
        out[name] = value
    return tuple(out.items())


@cli_entry("prosip-prepare")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    src = Path(args.src)
    if not src.exists():
        raise ProsipError(f"{src}: no such file or folder")
    fmt = detect_format(src) if args.format == "auto" else args.format
    if args.jobs < 1:
        raise ProsipError(f"--jobs must be at least 1, got {args.jobs}")
    test_subjects = val_subjects = None
    if args.test_subjects is not None:
        test_subjects = tuple(s.strip() for s in args.test_subjects.split(",") if s.strip())
    if args.val_subjects is not None:
        val_subjects = tuple(s.strip() for s in args.val_subjects.split(",") if s.strip())
    try:
        speeds = tuple(float(f) for f in args.speeds.split(",") if f.strip())
    except ValueError:
        raise ProsipError(f"--speeds: expected comma-separated numbers, got {args.speeds!r}") from None
    if any(not (0.25 <= f <= 4.0) for f in speeds):
        raise ProsipError(f"--speeds: each factor must lie in 0.25..4, got {args.speeds!r}")
    if not (0.0 <= args.pose_offsets <= 90.0):
        raise ProsipError(f"--pose-offsets: expected degrees in 0..90, got {args.pose_offsets:g}")
    noise_params = parse_noise_params(args.noise_param)
    if noise_params and not args.noise:
        raise ProsipError("--noise-param changes the sensor error model, which --no-noise turns off")
    options = Options(fmt=fmt, smpl=args.smpl, height=args.height, noise=args.noise, mirror=args.mirror,
                      speeds=speeds, seed=args.seed, test_subjects=test_subjects, val_subjects=val_subjects,
                      still=args.still, pose_offsets_deg=args.pose_offsets, crouch=args.crouch,
                      tc_positions=args.tc_positions, noise_params=noise_params)
    if args.smpl:
        load_body(args.smpl)  # fail early, with one line, on a bad model file
    check_output_file(args.output, "a prosip cache")  # before preparing, not after it
    try:
        summary = prepare(src, args.output, options, jobs=args.jobs, progress=not args.no_progress)
    except KeyboardInterrupt:  # the workers are stopped already (_pool); no cache was written
        print("prosip-prepare: interrupted", file=sys.stderr)
        return 130
    print(format_summary(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
