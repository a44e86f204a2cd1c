"""Piper kinematics: FK against an independent construction and AgileX's FK; IK round trips."""

from __future__ import annotations

import math

import numpy as np
import pytest
from piper_sdk.kinematics.piper_fk import C_PiperForwardKinematics

from drivers.piper.kinematics import (
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    flange_pose,
    inverse_kinematics,
    jacobian,
    pose_from_xyz_rpy,
    rotation_from_rpy,
    rpy_from_rotation,
    within_limits,
)

RNG = np.random.default_rng(7)
RANDOM_Q = [RNG.uniform(JOINT_LOWER_RAD, JOINT_UPPER_RAD) for _ in range(20)]


def _rot_x(angle: float) -> np.ndarray:
    t = np.eye(4)
    t[1:3, 1:3] = [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
    return t


def _rot_z(angle: float) -> np.ndarray:
    t = np.eye(4)
    t[0:2, 0:2] = [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
    return t


def _trans(x: float = 0.0, z: float = 0.0) -> np.ndarray:
    t = np.eye(4)
    t[0, 3], t[2, 3] = x, z
    return t


def _independent_fk(q: np.ndarray) -> np.ndarray:
    """The vendor DH table (mm, degrees) as an explicit product of elementary motions."""
    a = [0, 0, 285.03, -21.98, 0, 0]
    alpha = [0, -90, 0, 90, -90, 90]
    offset = [0, -172.22, -102.78, 0, 0, 0]
    d = [123, 0, 0, 250.75, 0, 91]
    pose = np.eye(4)
    for i in range(6):
        pose = pose @ _rot_x(math.radians(alpha[i])) @ _trans(x=a[i] / 1000) @ _rot_z(
            q[i] + math.radians(offset[i])) @ _trans(z=d[i] / 1000)
    return pose


@pytest.mark.parametrize("q", RANDOM_Q[:8])
def test_fk_matches_an_independent_product_of_motions(q: np.ndarray) -> None:
    np.testing.assert_allclose(flange_pose(q), _independent_fk(q), atol=1e-12)


def test_zero_pose_matches_the_vendor_home_position() -> None:
    # piper_fk.py documents the flange at q = 0 as (56.128, 0, 213.266) mm, rpy (0, 85, 0) deg.
    pose = flange_pose(np.zeros(6))
    np.testing.assert_allclose(pose[:3, 3] * 1000, [56.128, 0.0, 213.266], atol=1e-3)
    np.testing.assert_allclose(np.degrees(rpy_from_rotation(pose[:3, :3])), [0.0, 85.0, 0.0], atol=1e-9)


@pytest.mark.parametrize(("variant", "dh_is_offset"), [("2deg", 1), ("legacy", 0)])
@pytest.mark.parametrize("q", RANDOM_Q)
def test_fk_matches_the_vendor_fk(q: np.ndarray, variant: str, dh_is_offset: int) -> None:
    x, y, z, roll, pitch, yaw = C_PiperForwardKinematics(dh_is_offset).CalFK(list(q))[-1]
    expected = pose_from_xyz_rpy(np.array([x, y, z]) / 1000, np.radians([roll, pitch, yaw]))
    np.testing.assert_allclose(flange_pose(q, variant), expected, atol=1e-9)


@pytest.mark.parametrize("rpy", [(0.3, -1.2, 2.9), (-2.0, 0.4, -0.7), (0.0, 0.0, 0.0)])
def test_rpy_round_trip(rpy: tuple[float, float, float]) -> None:
    np.testing.assert_allclose(rpy_from_rotation(rotation_from_rpy(*rpy)), rpy, atol=1e-12)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_rpy_at_gimbal_lock_gives_the_same_rotation(pitch: float) -> None:
    rotation = rotation_from_rpy(0.7, pitch, 0.0)
    roll, pitch_back, yaw = rpy_from_rotation(rotation)
    assert yaw == 0.0 and pitch_back == pytest.approx(pitch)
    np.testing.assert_allclose(rotation_from_rpy(roll, pitch_back, yaw), rotation, atol=1e-12)


def test_jacobian_matches_finite_differences() -> None:
    q = RANDOM_Q[0]
    jac = jacobian(q)
    eps = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        np.testing.assert_allclose(jac[:3, i], (flange_pose(q + dq)[:3, 3] - flange_pose(q - dq)[:3, 3]) / (2 * eps),
                                   atol=1e-6)


def test_ik_round_trips_over_random_reachable_configurations() -> None:
    """FK(IK(FK(q))) == FK(q) from a seed 0.2 rad (1 sigma) away.

    A local solver can be trapped against a joint limit near a singularity, so a small
    failure rate is allowed; every answer it does give must be exact and inside the limits.
    """
    rng = np.random.default_rng(11)
    solved = 0
    trials = 60
    for _ in range(trials):
        q = rng.uniform(JOINT_LOWER_RAD + 0.05, JOINT_UPPER_RAD - 0.05)
        target = flange_pose(q)
        seed = np.clip(q + rng.normal(0.0, 0.2, 6), JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        solution = inverse_kinematics(target, seed, max_iters=300)
        if solution is None:
            continue
        solved += 1
        assert within_limits(solution)
        reached = flange_pose(solution)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) <= 1e-4
        angle = math.acos(np.clip((np.trace(reached[:3, :3].T @ target[:3, :3]) - 1) / 2, -1, 1))
        assert angle <= 1e-3
    assert solved >= 0.95 * trials


def test_ik_from_home_reaches_a_pose_in_front_of_the_arm() -> None:
    q = np.array([0.4, 1.2, -1.0, 0.3, -0.5, 0.2])
    solution = inverse_kinematics(flange_pose(q), np.zeros(6), max_iters=500)
    assert solution is not None
    np.testing.assert_allclose(flange_pose(solution)[:3, 3], flange_pose(q)[:3, 3], atol=1e-4)


def test_ik_returns_none_when_unreachable() -> None:
    target = pose_from_xyz_rpy(np.array([2.0, 0.0, 0.5]), np.zeros(3))
    assert inverse_kinematics(target, np.zeros(6)) is None


def test_ik_rejects_a_bad_target_shape() -> None:
    with pytest.raises(ValueError, match="4x4"):
        inverse_kinematics(np.eye(3), np.zeros(6))
