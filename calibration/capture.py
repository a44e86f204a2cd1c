"""Guided capture of hand-eye views: planning safe arm poses, moving there slowly, and
taking each view only once the arm is still.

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
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from calibration.camera_model import CameraModel, look_at
from calibration.charuco import BoardNotFoundError, BoardSpec, observe_board
from calibration.handeye import (
    MIN_VIEWS,
    CalibrationError,
    HandEyeResult,
    HandEyeView,
    Setup,
    setup_for,
    solve_hand_eye,
)
from drivers.base import Arm, Camera
from drivers.piper.kinematics import JOINT_LOWER_RAD, JOINT_UPPER_RAD, flange_pose, inverse_kinematics
from gta_app.messages import ArmState, Frame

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


class MotionError(RuntimeError):
    """The arm did not get where it was sent; it holds where it is."""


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


def start_candidates(spec: BoardSpec, distances_m: Sequence[float]) -> list[np.ndarray]:
    """Camera poses (board frame) to try for a first view when the board's place is known:
    frontal at each distance and in-plane turn, then tilted 25 degrees four ways."""
    frontal = []
    for distance in distances_m:
        for turn in (0.0, math.pi, math.pi / 2, -math.pi / 2):
            pose = np.eye(4)
            pose[:3, :3] = _axis_rotation(np.array([0.0, 0.0, 1.0]), turn)
            frontal.append(_about(spec.center, pose[:3, :3]) @ frontal_view(spec, distance))
    tilted = [
        _about(spec.center, _axis_rotation(axis, math.radians(25.0))) @ view
        for view in frontal
        for axis in (np.array([1.0, 0, 0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, -1.0, 0]))
    ]
    return frontal + tilted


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


# --- moving and capturing -----------------------------------------------------------------


def _check(state: ArmState | None) -> ArmState:
    if state is None:
        raise MotionError("no joint feedback from the arm")
    if state.faults:
        raise MotionError(f"the arm reports {', '.join(state.faults)}")
    return state


def move_to(
    arm: Arm,
    q_target: np.ndarray,
    *,
    max_speed_rad_s: float = 0.3,
    rate_hz: float = 100.0,
    tolerance_rad: float = 0.005,
    settle_timeout_s: float = 3.0,
) -> ArmState:
    """Stream a smooth joint-space move to `q_target` at no more than `max_speed_rad_s` per
    joint, then wait until the measured joints are there. Any fault holds the arm and raises."""
    start = _check(arm.state())
    q0 = np.asarray(start.q, dtype=np.float64)
    q1 = np.clip(np.asarray(q_target, dtype=np.float64), JOINT_LOWER_RAD, JOINT_UPPER_RAD)
    gripper = start.gripper_m
    # A cosine profile peaks at pi/2 times the mean speed.
    duration = max(float(np.abs(q1 - q0).max()) * math.pi / 2.0 / max_speed_rad_s, 0.2)
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    try:
        while True:
            s = min((time.monotonic() - t0) / duration, 1.0)
            arm.command(q0 + (q1 - q0) * (1.0 - math.cos(math.pi * s)) / 2.0, gripper)
            _check(arm.state())
            if s >= 1.0:
                break
            time.sleep(period)
        deadline = time.monotonic() + settle_timeout_s
        while True:
            state = _check(arm.state())
            if np.abs(np.asarray(state.q) - q1).max() <= tolerance_rad:
                return state
            if time.monotonic() > deadline:
                worst = int(np.argmax(np.abs(np.asarray(state.q) - q1)))
                raise MotionError(
                    f"joint {worst + 1} stopped {abs(state.q[worst] - q1[worst]):.3f} rad short of its target"
                )
            arm.command(q1, gripper)
            time.sleep(period)
    except BaseException:
        try:
            arm.hold()
        finally:
            raise


def still_frame(
    camera: Camera, arm: Arm, *, settle_s: float = 0.3, still_rad: float = 0.002, timeout_s: float = 3.0
) -> tuple[Frame, ArmState]:
    """A frame exposed after the arm has been still for `settle_s`, with the joints read around
    it; raises MotionError when the arm moved while the frame was taken (a hand still on it)."""
    before = _check(arm.state())
    time.sleep(settle_s)
    settled_ns = time.time_ns()
    latest = camera.latest()
    seq = 0 if latest is None else latest.seq
    deadline = time.monotonic() + timeout_s
    while True:
        frame = camera.wait_newer(seq, max(deadline - time.monotonic(), 0.0))
        if frame is None:
            raise MotionError(f"camera {camera.name!r} delivered no frame for {timeout_s:.1f} s")
        if frame.stamp_ns >= settled_ns:
            break
        seq = frame.seq
    after = _check(arm.state())
    moved = float(np.abs(np.asarray(after.q) - np.asarray(before.q)).max())
    if moved > still_rad:
        raise MotionError(f"the arm moved {math.degrees(moved):.2f} degrees while the view was taken: hold it still")
    return frame, after


# --- the session ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ViewOutcome:
    label: str
    view: HandEyeView | None
    problem: str | None = None


class CaptureSession:
    """Collects hand-eye views of one camera and solves for its pose.

    The caller decides where the arm is for each view (taught by hand, or `move_to` a planned
    pose); the session takes a still frame, reads the flange pose from joint feedback through
    forward kinematics, detects the board and keeps the view or records why it could not.
    """

    def __init__(
        self, arm: Arm, camera: Camera, model: CameraModel, spec: BoardSpec, *, fk_variant: str = "2deg"
    ) -> None:
        self.arm = arm
        self.camera = camera
        self.model = model
        self.spec = spec
        self.setup = setup_for(model)
        self.fk_variant = fk_variant
        self.outcomes: list[ViewOutcome] = []

    @property
    def views(self) -> list[HandEyeView]:
        return [o.view for o in self.outcomes if o.view is not None]

    def capture(self) -> ViewOutcome:
        label = f"view {len(self.outcomes) + 1}"
        try:
            frame, state = still_frame(self.camera, self.arm)
        except MotionError as exc:
            outcome = ViewOutcome(label, None, str(exc))
        else:
            try:
                observation = observe_board(frame.rgb, self.spec, self.model)
            except BoardNotFoundError as exc:
                outcome = ViewOutcome(label, None, f"board not found: {exc}")
            else:
                flange = flange_pose(np.asarray(state.q), self.fk_variant)
                outcome = ViewOutcome(label, HandEyeView(flange, observation, label))
        self.outcomes.append(outcome)
        return outcome

    def board_prior(self) -> tuple[np.ndarray, np.ndarray]:
        """(T_other_board, T_board_camera) of the first good view through the nominal extrinsics:
        where to orbit for the automatic poses."""
        if not self.views:
            raise CalibrationError("no view of the board yet")
        first = self.views[0]
        T_camera_board = first.observation.T_camera_board
        if self.setup == "eye_in_hand":
            other = first.T_base_flange @ self.model.T_parent_camera @ T_camera_board
        else:
            other = np.linalg.inv(first.T_base_flange) @ self.model.T_parent_camera @ T_camera_board
        return other, np.linalg.inv(T_camera_board)

    def solve(self) -> HandEyeResult:
        views = self.views
        if len(views) < MIN_VIEWS:
            failed = [f"{o.label}: {o.problem}" for o in self.outcomes if o.view is None]
            raise CalibrationError(
                f"only {len(views)} of {len(self.outcomes)} views saw the board (need {MIN_VIEWS})"
                + ("; " + "; ".join(failed) if failed else "")
            )
        return solve_hand_eye(self.setup, views, self.model, self.spec)


Confirm = Callable[[str], bool]


def run_planned(
    session: CaptureSession,
    plan: Sequence[np.ndarray],
    *,
    confirm: Confirm,
    report: Callable[[ViewOutcome], None],
    max_speed_rad_s: float,
) -> None:
    """Move through `plan`, asking `confirm` before each move, and capture a view at each pose."""
    for i, q in enumerate(plan, start=1):
        if not confirm(f"move to pose {i} of {len(plan)} (joints {np.round(np.degrees(q), 1).tolist()} deg)?"):
            raise CalibrationError(f"stopped before pose {i}; the arm holds where it is")
        move_to(session.arm, q, max_speed_rad_s=max_speed_rad_s)
        report(session.capture())
