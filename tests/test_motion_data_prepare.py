"""prosip-prepare end to end on tiny folders (AMASS tree, CMU subset, DIP-IMU), incl. bad files."""

from __future__ import annotations

import csv
import pickle
import shutil

import numpy as np
import pytest

from prosip.motion.cache import cache_summary, load_sequences
from prosip.motion.prepare import detect_format, main, trim_leading_transition
from prosip.rotations import random_rotations, rot_z
from prosip.types import MotionClip


def _amass_tree(root):
    rng = np.random.default_rng(0)
    for sub, name, n in (("sub1", "walk", 81), ("sub2", "run", 61), ("sub2", "jump", 41), ("sub1", "tiny", 20)):
        folder = root / "DS" / sub
        folder.mkdir(parents=True, exist_ok=True)
        t = np.arange(n) / 120.0
        poses = 0.4 * np.sin(t[:, None] * rng.uniform(1, 5, 156) + rng.uniform(0, 6, 156))
        np.savez(folder / f"{name}_poses.npz", poses=poses, trans=np.stack([t, 0 * t, 0.9 + 0 * t], -1),
                 betas=np.zeros(16), gender=np.array("male"), mocap_framerate=np.array(120.0))
    np.savez(root / "DS" / "sub1" / "shape.npz", betas=np.zeros(16))
    (root / "DS" / "sub2" / "broken_poses.npz").write_bytes(b"PK\x03\x04 this archive was cut off")


def test_prepare_amass_tree_skips_bad_files_and_is_deterministic(tmp_path, capsys):
    _amass_tree(tmp_path / "amass")
    out1, out2 = tmp_path / "c1.npz", tmp_path / "c2.npz"
    args = [str(tmp_path / "amass"), "--test-subjects", "DS/sub2", "--seed", "7", "--no-progress"]
    assert main([*args, "-o", str(out1), "--jobs", "1"]) == 0
    text = capsys.readouterr().out
    assert "broken_poses.npz" in text and "unreadable or truncated" in text
    assert "tiny_poses.npz" in text and "too short (10 frames <= 12)" in text
    assert "shape.npz" not in text
    assert main([*args, "-o", str(out2), "--jobs", "2"]) == 0
    a, b = load_sequences(out1), load_sequences(out2)
    assert [s.name for s in a] == ["DS/sub1/walk", "DS/sub2/jump", "DS/sub2/run"]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.acc, y.acc)
        np.testing.assert_array_equal(x.ori, y.ori)
    assert [s.meta["split"] for s in a] == ["train", "test", "test"]
    assert a[0].source == "synthetic:amass" and a[0].fps == 60 and len(a[0]) == 41 and a[0].meta["noise"]
    summary = cache_summary(out1)
    skipped = sorted(s["file"].rsplit("/", 1)[1] for s in summary["info"]["skipped"])
    assert skipped == ["broken_poses.npz", "tiny_poses.npz"]
    assert summary["splits"]["test"]["subjects"] == ["DS/sub2"]


def test_prepare_mirror_and_no_noise(tmp_path, capsys):
    _amass_tree(tmp_path / "amass")
    out = tmp_path / "m.npz"
    assert main([str(tmp_path / "amass"), "-o", str(out), "--mirror", "--no-noise", "--jobs", "1",
                 "--format", "amass", "--no-progress"]) == 0
    seqs = load_sequences(out)
    assert len(seqs) == 6 and seqs[1].name == seqs[0].name + "~mirror" and not seqs[0].meta["noise"]
    np.testing.assert_allclose(seqs[1].ori[:, 0], np.diag([-1, 1, 1]) @ seqs[0].ori[:, 1] @ np.diag([-1, 1, 1]),
                               atol=1e-5)
    capsys.readouterr()


def test_prepare_noise_params_change_one_term_of_the_error_model(tmp_path, capsys):
    """--noise-param NAME=VALUE: the same draws with one term changed (here: no mounting rotation), recorded in
    the cache's info; unknown names, bad values and --no-noise with it are one-line errors."""
    from prosip.motion.cache import cache_summary

    _amass_tree(tmp_path / "amass")
    caches = {}
    for label, extra in (("default", []), ("mount0", ["--noise-param", "mount_rot_deg=0"]),
                         ("all0", [f"--noise-param={n}=0" for n in ("acc_white_std", "acc_bias_std", "ori_white_deg",
                                                                     "heading_drift_deg_per_sqrt_s", "mount_rot_deg",
                                                                     "placement_std_m")])):
        caches[label] = tmp_path / f"{label}.npz"
        assert main([str(tmp_path / "amass"), "-o", str(caches[label]), "--format", "amass", "--jobs", "1",
                     "--no-progress", *extra]) == 0
    default, mount0, all0 = (load_sequences(caches[k]) for k in ("default", "mount0", "all0"))
    assert len(default) == len(mount0) == len(all0)
    assert not np.allclose(default[0].ori, mount0[0].ori, atol=1e-3), "the mounting rotation is gone"
    np.testing.assert_allclose(default[0].pose, mount0[0].pose, atol=1e-9)
    assert cache_summary(caches["mount0"])["info"]["noise_params"] == {"mount_rot_deg": 0.0}
    assert main([str(tmp_path / "amass"), "-o", str(tmp_path / "exact.npz"), "--format", "amass", "--jobs", "1",
                 "--no-progress", "--no-noise"]) == 0
    np.testing.assert_allclose(all0[0].ori, load_sequences(tmp_path / "exact.npz")[0].ori, atol=1e-5)
    capsys.readouterr()
    for bad in (["--noise-param", "mount=6"], ["--noise-param", "mount_rot_deg=much"],
                ["--noise-param", "mount_rot_deg=-1"], ["--noise-param", "mount_rot_deg=6", "--no-noise"]):
        assert main([str(tmp_path / "amass"), "-o", str(tmp_path / "x.npz"), "--jobs", "1", *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--noise-param" in err[0], err


def test_prepare_speed_augmentation_only_on_the_training_split(tmp_path, capsys):
    _amass_tree(tmp_path / "amass")
    out = tmp_path / "s.npz"
    assert main([str(tmp_path / "amass"), "-o", str(out), "--speeds", "0.5,2", "--mirror", "--no-noise",
                 "--test-subjects", "DS/sub2", "--jobs", "1", "--no-progress"]) == 0
    seqs = {s.name: s for s in load_sequences(out)}
    walk = seqs["DS/sub1/walk"]  # train: 41 frames at 60 Hz, 1 + 2 speeds, each mirrored
    assert {n for n in seqs if n.startswith("DS/sub1/walk")} == {
        "DS/sub1/walk", "DS/sub1/walk@0.5x", "DS/sub1/walk@2x",
        "DS/sub1/walk~mirror", "DS/sub1/walk@0.5x~mirror", "DS/sub1/walk@2x~mirror"}
    assert len(seqs["DS/sub1/walk@0.5x"]) == 81 and len(seqs["DS/sub1/walk@2x"]) == 21
    np.testing.assert_allclose(seqs["DS/sub1/walk@2x"].pose, walk.pose[::2], atol=1e-6)
    assert {n for n in seqs if n.startswith("DS/sub2/run")} == {"DS/sub2/run", "DS/sub2/run~mirror"}  # test
    capsys.readouterr()
    assert main([str(tmp_path / "amass"), "-o", str(out), "--speeds", "fast"]) == 2
    assert "--speeds" in capsys.readouterr().err


def test_prepare_pose_offsets_add_one_offset_copy_of_each_training_clip(tmp_path, capsys):
    _amass_tree(tmp_path / "amass")
    out = tmp_path / "o.npz"
    assert main([str(tmp_path / "amass"), "-o", str(out), "--pose-offsets", "25", "--mirror", "--no-noise",
                 "--test-subjects", "DS/sub2", "--jobs", "1", "--no-progress"]) == 0
    seqs = {s.name: s for s in load_sequences(out)}
    assert {n for n in seqs if n.startswith("DS/sub1/walk")} == {
        "DS/sub1/walk", "DS/sub1/walk+offsets", "DS/sub1/walk~mirror", "DS/sub1/walk+offsets~mirror"}
    assert {n for n in seqs if n.startswith("DS/sub2/run")} == {"DS/sub2/run", "DS/sub2/run~mirror"}  # test
    walk, offset = seqs["DS/sub1/walk"], seqs["DS/sub1/walk+offsets"]
    assert len(walk) == len(offset) and not np.allclose(walk.ori, offset.ori, atol=1e-3)
    capsys.readouterr()
    for bad in ("-5", "120"):
        assert main([str(tmp_path / "amass"), "-o", str(out), "--pose-offsets", bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--pose-offsets" in err[0], err


def test_prepare_amass_with_an_smpl_file_uses_each_subjects_betas(tmp_path, capsys):
    from test_motion_data_smpl import _fake_smpl_arrays

    smpl = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(smpl, **_fake_smpl_arrays())
    caches = {}
    for label, betas in (("mean", np.zeros(16)), ("shaped", np.linspace(-2, 2, 16))):
        _amass_tree(tmp_path / label)
        walk = tmp_path / label / "DS" / "sub1" / "walk_poses.npz"
        data = dict(np.load(walk))
        np.savez(walk, **{**data, "betas": betas})
        caches[label] = tmp_path / f"{label}.npz"
        assert main([str(tmp_path / label), "-o", str(caches[label]), "--smpl", str(smpl), "--no-noise",
                     "--jobs", "1", "--no-progress"]) == 0
    mean, shaped = ({s.name: s for s in load_sequences(c)} for c in caches.values())
    np.testing.assert_allclose(shaped["DS/sub1/walk"].ori, mean["DS/sub1/walk"].ori, atol=1e-9)  # shape-free
    assert np.abs(shaped["DS/sub1/walk"].acc - mean["DS/sub1/walk"].acc).max() > 1e-3  # other sensor points
    np.testing.assert_array_equal(shaped["DS/sub2/run"].acc, mean["DS/sub2/run"].acc)  # its betas are zero
    capsys.readouterr()


def test_prepare_cmu_subset_with_a_corrupt_trial(tmp_path, cmu_dir, capsys):
    """Real CMU trials of three rigs plus one truncated BVH, with the default CMU split."""
    src = tmp_path / "cmu"
    keep = {"09/09_03.bvh", "09/09_06.amc", "06/06_09.bvh", "02/02_03.bvh"}
    with (cmu_dir / "index.tsv").open(newline="") as f:
        reader = csv.DictReader(f, delimiter="\t")
        fields = reader.fieldnames
        rows = [r for r in reader if r["file"] in keep]
    for row in rows:
        (src / row["file"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(cmu_dir / row["file"], src / row["file"])
        if row["skeleton"]:
            shutil.copy(cmu_dir / row["file"].split("/")[0] / row["skeleton"], src / row["file"].split("/")[0])
    bad = dict(rows[0], file="09/09_99.bvh", trial="09_99")
    text = (cmu_dir / "09" / "09_03.bvh").read_text()
    (src / "09" / "09_99.bvh").write_text(text[: len(text) // 3].rsplit("\n", 1)[0].replace("Frames:", "Frames: x"))
    with (src / "index.tsv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, delimiter="\t")
        writer.writeheader()
        writer.writerows([*rows, bad])
    assert detect_format(src) == "cmu"
    out = tmp_path / "cmu.npz"
    assert main([str(src), "-o", str(out), "--jobs", "2", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "09_99.bvh" in printed and "skipped: 1 file(s)" in printed and "unexpected" not in printed
    seqs = load_sequences(out)
    assert sorted(s.name for s in seqs) == ["cmu/02/02_03", "cmu/06/06_09", "cmu/09/09_03", "cmu/09/09_06"]
    assert {s.meta["split"] for s in seqs if s.subject == "02"} == {"test"}
    assert {s.meta["split"] for s in seqs if s.subject == "06"} == {"val"}  # CMU's validation subjects 01, 06, 10
    assert {s.meta["split"] for s in seqs if s.subject not in ("02", "06")} == {"train"}
    assert {s.source for s in seqs} == {"synthetic:bvh:daz", "synthetic:amc:cmu_asf", "synthetic:bvh:iclone_cc"}
    for s in seqs:
        assert s.fps == 60 and np.isfinite(s.acc).all() and np.abs(s.acc).max() < 200


def test_prepare_dip_folder_real_data_split(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for subject, n in (("s_01", 40), ("s_09", 30), ("s_10", 15)):
        (tmp_path / "dip" / subject).mkdir(parents=True)
        data = {"imu_acc": rng.normal(size=(n, 17, 3)), "imu_ori": random_rotations(n * 17, rng).reshape(n, 17, 3, 3),
                "gt": rng.normal(0, 0.1, (n, 72))}
        with (tmp_path / "dip" / subject / "01.pkl").open("wb") as f:
            pickle.dump(data, f, protocol=2)
    out = tmp_path / "dip.npz"
    assert detect_format(tmp_path / "dip") == "dip"
    assert main([str(tmp_path / "dip"), "-o", str(out), "--jobs", "1", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "s_10/01.pkl: too short (3 frames <= 12)" in printed
    test = load_sequences(out, "test")
    assert [s.subject for s in test] == ["s_09"] and test[0].source == "real:dip" and not test[0].meta.get("noise")
    assert [s.subject for s in load_sequences(out, "train")] == ["s_01"]


def test_prepare_user_errors_are_one_line(tmp_path, capsys):
    assert main([str(tmp_path / "nothing"), "-o", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("prosip-prepare: error:") and "nothing" in err and "\n" not in err
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty"), "-o", str(tmp_path / "x.npz")]) == 2
    assert "no index.tsv" in capsys.readouterr().err
    (tmp_path / "allbad" / "s").mkdir(parents=True)
    (tmp_path / "allbad" / "s" / "a_poses.npz").write_bytes(b"garbage")
    assert main([str(tmp_path / "allbad"), "-o", str(tmp_path / "x.npz"), "--no-progress", "--jobs", "1"]) == 2
    err = capsys.readouterr().err
    assert "no usable sequences" in err and "a_poses.npz" in err
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("bad", ["--jobs=0"])
def test_prepare_bad_arguments(tmp_path, bad, capsys):
    _amass_tree(tmp_path / "a")
    assert main([str(tmp_path / "a"), "-o", str(tmp_path / "x.npz"), bad]) == 2
    assert "--jobs" in capsys.readouterr().err


def test_leading_rest_pose_blend_is_trimmed():
    n = 30
    rot = np.broadcast_to(np.eye(3), (n, 24, 3, 3)).copy()
    angles = np.r_[0.0, 1.0, 1.5, 1.7 + 0.05 * np.arange(n - 3)]  # jumps 57°, 29°, 11°, then 3° per frame
    rot[:, 16] = rot_z(angles)
    clip = MotionClip(name="c", local_rot=rot, trans=np.zeros((n, 3)))
    out = trim_leading_transition(clip)
    assert len(out) == n - 3 and out.meta["trimmed_leading_frames"] == 3
    np.testing.assert_array_equal(out.local_rot, rot[3:])
    assert trim_leading_transition(out) is out


def test_importer_nan_is_skipped_not_cached(tmp_path, monkeypatch, capsys):
    """Whatever an importer returns, NaN never reaches the cache: the file is skipped by name."""
    import prosip.motion.amass as amass

    _amass_tree(tmp_path / "a")
    real = amass.load_amass

    def flaky(path, **kw):
        clip = real(path, **kw)
        if "run" in str(path):
            clip.local_rot[3, 5] = np.nan
        return clip

    monkeypatch.setattr(amass, "load_amass", flaky)
    assert main([str(tmp_path / "a"), "-o", str(tmp_path / "x.npz"), "--jobs", "1", "--no-progress"]) == 0
    assert "run_poses.npz: non-finite rotations" in capsys.readouterr().out
    assert [s.name for s in load_sequences(tmp_path / "x.npz")] == ["DS/sub1/walk", "DS/sub2/jump"]
