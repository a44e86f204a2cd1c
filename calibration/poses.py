"""Safe arm poses for hand-eye views, planned around a reference view of the board.

Automatic poses orbit the camera about the board's centre (eye-in-hand) or turn the board
about its own centre in front of the camera (eye-to-hand), starting from a reference view
of the board: tilts of 15 to 35 degrees toward directions spread by the golden angle plus
alternating rolls about the line of sight, so the rotations between views turn about every
axis. A pose is kept only when inverse kinematics reaches it inside the joint limits (with a
margin), the camera would see the whole board at a readable angle, and the flange, the
fingertips (and a flange-mounted board) stay clear of the table all along the joint-space
path from the previous pose. The planner uses the camera's current (nominal) extrinsics; the
result of the calibration does not depend on them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from calibration.charuco import BoardSpec
from calibration.handeye import CalibrationError, Setup
from drivers.camera_model import CameraModel, look_at
from drivers.piper.kinematics import (
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    flange_pose,
    inverse_kinematics,
)

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
TILTS_DEG = (25.0, 35.0, 15.0, 30.0, 20.0)
ROLL_DEG = 25.0
LIMIT_MARGIN_RAD = 0.05
TABLE_CLEARANCE_M = 0.04  # fingertips and board corners above the table, all along a move
FINGERTIP_M = np.array([0.0, 0.0, 0.14, 1.0])  # flange frame, just past the fingers
MAX_VIEW_ANGLE_DEG = 55.0  # between the line of sight and the board's normal
IMAGE_MARGIN = 0.04  # fraction of the image the board keeps clear of each edge
PATH_SAMPLES = 24
IK_MAX_ITERS = 50  # a reachable view converges in far fewer; an unreachable one costs no more
# Inverse kinematics is local: when the previous pose does not lead to a view, these arm
# configurations (elbow up, wrist turned either way) are tried as starting points.
IK_SEEDS = (
    np.array([0.0, 1.6, -1.2, 0.0, 0.9, 0.0]),
    np.array([0.0, 1.2, -1.5, 0.0, -0.6, 0.0]),
    np.array([0.4, 1.4, -1.0, -0.8, 0.6, 0.8]),
    np.array([-0.4, 1.4, -1.0, 0.8, 0.6, -0.8]),
    np.array([0.0, 1.9, -0.7, 1.2, -0.8, 1.2]),
    np.array([0.0, 1.9, -0.7, -1.2, -0.8, -1.2]),
)


@dataclass(frozen=True)
class CellGeometry:
    """What the planner must keep clear of and within."""

    table_height_m: float = 0.0
    joint_lower_rad: np.ndarray = field(default_factory=lambda: JOINT_LOWER_RAD.copy())
    joint_upper_rad: np.ndarray = field(default_factory=lambda: JOINT_UPPER_RAD.copy())
    fk_variant: str = "2deg"


def _about(center: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """4x4 rotation by `rotation` about the point `center`."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = center - rotation @ center
    return pose


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def aimed_view(spec: BoardSpec, T_board_camera: np.ndarray) -> np.ndarray:
    """The camera pose (board frame) at the same place, turned to look at the board's centre,
    keeping its image-up direction as close as possible."""
    up = -np.asarray(T_board_camera)[:3, 1]
    return look_at(T_board_camera[:3, 3], spec.center, up)


def frontal_view(spec: BoardSpec, distance_m: float) -> np.ndarray:
    """A camera pose (board frame) squarely in front of the printed face at `distance_m`,
    image axes along the board's."""
    pose = np.eye(4)
    pose[:3, 3] = spec.center - np.array([0.0, 0.0, distance_m])
    return pose


def viewing_distances(model: CameraModel, spec: BoardSpec) -> tuple[float, ...]:
    """Distances (m) at which the board spans about half, 0.45 and 0.55 of the image width."""
    width_m = spec.size_m[0]
    fov_width_per_m = model.intrinsics.width / model.intrinsics.fx
    return tuple(width_m / (share * fov_width_per_m) for share in (0.5, 0.45, 0.55))


def start_candidates(spec: BoardSpec, distances_m: Sequence[float]) -> list[np.ndarray]:
    """Camera poses (board frame) to try for a first view when the board's place is known:
    frontal at each distance and in-plane turn, each followed by itself tilted 25 degrees four ways."""
    candidates = []
    for distance in distances_m:
        for turn in (0.0, math.pi, math.pi / 2, -math.pi / 2):
            frontal = _about(spec.center, _axis_rotation(np.array([0.0, 0.0, 1.0]), turn)) @ frontal_view(spec, distance)
            candidates.append(frontal)
            for axis in ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0)):
                candidates.append(_about(spec.center, _axis_rotation(np.array(axis), math.radians(25.0))) @ frontal)
    return candidates


def orbit_views(spec: BoardSpec, reference: np.ndarray, count: int) -> list[np.ndarray]:
    """`count` camera poses (board frame) orbiting the board's centre from `reference`."""
    reference = aimed_view(spec, reference)
    sight = reference[:3, 2]
    x_axis, y_axis = reference[:3, 0], reference[:3, 1]
    views = []
    for k in range(count):
        azimuth = k * GOLDEN_ANGLE
        tilt = math.radians(TILTS_DEG[k % len(TILTS_DEG)])
        roll = math.radians(ROLL_DEG) * (1 if k % 2 == 0 else -1) * (0.6 + 0.4 * ((k // 2) % 2))
        axis = math.cos(azimuth) * x_axis + math.sin(azimuth) * y_axis
        orbit = _about(spec.center, _axis_rotation(axis, tilt) @ _axis_rotation(sight, roll))
        views.append(orbit @ reference)
    return views


def flange_target(
    setup: Setup, model: CameraModel, T_other_board: np.ndarray, T_board_camera: np.ndarray
) -> np.ndarray:
    """The flange pose that puts camera and board at `T_board_camera` relative to each other.

    eye-in-hand: T_other_board = T_base_board, the camera moves; eye-to-hand: T_other_board =
    T_flange_board, the board moves in front of the fixed camera.
    """
    if setup == "eye_in_hand":
        return T_other_board @ T_board_camera @ np.linalg.inv(model.T_parent_camera)
    return model.T_parent_camera @ np.linalg.inv(T_board_camera) @ np.linalg.inv(T_other_board)


def view_is_readable(model: CameraModel, spec: BoardSpec, T_board_camera: np.ndarray) -> bool:
    """The whole board in the image with a margin, printed face towards the camera, not too oblique."""
    T_camera_board = np.linalg.inv(T_board_camera)
    camera_in_board = T_board_camera[:3, 3]
    to_camera = camera_in_board - spec.center
    # The printed face looks along -z of the board frame.
    if math.degrees(math.acos(np.clip(-to_camera[2] / np.linalg.norm(to_camera), -1, 1))) > MAX_VIEW_ANGLE_DEG:
        return False
    width, height = spec.size_m
    outline = np.array([[0, 0, 0], [width, 0, 0], [width, height, 0], [0, height, 0]], dtype=np.float64)
    points = outline @ T_camera_board[:3, :3].T + T_camera_board[:3, 3]
    if (points[:, 2] <= 0.05).any():
        return False
    pixels = model.project_camera(points)
    k = model.intrinsics
    mx, my = IMAGE_MARGIN * k.width, IMAGE_MARGIN * k.height
    return bool(((pixels[:, 0] > mx) & (pixels[:, 0] < k.width - mx) & (pixels[:, 1] > my) & (pixels[:, 1] < k.height - my)).all())


def _clear_of_table(
    setup: Setup, q: np.ndarray, spec: BoardSpec, T_other_board: np.ndarray, geometry: CellGeometry
) -> bool:
    flange = flange_pose(q, geometry.fk_variant)
    floor = geometry.table_height_m + TABLE_CLEARANCE_M
    points = [flange[:3, 3], (flange @ FINGERTIP_M)[:3]]
    if setup == "eye_to_hand":
        width, height = spec.size_m
        corners = np.array([[0, 0, 0, 1], [width, 0, 0, 1], [width, height, 0, 1], [0, height, 0, 1]], dtype=np.float64)
        points += list((flange @ T_other_board @ corners.T).T[:, :3])
    return min(float(p[2]) for p in points) > floor


def path_is_clear(
    setup: Setup, q_from: np.ndarray, q_to: np.ndarray, spec: BoardSpec, T_other_board: np.ndarray, geometry: CellGeometry
) -> bool:
    """Every sampled point of the straight joint-space move stays clear of the table."""
    return all(
        _clear_of_table(setup, q_from + s * (q_to - q_from), spec, T_other_board, geometry)
        for s in np.linspace(0.0, 1.0, PATH_SAMPLES)
    )


def reach(
    setup: Setup,
    model: CameraModel,
    spec: BoardSpec,
    T_other_board: np.ndarray,
    T_board_camera: np.ndarray,
    q_from: np.ndarray,
    geometry: CellGeometry,
) -> np.ndarray | None:
    """Joint angles for one view, or None when it is unreadable, unreachable or unsafe."""
    if not view_is_readable(model, spec, T_board_camera):
        return None
    target = flange_target(setup, model, T_other_board, T_board_camera)
    for seed in (q_from, *IK_SEEDS):
        q = inverse_kinematics(target, seed, max_iters=IK_MAX_ITERS, variant=geometry.fk_variant)
        if q is None:
            continue
        inside = (q >= geometry.joint_lower_rad + LIMIT_MARGIN_RAD) & (q <= geometry.joint_upper_rad - LIMIT_MARGIN_RAD)
        if inside.all() and path_is_clear(setup, q_from, q, spec, T_other_board, geometry):
            return q
    return None


def find_start(
    setup: Setup,
    model: CameraModel,
    spec: BoardSpec,
    T_other_board: np.ndarray,
    candidates: Sequence[np.ndarray],
    q_from: np.ndarray,
    geometry: CellGeometry,
) -> tuple[np.ndarray, np.ndarray]:
    """(joints, T_board_camera) of the first candidate view that is readable, reachable and safe."""
    for candidate in candidates:
        q = reach(setup, model, spec, T_other_board, candidate, q_from, geometry)
        if q is not None:
            return q, candidate
    raise CalibrationError("no candidate start view of the board is reachable: move the board nearer the arm")


def plan_views(
    setup: Setup,
    model: CameraModel,
    spec: BoardSpec,
    T_other_board: np.ndarray,
    T_board_camera_reference: np.ndarray,
    q_start: np.ndarray,
    count: int,
    geometry: CellGeometry,
) -> list[np.ndarray]:
    """Joint targets for `count` views orbiting the reference view, each reachable from the
    previous one; raises CalibrationError when fewer can be planned."""
    candidates = orbit_views(spec, T_board_camera_reference, 6 * count)
    plan: list[np.ndarray] = []
    q = np.asarray(q_start, dtype=np.float64)
    for candidate in candidates:
        reached = reach(setup, model, spec, T_other_board, candidate, q, geometry)
        if reached is not None:
            plan.append(reached)
            q = reached
            if len(plan) == count:
                return plan
    raise CalibrationError(
        f"could plan only {len(plan)} of {count} safe views around the reference view: move the arm so the "
        "board is nearer the middle of the image and the wrist is away from its limits, or use --poses teach"
    )
