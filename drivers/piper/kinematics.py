"""Forward kinematics of the Piper (modified DH), the frame the wrist camera rides on.

T_i = RotX(alpha_i) . TransX(a_i) . RotZ(theta_i + offset_i) . TransZ(d_i), as in AgileX's
`piper_fk.py`. Lengths are metres here (the vendor table is in millimetres). Two theta
offset variants exist in the vendor SDK; the "2 deg offset" one is the default.
"""

from __future__ import annotations

import math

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
