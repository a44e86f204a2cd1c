"""Forward kinematics of the Piper (modified DH), the frame the wrist camera rides on.

T_i = RotX(alpha_i) . TransX(a_i) . RotZ(theta_i + offset_i) . TransZ(d_i), as in AgileX's
`piper_fk.py`. Lengths are metres here (the vendor table is in millimetres). Two theta
offset variants exist in the vendor SDK; the "2 deg offset" one is the default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

A_M = np.array([0.0, 0.0, 285.03, -21.98, 0.0, 0.0]) / 1000.0
ALPHA = np.array([0.0, -math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2])
D_M = np.array([123.0, 0.0, 0.0, 250.75, 0.0, 91.0]) / 1000.0
# Hardware ranges (piper_can.md); the app's configured limits may only be narrower.
JOINT_LOWER_RAD = np.array([-2.6179939, 0.0, -2.9670597, -1.7453292, -1.2217305, -2.0943951])
JOINT_UPPER_RAD = np.array([2.6179939, 3.1415926, 0.0, 1.7453292, 1.2217305, 2.0943951])
GRIPPER_MAX_M = 0.07
MAX_JOINT_SPEED_RAD_S = 3.0

THETA_OFFSETS = {
    "2deg": np.radians([0.0, -172.22, -102.78, 0.0, 0.0, 0.0]),
    "legacy": np.radians([0.0, -174.22, -100.78, 0.0, 0.0, 0.0]),
}


def link_transform(a: float, alpha: float, d: float, theta: float) -> np.ndarray:
    """One modified-DH link: RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    ca, sa = math.cos(alpha), math.sin(alpha)
    ct, st = math.cos(theta), math.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -d * sa],
            [st * sa, ct * sa, ca, d * ca],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def link_frames(q: np.ndarray, variant: str = "2deg") -> list[np.ndarray]:
    """Base-frame poses of links 1..6 (4x4, metres) for joint angles `q` (rad)."""
    offsets = THETA_OFFSETS[variant]
    pose = np.eye(4)
    frames = []
    for i in range(6):
        pose = pose @ link_transform(A_M[i], ALPHA[i], D_M[i], float(q[i]) + offsets[i])
        frames.append(pose)
    return frames


def flange_pose(q: np.ndarray, variant: str = "2deg") -> np.ndarray:
    """Pose of the flange (link 6) in the base frame, 4x4 homogeneous, metres."""
    return link_frames(q, variant)[-1]


@dataclass(frozen=True)
class PiperModel:
    """The Piper's forward kinematics and joint range as one value, for code that is given
    an arm rather than knowing one (the policy's `ArmModel`)."""

    variant: str = "2deg"

    def flange_pose(self, q: np.ndarray) -> np.ndarray:
        return flange_pose(q, self.variant)

    @property
    def rest_q(self) -> np.ndarray:
        """The middle of every joint's range."""
        return (JOINT_LOWER_RAD + JOINT_UPPER_RAD) / 2


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), the convention of the arm's end-pose feedback."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rpy_from_rotation(rotation: np.ndarray) -> tuple[float, float, float]:
    """Inverse of `rotation_from_rpy`, pitch in [-pi/2, pi/2] (roll carries yaw at gimbal lock)."""
    r = rotation
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if abs(r[2, 0]) > 1.0 - 1e-9:
        return math.atan2(r[0, 1] * math.copysign(1.0, -r[2, 0]), r[1, 1]), pitch, 0.0
    return math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])


def pose_from_xyz_rpy(xyz_m: np.ndarray, rpy_rad: np.ndarray) -> np.ndarray:
    """4x4 pose from a position (m) and roll/pitch/yaw (rad)."""
    pose = np.eye(4)
    pose[:3, :3] = rotation_from_rpy(*(float(v) for v in rpy_rad))
    pose[:3, 3] = xyz_m
    return pose


def within_limits(q: np.ndarray, margin_rad: float = 0.0) -> bool:
    """True when every joint angle lies inside the limits (shrunk by `margin_rad`)."""
    q = np.asarray(q, dtype=float)
    return bool(np.all(q >= JOINT_LOWER_RAD + margin_rad) and np.all(q <= JOINT_UPPER_RAD - margin_rad))


def jacobian(q: np.ndarray, variant: str = "2deg") -> np.ndarray:
    """Geometric 6x6 Jacobian of the flange (linear rows first) in the base frame."""
    frames = link_frames(q, variant)
    p_end = frames[-1][:3, 3]
    jac = np.empty((6, 6))
    for i, frame in enumerate(frames):
        axis = frame[:3, 2]  # modified DH: joint i turns about z of frame i
        jac[:3, i] = np.cross(axis, p_end - frame[:3, 3])
        jac[3:, i] = axis
    return jac


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle vector (base frame) that rotates `current` onto `target`."""
    r = target @ current.T
    cos_angle = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos_angle)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin_angle = math.sin(angle)
    if sin_angle < 1e-6:
        if angle < 1e-3:
            return 0.5 * axis
        # Near pi: the axis is the dominant column of (R + I) / 2.
        b = (r + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(b)))
        axis = b[:, k] / math.sqrt(max(b[k, k], 1e-12))
        return angle * axis
    return angle / (2.0 * sin_angle) * axis


def inverse_kinematics(
    target_pose: np.ndarray,
    q_seed: np.ndarray,
    *,
    max_iters: int = 200,
    tol_m: float = 1e-4,
    tol_rad: float = 1e-3,
    damping: float = 0.05,
    variant: str = "2deg",
) -> np.ndarray | None:
    """Damped-least-squares IK from `q_seed`, kept inside the joint limits.

    Returns joint angles (rad) whose flange pose is within `tol_m` and `tol_rad` of
    `target_pose`, or None when the iteration does not get there (unreachable, or only
    reachable outside the limits). Rotation error is scaled by the wrist length so metres
    and radians weigh alike in the damped step.
    """
    target_pose = np.asarray(target_pose, dtype=float)
    if target_pose.shape != (4, 4):
        raise ValueError(f"target pose must be 4x4, got shape {target_pose.shape}")
    q = np.clip(np.asarray(q_seed, dtype=float).reshape(6), JOINT_LOWER_RAD, JOINT_UPPER_RAD)
    rot_scale = 0.1  # m per rad: weighs rotation like a 10 cm lever
    lam = damping

    def weighted_error(q: np.ndarray) -> tuple[np.ndarray, float, float]:
        pose = flange_pose(q, variant)
        err_p = target_pose[:3, 3] - pose[:3, 3]
        err_r = _rotation_error(target_pose[:3, :3], pose[:3, :3])
        return np.concatenate([err_p, err_r * rot_scale]), float(np.linalg.norm(err_p)), float(np.linalg.norm(err_r))

    err, dist_m, angle_rad = weighted_error(q)
    for _ in range(max_iters):
        if dist_m <= tol_m and angle_rad <= tol_rad:
            return q
        jac = jacobian(q, variant)
        jac[3:] *= rot_scale
        step = _dls_step(jac, err, lam)
        # Joints pressed against a limit leave the problem, so the others can still move.
        blocked = ((q <= JOINT_LOWER_RAD) & (step < 0)) | ((q >= JOINT_UPPER_RAD) & (step > 0))
        if blocked.any():
            jac[:, blocked] = 0.0
            step = _dls_step(jac, err, lam)
        q_new = np.clip(q + step, JOINT_LOWER_RAD, JOINT_UPPER_RAD)
        err_new, dist_new, angle_new = weighted_error(q_new)
        if np.linalg.norm(err_new) < np.linalg.norm(err):  # Levenberg-Marquardt damping schedule
            q, err, dist_m, angle_rad = q_new, err_new, dist_new, angle_new
            lam = max(lam * 0.5, 1e-4)
        else:
            lam = min(lam * 4.0, 10.0)
    return None


def _dls_step(jac: np.ndarray, err: np.ndarray, lam: float) -> np.ndarray:
    return jac.T @ np.linalg.solve(jac @ jac.T + lam * lam * np.eye(6), err)
