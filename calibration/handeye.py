"""Hand-eye calibration: where a camera is, from views of a board and the arm's flange poses.

Two setups, one equation. With the flange pose A_i (forward kinematics) and the board pose
B_i = T_camera_board seen in view i:

- eye-to-hand (the primary camera, rigid in the base; the board rigid on the flange):
  unknown X = T_base_camera and Y = T_flange_board, with Y = A_i^-1 X B_i for every view;
- eye-in-hand (the wrist camera, rigid on the flange; the board fixed on the table):
  unknown X = T_flange_camera and Y = T_base_board, with Y = A_i X B_i for every view.

Writing M_i = A_i^-1 (eye-to-hand) or A_i (eye-in-hand), both read Y = M_i X B_i, which is
the AX = XB problem `cv2.calibrateHandEye` solves. We start from Park and Martin's method
(least squares on the rotation group over all motion pairs; among OpenCV's closed forms it
is the one the literature finds most robust to noise) and then refine X and Y together so
that every view's estimate of the board, Y_i = M_i X B_i, agrees best with Y: the quantity
the residuals below report, with a robust loss. This removes the closed form's split of
rotation from translation. Minimising the corners' reprojection error instead is the right
estimate only while the arm's pose feedback is far more precise than the image: with joint
errors of 0.02 degrees it was worse than Park alone in our simulations (bench/README.md).

The reported residuals are how consistently the views agree on the board: the RMS distance
of the board centre and the RMS angle of the board orientation, over views, between Y_i =
M_i X B_i and the solved Y. Metres and millimetres are both used below: the solver works in
metres, residuals are reported in millimetres as the setup file stores them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from scipy.optimize import least_squares

from calibration.charuco import BoardObservation, BoardSpec
from drivers.camera_model import CameraModel

Setup = Literal["eye_to_hand", "eye_in_hand"]
MIN_VIEWS = 5
MIN_ROTATION_DEG = 10.0  # the largest rotation between two views must reach this
MIN_AXIS_SPREAD_DEG = 15.0  # rotation axes must differ by about this much
ROTATION_LEVER_M = 0.1  # weighs a radian of board rotation like 10 cm of board displacement
ROTATE_HINT = "rotate the flange about at least two different axes (by 20 to 40 degrees) between views"


class CalibrationError(ValueError):
    """The views cannot determine the camera pose; the message says what to change."""


@dataclass(frozen=True, eq=False)
class HandEyeView:
    """One captured view: where the flange was (from joint feedback and FK) and what the camera saw."""

    T_base_flange: np.ndarray
    observation: BoardObservation
    label: str


@dataclass(frozen=True)
class ViewResidual:
    label: str
    board_mm: float  # board-centre distance between this view's board pose and the solved one
    board_deg: float
    reprojection_px: float


@dataclass(frozen=True, eq=False)
class HandEyeResult:
    setup: Setup
    T_parent_camera: np.ndarray  # T_base_camera (eye-to-hand) or T_flange_camera (eye-in-hand)
    T_other_board: np.ndarray  # T_flange_board (eye-to-hand) or T_base_board (eye-in-hand)
    residual_mm: float
    residual_deg: float
    reprojection_rms_px: float
    views: tuple[ViewResidual, ...]

    @property
    def board_parent(self) -> str:
        return "flange" if self.setup == "eye_to_hand" else "base"


def setup_for(model: CameraModel) -> Setup:
    """A base camera is calibrated eye-to-hand, a flange camera eye-in-hand."""
    return "eye_to_hand" if model.parent == "base" else "eye_in_hand"


def _motions(setup: Setup, flange_poses: Sequence[np.ndarray]) -> list[np.ndarray]:
    """M_i of the module docstring: the poses whose relative motions the camera must explain."""
    return [np.linalg.inv(a) if setup == "eye_to_hand" else np.asarray(a, dtype=np.float64) for a in flange_poses]


def rotation_angle_deg(rotation: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)))


def check_motion(setup: Setup, flange_poses: Sequence[np.ndarray]) -> None:
    """Raise CalibrationError unless the views' rotations determine the camera pose.

    AX = XB is solvable only when the relative rotations between views turn about at least
    two different axes: pure translation leaves the rotation free and rotation about one
    axis (planar motion) leaves a translation along that axis free. The test collects the
    rotation vector of every pair of views and measures the spread of their axes as the
    angle 2 atan(sqrt(l2 / l1)) from the angle-weighted axis scatter's two largest
    eigenvalues (for two equally weighted axes it is exactly the angle between them).
    """
    if len(flange_poses) < 2:
        raise CalibrationError(f"need at least {MIN_VIEWS} views, got {len(flange_poses)}")
    motions = _motions(setup, flange_poses)
    scatter = np.zeros((3, 3))
    largest = 0.0
    for i in range(len(motions)):
        for j in range(i + 1, len(motions)):
            relative = np.linalg.inv(motions[i]) @ motions[j]
            rvec = cv2.Rodrigues(relative[:3, :3])[0].reshape(3)
            angle = float(np.linalg.norm(rvec))
            largest = max(largest, math.degrees(angle))
            if angle > math.radians(2.0):
                axis = rvec / angle
                scatter += angle * np.outer(axis, axis)
    if largest < MIN_ROTATION_DEG:
        raise CalibrationError(
            f"the flange hardly rotates between views (at most {largest:.1f} degrees; a pure translation "
            f"leaves the camera's rotation undetermined): {ROTATE_HINT}"
        )
    eigenvalues = np.sort(np.linalg.eigvalsh(scatter))[::-1]
    spread = math.degrees(2.0 * math.atan(math.sqrt(max(eigenvalues[1], 0.0) / eigenvalues[0])))
    if spread < MIN_AXIS_SPREAD_DEG:
        raise CalibrationError(
            f"every rotation between views is about nearly the same axis (axes within {spread:.1f} degrees, "
            f"planar motion leaves the camera's position along that axis undetermined): {ROTATE_HINT}"
        )


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    pose[:3, 3] = tvec
    return pose


def _mean_pose(poses: Sequence[np.ndarray]) -> np.ndarray:
    """Average of nearby poses: chordal mean rotation (SVD projection) and mean translation."""
    u, _, vt = np.linalg.svd(sum(p[:3, :3] for p in poses))
    rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = np.mean([p[:3, 3] for p in poses], axis=0)
    return pose


def park_closed_form(setup: Setup, views: Sequence[HandEyeView]) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y) from OpenCV's Park and Martin closed form, Y the mean of the views' board poses:
    the starting point of `solve_hand_eye`, and the baseline it is measured against."""
    motions = _motions(setup, [v.T_base_flange for v in views])
    boards = [v.observation.T_camera_board for v in views]
    rotation, translation = cv2.calibrateHandEye(
        [m[:3, :3] for m in motions],
        [m[:3, 3] for m in motions],
        [b[:3, :3] for b in boards],
        [b[:3, 3] for b in boards],
        method=cv2.CALIB_HAND_EYE_PARK,
    )
    x = np.eye(4)
    x[:3, :3] = rotation
    x[:3, 3] = translation.reshape(3)
    y = _mean_pose([m @ x @ b for m, b in zip(motions, boards, strict=True)])
    return x, y


def _refine(
    x0: np.ndarray, y0: np.ndarray, motions: list[np.ndarray], boards: list[np.ndarray], spec: BoardSpec
) -> tuple[np.ndarray, np.ndarray]:
    """X and Y under which the views agree best on the board: least squares over every view of
    the board centre's offset (m) and its rotation (rad, times a 0.1 m lever) between
    Y_i = M_i X B_i and Y, with a soft-L1 loss past 1 mm so one spoiled view cannot drag it.

    Both are parametrised as small corrections, X = X0 exp(dx) and Y = Y0 exp(dy), so the
    rotation parameters stay far from the Rodrigues singularity.
    """
    centre = np.append(spec.center, 1.0)

    def poses(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x0 @ _pose(params[0:3], params[3:6]), y0 @ _pose(params[6:9], params[9:12])

    def residuals(params: np.ndarray) -> np.ndarray:
        x, y = poses(params)
        y_inv = np.linalg.inv(y)
        out = []
        for m, b in zip(motions, boards, strict=True):
            disagreement = y_inv @ m @ x @ b
            out.append((disagreement @ centre - centre)[:3])
            out.append(ROTATION_LEVER_M * cv2.Rodrigues(disagreement[:3, :3])[0].reshape(3))
        return np.concatenate(out)

    solution = least_squares(residuals, np.zeros(12), method="trf", loss="soft_l1", f_scale=0.001, x_scale="jac")
    return poses(solution.x)


def solve_hand_eye(
    setup: Setup, views: Sequence[HandEyeView], model: CameraModel, spec: BoardSpec
) -> HandEyeResult:
    """The camera's pose in its parent frame from views of the board; see the module docstring."""
    if len(views) < MIN_VIEWS:
        raise CalibrationError(
            f"need at least {MIN_VIEWS} views with the board detected, got {len(views)}"
            + (f" ({', '.join(v.label for v in views)})" if views else "")
        )
    check_motion(setup, [v.T_base_flange for v in views])
    motions = _motions(setup, [v.T_base_flange for v in views])
    boards = [v.observation.T_camera_board for v in views]
    x0, y0 = park_closed_form(setup, views)
    x, y = _refine(x0, y0, motions, boards, spec)
    return _assess(setup, x, y, motions, views, spec, model)


def _assess(
    setup: Setup,
    x: np.ndarray,
    y: np.ndarray,
    motions: list[np.ndarray],
    views: Sequence[HandEyeView],
    spec: BoardSpec,
    model: CameraModel,
) -> HandEyeResult:
    centre = np.append(spec.center, 1.0)
    y_inv = np.linalg.inv(y)
    x_inv = np.linalg.inv(x)
    per_view = []
    for m, view in zip(motions, views, strict=True):
        y_i = m @ x @ view.observation.T_camera_board
        distance_mm = 1000.0 * float(np.linalg.norm((y_i @ centre - y @ centre)[:3]))
        angle_deg = rotation_angle_deg((y_inv @ y_i)[:3, :3])
        camera_board = x_inv @ np.linalg.inv(m) @ y
        pixels, _ = cv2.projectPoints(
            spec.corners[view.observation.corner_ids],
            cv2.Rodrigues(camera_board[:3, :3])[0],
            camera_board[:3, 3],
            model.camera_matrix,
            model.dist_coeffs,
        )
        error = pixels.reshape(-1, 2) - view.observation.image_points
        per_view.append(ViewResidual(view.label, distance_mm, angle_deg, float(np.sqrt(np.mean(np.sum(error**2, axis=1))))))
    counts = np.array([v.observation.corner_count for v in views], dtype=np.float64)
    return HandEyeResult(
        setup=setup,
        T_parent_camera=x,
        T_other_board=y,
        residual_mm=float(np.sqrt(np.mean([r.board_mm**2 for r in per_view]))),
        residual_deg=float(np.sqrt(np.mean([r.board_deg**2 for r in per_view]))),
        reprojection_rms_px=float(np.sqrt(np.sum(counts * np.array([r.reprojection_px**2 for r in per_view])) / counts.sum())),
        views=tuple(per_view),
    )


def calibrated_model(model: CameraModel, result: HandEyeResult, date: str) -> CameraModel:
    """The camera model at its calibrated pose, with the date and residuals it was found with."""
    expected = setup_for(model)
    if result.setup != expected:
        raise CalibrationError(f"camera {model.name!r} (parent {model.parent!r}) needs an {expected} result, got {result.setup}")
    return model.with_pose(
        result.T_parent_camera,
        calibrated=date,
        residual_mm=round(result.residual_mm, 3),
        residual_deg=round(result.residual_deg, 4),
    )
