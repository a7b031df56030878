"""The prepared-data cache: round trip, splits, summary, and one-line errors on bad files."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from prosip.errors import InputFileError
from prosip.features import normalize_imu, pose_targets
from prosip.motion.body import builtin_body
from prosip.motion.cache import cache_summary, load_sequences, save_cache
from prosip.motion.imu import synthesize
from prosip.motion.sensor_noise import SensorNoise
from prosip.rotations import axis_angle_to_matrix
from prosip.types import ImuSequence, MotionClip


def _sequences() -> list[ImuSequence]:
    rng = np.random.default_rng(0)
    body = builtin_body()
    out = []
    for i, (subject, n) in enumerate([("01", 80), ("02", 70), ("01", 65)]):
        t = np.arange(n) / 60.0
        aa = 0.5 * np.sin(t[:, None, None] * rng.uniform(1, 3, (1, 24, 3)) + rng.uniform(0, 6, (1, 24, 3)))
        clip = MotionClip(name=f"{subject}_{i}", local_rot=axis_angle_to_matrix(aa),
                          trans=np.stack([t, 0.9 + 0 * t, 0.2 * t], -1), subject=subject, source="test",
                          meta={"file": f"{subject}/{i}.bvh", "betas": np.zeros(2)})
        out.append(synthesize(clip, body, SensorNoise(seed=i)))
    return out


def test_round_trip_keeps_every_field(tmp_path):
    seqs = _sequences()
    path = save_cache(tmp_path / "c.npz", seqs, {"02": "test"}, info={"body": "builtin"})
    back = load_sequences(path)
    assert [s.name for s in back] == [s.name for s in seqs]
    for a, b in zip(seqs, back, strict=True):
        assert isinstance(b, ImuSequence) and b.ori.dtype == np.float32
        np.testing.assert_allclose(b.ori, a.ori, atol=2e-6)
        np.testing.assert_allclose(b.pose, a.pose, atol=2e-6)
        np.testing.assert_allclose(b.acc, a.acc, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(b.trans, a.trans, atol=1e-6)
        assert (b.subject, b.source, b.fps) == (a.subject, a.source, a.fps)
        assert b.meta["file"] == a.meta["file"] and b.meta["noise"] is True
    assert [s.meta["split"] for s in back] == ["train", "test", "train"]
    assert [s.name for s in load_sequences(path, "test")] == ["02_1"]
    assert [s.name for s in load_sequences(path, "train")] == ["01_0", "01_2"]
    with pytest.raises(InputFileError, match="no sequences in split 'val'"):
        load_sequences(path, "val")


def test_summary_counts_minutes_per_split_and_source(tmp_path):
    path = save_cache(tmp_path / "c.npz", _sequences(), {"02": "test"}, info={"skipped": []})
    s = cache_summary(path)
    assert s["sequences"] == 3 and s["frames"] == 215
    assert s["minutes"] == pytest.approx(215 / 60 / 60, abs=1e-3)
    assert s["splits"]["test"]["sequences"] == 1 and s["splits"]["train"]["subjects"] == ["01"]
    assert s["sources"]["synthetic:test"]["frames"] == 215
    assert s["info"] == {"skipped": []}


def test_cache_feeds_the_training_features(tmp_path):
    path = save_cache(tmp_path / "c.npz", _sequences(), {})
    for seq in load_sequences(path):
        x = normalize_imu(seq.ori, seq.acc)
        y = pose_targets(seq.pose)
        assert x.shape == (len(seq), 60) and np.isfinite(x).all()
        assert y.shape == (len(seq), 15, 3, 3)
    data = pytest.importorskip("prosip.models.data")
    source = data.WindowSource("cache", load_sequences(path), window=60)
    assert source.num_sequences == 3


def test_empty_cache_round_trips(tmp_path):
    path = save_cache(tmp_path / "e.npz", [], {})
    assert load_sequences(path) == [] and cache_summary(path)["sequences"] == 0


def test_bad_cache_files_give_one_line_errors(tmp_path):
    good = save_cache(tmp_path / "good.npz", _sequences(), {})
    cases = {}
    cases["missing"] = tmp_path / "missing.npz"
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"definitely not a zip file")
    cases["junk"] = junk
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(good.read_bytes()[:5000])
    cases["truncated"] = trunc
    other = tmp_path / "other.npz"
    np.savez(other, poses=np.zeros((3, 72)))
    cases["no index"] = other
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, index=np.array(json.dumps({"format": "something-else"})))
    cases["wrong tag"] = wrong
    short = tmp_path / "short.npz"
    with np.load(good) as d:
        arrays = {k: d[k] for k in d.files}
    arrays["acc"] = arrays["acc"][:-3]
    np.savez(short, **arrays)
    cases["inconsistent"] = short
    for why, path in cases.items():
        with pytest.raises(InputFileError) as err:
            load_sequences(path)
        msg = str(err.value)
        assert path.name in msg and "\n" not in msg, (why, msg)
    assert zipfile.is_zipfile(good)
