"""Action spaces: q01/q99 normalisation, proprio convention, ee6d rot6d layout, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gta_app.policy.action_space import (
    EE6DSpace,
    JointSpace,
    build_action_space,
    ee6d_to_poses,
    matrix_from_rot6d,
    rot6d_from_matrix,
)

STATS = {
    "q01": [-1.2, 0.1, -2.0, -0.5, -1.1, -1.6, 0.0],
    "q99": [1.3, 2.4, -0.2, 0.6, 1.0, 1.7, 0.07],
    "joint_indices": [0, 1, 2, 3, 4, 5, 6],
    "num_frames": 12000,
    "num_episodes": 50,
}


def joint_space(**stats) -> JointSpace:
    space = build_action_space({"action_mode": "joint", "joint_norm_stats": STATS | stats})
    assert isinstance(space, JointSpace)
    return space


def raw_from_normalised(normalised: np.ndarray) -> torch.Tensor:
    """A head output [N, 14]: the arm's normalised values, then the unused second arm."""
    raw = np.zeros((len(normalised), 14))
    raw[:, :7] = normalised
    raw[:, 7:] = 0.3
    return torch.tensor(raw, dtype=torch.float32)


def test_joint_proprio_is_the_normalised_state_then_a_zero_arm():
    space = joint_space()
    assert (space.dim_action, space.dim_proprio, space.zeroed_channels) == (14, 14, ())
    state = np.array([0.05, 1.25, -1.1, 0.05, -0.05, 0.05, 0.035])
    proprio = space.normalize_proprio(state)
    q01, q99 = np.array(STATS["q01"]), np.array(STATS["q99"])
    assert proprio.dtype == np.float32 and proprio.shape == (14,)
    np.testing.assert_allclose(proprio[:7], (state - q01) / (q99 - q01) * 2 - 1, atol=1e-6)
    assert np.all(proprio[7:] == 0)
    np.testing.assert_allclose(proprio[:7], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], atol=1e-6)


def test_proprio_gripper_is_clipped_like_the_training_trajectories():
    space = joint_space()
    proprio = space.normalize_proprio(np.array([0, 0, 0, 0, 0, 0, 0.2]))
    assert proprio[6] == 1.0
    assert proprio[0] == pytest.approx((0 + 1.2) / 2.5 * 2 - 1)
    far_joint = space.normalize_proprio(np.array([3.0, 0, 0, 0, 0, 0, 0.0]))
    assert far_joint[0] > 1.0  # joints are not clipped


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7))
def test_normalise_then_postprocess_round_trips(fractions):
    space = joint_space()
    q01, q99 = np.array(STATS["q01"]), np.array(STATS["q99"])
    state = q01 + np.array(fractions) * (q99 - q01)
    normalised = space.normalize_proprio(state)[:7]
    actions = space.postprocess(raw_from_normalised(normalised[None]).double())
    assert actions.shape == (1, 7)
    np.testing.assert_allclose(actions[0], state, atol=1e-6)


def test_postprocess_maps_the_unit_interval_to_q01_q99_in_float64():
    space = joint_space()
    raw = raw_from_normalised(np.stack([-np.ones(7), np.ones(7), np.zeros(7)])).to(torch.bfloat16)
    actions = space.postprocess(raw)
    assert actions.dtype == np.float64 and actions.shape == (3, 7)
    np.testing.assert_allclose(actions[0], STATS["q01"])
    np.testing.assert_allclose(actions[1], STATS["q99"])
    np.testing.assert_allclose(actions[2], (np.array(STATS["q01"]) + STATS["q99"]) / 2)
    batched = space.postprocess(raw.float().numpy()[None])
    assert batched.shape == (1, 3, 7)


def test_degenerate_range_is_replaced_by_one_when_normalising():
    stats_q99 = list(STATS["q99"])
    stats_q99[6] = STATS["q01"][6] + 1e-7  # a gripper that never moved
    space = joint_space(q99=stats_q99)
    proprio = space.normalize_proprio(np.array([0, 0, 0, 0, 0, 0, 0.5e-7]))
    assert proprio[6] == pytest.approx((0.5e-7 - 0.0) / 1.0 * 2 - 1)
    assert np.all(np.isfinite(proprio))
    actions = space.postprocess(raw_from_normalised(np.full((2, 7), [[-1.0], [0.6]])))
    assert actions[:, 6] == pytest.approx([0.0, 0.8e-7], abs=1e-12)  # raw range, as the reference


@pytest.mark.parametrize(
    ("stats", "message"),
    [
        ({"q01": None}, "q01 must be a list of finite numbers"),
        ({"q99": [1.0] * 6}, "must hold 7 values"),
        ({"q99": [1.0] * 6 + [float("nan")]}, "q99 must be a list of finite numbers"),
        ({"q99": [1.3, 2.4, -0.2, 0.6, 1.0, 1.7, -0.1]}, r"q99 < q01 at dimensions \[6\]"),
        ({"joint_indices": [0, 1, 2, 3, 4, 5, 5]}, "distinct"),
        ({"joint_indices": [0, 1, 2, 3, 4, 5, 14]}, "distinct and in"),
        ({"joint_indices": "0-6"}, "list of integers"),
    ],
)
def test_malformed_stats_are_rejected(stats, message):
    with pytest.raises(ValueError, match=message):
        joint_space(**stats)


def test_missing_stats_keys_and_modes_are_rejected():
    with pytest.raises(ValueError, match=r"missing \['q99'\]"):
        build_action_space({"action_mode": "joint", "joint_norm_stats": {"q01": STATS["q01"]}})
    with pytest.raises(ValueError, match="needs joint_norm_stats"):
        build_action_space({"action_mode": "joint"})
    with pytest.raises(ValueError, match="unsupported action_mode 'ee3d'"):
        build_action_space({"action_mode": "ee3d"})
    without_indices = {k: v for k, v in STATS.items() if k != "joint_indices"}
    space = build_action_space({"action_mode": "JOINT", "joint_norm_stats": without_indices})
    assert list(space.joint_indices) == list(range(7))


def test_bad_states_and_raw_shapes_are_rejected():
    space = joint_space()
    with pytest.raises(ValueError, match="7 finite values"):
        space.normalize_proprio(np.zeros(6))
    with pytest.raises(ValueError, match="7 finite values"):
        space.normalize_proprio(np.array([0, 0, 0, 0, 0, np.inf, 0]))
    with pytest.raises(ValueError, match=r"expected raw actions \[..., 14\]"):
        space.postprocess(torch.zeros(5, 20))


# ----------------------------------------------------------------------------- ee6d


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross


def test_rot6d_is_the_first_two_columns_row_major():
    r = rotation([0.3, -0.5, 0.8], 1.1)
    six = rot6d_from_matrix(r)
    np.testing.assert_array_equal(six, [r[0, 0], r[0, 1], r[1, 0], r[1, 1], r[2, 0], r[2, 1]])
    np.testing.assert_allclose(matrix_from_rot6d(six), r, atol=1e-12)


def test_reconstructed_rotations_are_orthonormal_for_noisy_input():
    rng = np.random.default_rng(0)
    six = rng.normal(size=(200, 6))
    mats = matrix_from_rot6d(six)
    np.testing.assert_allclose(mats @ np.swapaxes(mats, -1, -2), np.broadcast_to(np.eye(3), mats.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(mats), 1.0, atol=1e-12)
    # The first column keeps the direction of the first stored column.
    first = six[:, 0::2] / np.linalg.norm(six[:, 0::2], axis=1, keepdims=True)
    np.testing.assert_allclose(mats[:, :, 0], first, atol=1e-12)


def test_ee6d_postprocess_and_poses():
    space = build_action_space({"action_mode": "ee6d"})
    assert isinstance(space, EE6DSpace)
    assert (space.dim_action, space.zeroed_channels) == (20, (9, 19))
    r = rotation([1, 2, 3], 0.7)
    raw = torch.zeros(3, 20)
    raw[:, :3] = torch.tensor([0.3, -0.1, 0.25])
    raw[:, 3:9] = torch.tensor(rot6d_from_matrix(r), dtype=torch.float32)
    raw[:, 9] = torch.tensor([-2.0, 0.0, 3.0])
    raw[:, 10:] = 5.0
    actions = space.postprocess(raw)
    assert actions.shape == (3, 10)
    np.testing.assert_allclose(actions[:, 9], 1 / (1 + np.exp(-np.array([-2.0, 0.0, 3.0]))))
    poses, gripper = ee6d_to_poses(actions)
    assert poses.shape == (3, 4, 4) and gripper.shape == (3,)
    np.testing.assert_allclose(poses[0, :3, :3], r, atol=1e-6)
    np.testing.assert_allclose(poses[:, :3, 3], np.tile([0.3, -0.1, 0.25], (3, 1)), atol=1e-7)
    np.testing.assert_array_equal(poses[:, 3], np.tile([0, 0, 0, 1.0], (3, 1)))
    with pytest.raises(ValueError, match=r"\[N, 10\]"):
        ee6d_to_poses(actions[:, :9])


def test_ee6d_proprio_zeroes_the_gripper_and_the_second_arm():
    space = EE6DSpace()
    state = np.concatenate([[0.3, -0.1, 0.25], rot6d_from_matrix(np.eye(3)), [1.0]])
    proprio = space.normalize_proprio(state)
    assert proprio.shape == (20,)
    np.testing.assert_allclose(proprio[:9], state[:9], atol=1e-7)
    assert proprio[9] == 0 and np.all(proprio[10:] == 0)
    with pytest.raises(ValueError, match="10 finite values"):
        space.normalize_proprio(state[:7])


def test_actions_are_due_one_interval_after_the_observation():
    joint = joint_space()
    offsets = joint.action_offsets_s(100)
    assert offsets.shape == (100,)
    assert offsets[0] == pytest.approx(0.0333) and offsets[-1] == pytest.approx(3.33)
    np.testing.assert_allclose(np.diff(offsets), 0.0333)
    assert EE6DSpace().action_offsets_s(30)[0] == pytest.approx(1 / 30)
    with pytest.raises(ValueError, match="num_actions"):
        joint.action_offsets_s(0)
