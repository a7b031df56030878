"""Model I/O conventions: input normalisation layouts, pose targets and reconstruction, the contract."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prosip import features, skeleton
from prosip.contract import ModelContract
from prosip.errors import ContractError
from prosip.rotations import random_rotations, rot_y


def _random_reading(rng, n=5):
    return random_rotations(n * 6, rng).reshape(n, 6, 3, 3), rng.normal(scale=5.0, size=(n, 6, 3))


def test_layouts_have_the_documented_sizes_and_values():
    rng = np.random.default_rng(0)
    ori, acc = _random_reading(rng)
    x60 = features.normalize_imu(ori, acc, "prosip60")
    x72 = features.normalize_imu(ori, acc, "transpose72")
    assert x60.shape == (5, 60) and x72.shape == (5, 72) and x60.dtype == np.float32
    r5 = ori[:, 5]
    # slot 2 in the 5 x (9 + 3) layout: rows 24..35
    expect_rot = np.swapaxes(r5, -1, -2) @ ori[:, 2]
    expect_acc = np.einsum("nji,nj->ni", r5, acc[:, 2] - acc[:, 5]) / features.ACC_SCALE
    assert np.allclose(x60[:, 24:33], expect_rot.reshape(5, 9), atol=1e-6)
    assert np.allclose(x60[:, 33:36], expect_acc, atol=1e-6)
    # TransPose layout: accelerations first, root's own orientation last
    assert np.allclose(x72[:, 6:9], expect_acc, atol=1e-6)
    assert np.allclose(x72[:, 63:72], r5.reshape(5, 9), atol=1e-6)
    with pytest.raises(ValueError):
        features.normalize_imu(ori, acc, "nope")


def test_prosip63_is_prosip60_then_the_pelvis_tilt():
    """prosip63 = prosip60's 60 values, then the world's up direction seen from the pelvis sensor, R_5ᵀ ŷ: upright
    (0, 1, 0); the pelvis pitched forward by 30° reads the same tilt whichever way the body faces."""
    rng = np.random.default_rng(5)
    ori, acc = _random_reading(rng)
    x63 = features.normalize_imu(ori, acc, "prosip63")
    assert x63.shape == (5, 63) and features.num_features("prosip63") == 63
    np.testing.assert_allclose(x63[:, :60], features.normalize_imu(ori, acc, "prosip60"), atol=1e-7)
    np.testing.assert_allclose(x63[:, 60:], np.swapaxes(ori[:, 5], -1, -2) @ np.array([0.0, 1.0, 0.0]), atol=1e-6)
    upright = np.broadcast_to(np.eye(3), (1, 6, 3, 3)).copy()
    np.testing.assert_allclose(features.normalize_imu(upright, np.zeros((1, 6, 3)), "prosip63")[0, 60:], [0, 1, 0])
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.5236), -np.sin(0.5236)], [0.0, np.sin(0.5236), np.cos(0.5236)]])
    leaning = upright.copy()
    leaning[0, 5] = pitch
    tilt = features.normalize_imu(leaning, np.zeros((1, 6, 3)), "prosip63")[0, 60:]
    assert np.degrees(np.arccos(tilt[1])) == pytest.approx(30.0, abs=0.01)
    for heading in (0.7, 2.5):
        turned = rot_y(heading) @ leaning
        np.testing.assert_allclose(features.normalize_imu(turned, np.zeros((1, 6, 3)), "prosip63")[0, 60:], tilt,
                                   atol=1e-6)


@pytest.mark.parametrize("layout", ["prosip60", "prosip63", "transpose72"])
def test_feature_ring_writes_what_normalize_imu_computes(layout: str):
    """The daemon's ring (one frame at a time, in place) holds normalize_imu's rows, oldest first."""
    rng = np.random.default_rng(6)
    ori, acc = _random_reading(rng, n=9)
    ring = features.FeatureRing(4, layout)
    for o, a in zip(ori, acc, strict=True):
        ring.push(o, a)
    np.testing.assert_allclose(ring.window()[0], features.normalize_imu(ori[-4:], acc[-4:], layout), atol=1e-6)


def test_inputs_do_not_depend_on_heading():
    """Root-relative inputs: turning the whole body (and its accelerations) changes nothing."""
    rng = np.random.default_rng(1)
    ori, acc = _random_reading(rng)
    turn = rot_y(0.7)
    for layout in ("prosip60", "prosip63"):
        turned = features.normalize_imu(turn @ ori, np.einsum("ij,nkj->nki", turn, acc), layout)
        assert np.allclose(turned, features.normalize_imu(ori, acc, layout), atol=1e-5)


def test_targets_reconstruct_the_pose_on_reduced_joints():
    rng = np.random.default_rng(2)
    local = random_rotations(3 * 24, rng).reshape(3, 24, 3, 3)
    local[:, list(skeleton.IGNORED_JOINTS[1:])] = np.eye(3)
    targets = features.pose_targets(local)
    assert targets.shape == (3, 15, 3, 3)
    full = features.reduced_to_full_local(targets, local[:, 0])
    assert np.allclose(full, local, atol=1e-5)
    assert np.allclose(features.local_to_global(features.global_to_local(local)), local, atol=1e-10)


def test_contract_round_trip_and_refusals():
    contract = ModelContract(output_time_index=20, graph="deploy_window", training={"steps": 3})
    back = ModelContract.from_json(contract.to_json())
    assert back == contract and back.window_length == 26
    bad = json.loads(contract.to_json())
    bad["input_layout"] = "mystery"
    with pytest.raises(ContractError, match="input_layout"):
        ModelContract.from_json(json.dumps(bad))
    bad = json.loads(contract.to_json())
    bad["contract_version"] = 99
    with pytest.raises(ContractError, match="contract_version"):
        ModelContract.from_json(json.dumps(bad))
    with pytest.raises(ContractError, match="JSON"):
        ModelContract.from_json("{not json")


def test_skeleton_sets_are_consistent():
    assert sorted(skeleton.REDUCED_JOINTS + skeleton.IGNORED_JOINTS) == list(range(24))
    assert all(skeleton.PARENTS[j] in skeleton.REDUCED_JOINTS or skeleton.PARENTS[j] == 0
               for j in skeleton.REDUCED_JOINTS)
    assert [skeleton.MIRROR_JOINTS[j] for j in skeleton.MIRROR_JOINTS] == list(range(24))
    assert skeleton.JOINT_NAMES[skeleton.MIRROR_JOINTS[18]] == "right_elbow"
    assert skeleton.site_index("root") == 5 and skeleton.site_index("left-forearm") == 0
    with pytest.raises(ValueError, match="unknown body site"):
        skeleton.site_index("tail")
