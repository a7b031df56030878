"""Dataset loaders on tiny files written in each real format: AMASS .npz, DIP-IMU .pkl, TotalCapture .pkl."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from prosip.errors import InputFileError
from prosip.motion.amass import AMASS_TO_Y_UP, load_amass
from prosip.motion.dip import DiscardedSequence, fill_nans, load_dip
from prosip.motion.totalcapture import load_totalcapture, positions_file_for, read_tc_positions
from prosip.rotations import axis_angle_to_matrix, random_rotations


def _write_amass(path, n=40, width=156, fps=120.0, key="mocap_framerate", seed=0):
    rng = np.random.default_rng(seed)
    poses = rng.normal(0, 0.3, (n, width))
    trans = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    np.savez(path, poses=poses, trans=trans, betas=rng.normal(size=16), gender=np.array("male"),
             dmpls=np.zeros((n, 8)), **{key: np.array(fps)})
    return poses, trans


def test_amass_smplh_120hz_to_smpl_60hz_y_up(tmp_path):
    path = tmp_path / "01_01_poses.npz"
    poses, trans = _write_amass(path, n=41)
    clip = load_amass(path)
    assert clip.fps == 60 and len(clip) == 21 and clip.source == "amass" and clip.subject == tmp_path.name
    assert clip.name == "01_01" and clip.betas.shape == (10,) and clip.meta["gender"] == "male"
    aa = poses.reshape(41, 52, 3)[::2]
    np.testing.assert_allclose(clip.local_rot[:, 1:23], axis_angle_to_matrix(aa[:, 1:23]), atol=1e-12)
    np.testing.assert_allclose(clip.local_rot[:, 23], axis_angle_to_matrix(aa[:, 37]), atol=1e-12)
    np.testing.assert_allclose(clip.local_rot[:, 0], AMASS_TO_Y_UP @ axis_angle_to_matrix(aa[:, 0]), atol=1e-12)
    np.testing.assert_allclose(clip.trans, trans[::2] @ AMASS_TO_Y_UP.T, atol=1e-6)
    # z-up "up" becomes y-up "up"
    np.testing.assert_allclose(AMASS_TO_Y_UP @ [0, 0, 1.0], [0, 1, 0], atol=1e-6)


def test_amass_smplx_stageii_and_other_rates(tmp_path):
    path = tmp_path / "walk_stageii.npz"
    poses, _ = _write_amass(path, n=30, width=165, fps=60.0, key="mocap_frame_rate")
    clip = load_amass(path)
    assert len(clip) == 30
    aa = poses.reshape(30, 55, 3)
    np.testing.assert_allclose(clip.local_rot[:, 22], axis_angle_to_matrix(aa[:, 25]), atol=1e-12)
    np.testing.assert_allclose(clip.local_rot[:, 23], axis_angle_to_matrix(aa[:, 40]), atol=1e-12)
    odd = tmp_path / "odd_poses.npz"
    _write_amass(odd, n=101, width=72, fps=100.0)
    clip = load_amass(odd)  # resampled with slerp (TransPose would skip it)
    assert clip.fps == 60 and len(clip) == 61 and clip.meta["resampled"] and clip.meta["source_fps"] == 100


def test_amass_bad_files(tmp_path):
    shape = tmp_path / "shape.npz"
    np.savez(shape, betas=np.zeros(16), gender=np.array("female"))
    with pytest.raises(InputFileError, match="missing poses"):
        load_amass(shape)
    nofps = tmp_path / "a_poses.npz"
    np.savez(nofps, poses=np.zeros((5, 156)), trans=np.zeros((5, 3)))
    with pytest.raises(InputFileError, match="no mocap_framerate"):
        load_amass(nofps)
    junk = tmp_path / "junk_poses.npz"
    junk.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(InputFileError, match="junk_poses.npz: unreadable or truncated"):
        load_amass(junk)
    wide = tmp_path / "w_poses.npz"
    np.savez(wide, poses=np.zeros((5, 99)), trans=np.zeros((5, 3)), mocap_framerate=np.array(60.0))
    with pytest.raises(InputFileError, match=r"expected \(T, 72\|156\|165\)"):
        load_amass(wide)


def test_nan_filling_follows_transpose():
    x = np.array([1.0, np.nan, np.nan, np.nan, 5.0])
    np.testing.assert_array_equal(fill_nans(x, passes=1), [1, 1, np.nan, 5, 5])
    np.testing.assert_array_equal(fill_nans(x, passes=2), [1, 1, 1, 5, 5])
    long_gap = np.r_[1.0, [np.nan] * 10, 2.0]
    assert np.isnan(fill_nans(long_gap)).sum() == 2  # 4 passes fill 4 frames from each side


def _dip_data(n=60, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "imu_acc": rng.normal(size=(n, 17, 3)),
        "imu_ori": random_rotations(n * 17, rng).reshape(n, 17, 3, 3),
        "gt": rng.normal(0, 0.2, (n, 72)),
        "sop": np.zeros((n, 10)),
    }


def test_dip_selects_sensors_fills_trims(tmp_path):
    data = _dip_data()
    data["imu_acc"][20:23, 7] = np.nan  # a short dropout on the left forearm: filled
    data["imu_acc"][:, 5] = np.nan  # an unused sensor: irrelevant
    data["imu_ori"][0:3, 2] = np.nan  # inside the trimmed frames
    (tmp_path / "s_09").mkdir()
    path = tmp_path / "s_09" / "01_a.pkl"
    with path.open("wb") as f:
        pickle.dump(data, f, protocol=2)
    seq = load_dip(path)
    assert len(seq) == 48 and seq.subject == "s_09" and seq.meta["split"] == "test"
    assert seq.source == "real:dip" and seq.name == "s_09/01_a"
    sel = [7, 8, 11, 12, 0, 2]
    np.testing.assert_allclose(seq.ori, data["imu_ori"][6:-6][:, sel], atol=1e-6)
    np.testing.assert_allclose(seq.acc[:14], data["imu_acc"][6:20][:, sel], atol=1e-6)
    np.testing.assert_allclose(seq.acc[14, 0], data["imu_acc"][19, 7], atol=1e-6)  # frame 20 <- frame 19
    np.testing.assert_allclose(seq.acc[16, 0], data["imu_acc"][23, 7], atol=1e-6)  # frame 22 <- frame 23
    np.testing.assert_allclose(seq.pose, axis_angle_to_matrix(data["gt"][6:-6].reshape(-1, 24, 3)), atol=1e-6)
    np.testing.assert_array_equal(seq.trans, 0.0)


def test_dip_discards_sequences_with_long_gaps(tmp_path):
    data = _dip_data()
    data["imu_ori"][20:40, 0] = np.nan  # head sensor lost for 20 frames
    path = tmp_path / "s_01" / "bad.pkl"
    path.parent.mkdir()
    with path.open("wb") as f:
        pickle.dump(data, f, protocol=2)
    with pytest.raises(DiscardedSequence, match="NaN left in imu_ori"):
        load_dip(path)
    wrong = tmp_path / "s_01" / "wrong.pkl"
    with wrong.open("wb") as f:
        pickle.dump({"imu_acc": np.zeros((5, 17, 3))}, f, protocol=2)
    with pytest.raises(InputFileError, match="missing imu_ori, gt"):
        load_dip(wrong)


def _write_positions(path, n, seed=0):
    rng = np.random.default_rng(seed)
    spine = rng.normal(0, 10, (n, 3))
    hips = rng.normal(0, 10, (n, 3))
    lines = ["Hips\tSpine\tHead"]
    for k in range(n):
        lines.append("\t".join(" ".join(f"{v:.6f}" for v in p) for p in (hips[k], spine[k], hips[k])))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return spine


def test_totalcapture_reorders_truncates_and_adds_translation(tmp_path):
    rng = np.random.default_rng(1)
    n = 50
    data = {"ori": random_rotations(n * 6, rng).reshape(n, 6, 3, 3), "acc": rng.normal(size=(n, 6, 3)),
            "gt": rng.normal(0, 0.2, (n + 3, 72))}
    path = tmp_path / "dip_tc" / "s1_acting1.pkl"
    path.parent.mkdir()
    with path.open("wb") as f:
        pickle.dump(data, f, protocol=2)
    seq = load_totalcapture(path)
    assert len(seq) == n and seq.subject == "S1" and seq.source == "real:totalcapture"
    order = [2, 3, 0, 1, 4, 5]
    np.testing.assert_allclose(seq.ori, data["ori"][:, order], atol=1e-6)
    np.testing.assert_allclose(seq.acc[:, 0], data["acc"][:, 2], atol=1e-6)  # canonical 0 = left forearm = pkl 2
    np.testing.assert_allclose(seq.pose, axis_angle_to_matrix(data["gt"][:n].reshape(n, 24, 3)), atol=1e-6)
    spine = _write_positions(tmp_path / "tc" / "S1" / "acting1" / "gt_skel_gbl_pos.txt", n - 5)
    pos_file = positions_file_for(tmp_path / "tc", path)
    assert pos_file is not None
    seq = load_totalcapture(path, positions_path=pos_file)
    assert len(seq) == n - 5
    expected = (spine - spine[0]) * 0.0254 * np.array([-1.0, 1.0, -1.0])
    np.testing.assert_allclose(seq.trans, expected, atol=1e-7)
    np.testing.assert_allclose(read_tc_positions(pos_file)[0], 0.0, atol=1e-6)
    assert positions_file_for(tmp_path / "tc", tmp_path / "s5_acting3.pkl") is None


def test_totalcapture_bad_inputs(tmp_path):
    path = tmp_path / "s2_walking1.pkl"
    with path.open("wb") as f:
        pickle.dump({"ori": np.zeros((4, 6, 3, 3)), "acc": np.zeros((4, 6, 3))}, f, protocol=2)
    with pytest.raises(InputFileError, match="missing gt"):
        load_totalcapture(path)
    pos = tmp_path / "gt_skel_gbl_pos.txt"
    pos.write_text("Hips\tHead\n0 0 0\t1 1 1\n")
    with pytest.raises(InputFileError, match="no 'Spine' column"):
        read_tc_positions(pos)
