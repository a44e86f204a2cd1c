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
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np

from calibration.camera_model import CameraModel, load_camera_model, load_camera_models, look_at, save_camera_model
from calibration.charuco import BoardNotFoundError, BoardSpec, observe_board
from calibration.handeye import (
    MIN_VIEWS,
    CalibrationError,
    HandEyeResult,
    HandEyeView,
    Setup,
    calibrated_model,
    setup_for,
    solve_hand_eye,
)
from calibration.synthetic import sim_board_mount
from drivers.base import Arm, Camera
from drivers.piper.kinematics import (
    JOINT_LOWER_RAD,
    JOINT_UPPER_RAD,
    MAX_JOINT_SPEED_RAD_S,
    flange_pose,
    inverse_kinematics,
)
from gta_app.messages import ArmState, Frame

if TYPE_CHECKING:
    from gta_app.config import AppConfig

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
TILTS_DEG = (25.0, 35.0, 15.0, 30.0, 20.0)
ROLL_DEG = 25.0
LIMIT_MARGIN_RAD = 0.05
TABLE_CLEARANCE_M = 0.04  # fingertips and board corners above the table, all along a move
FINGERTIP_M = np.array([0.0, 0.0, 0.14, 1.0])  # flange frame, just past the fingers
MAX_VIEW_ANGLE_DEG = 55.0  # between the line of sight and the board's normal
IMAGE_MARGIN = 0.04  # fraction of the image the board keeps clear of each edge
PATH_SAMPLES = 24
# Feedback gaps shorter than this pause a move instead of ending it; other faults end it at once.
FEEDBACK_GRACE_S = 0.5
TRANSIENT_FAULTS = ("bus_silent", "feedback_stale", "tx_failed")
SIM_FEEDBACK_GRACE_S = 3.0
SIM_CAMERA_FPS = 10.0  # views are taken still: a slow simulated camera leaves the CPU to the arm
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


# --- moving and capturing -----------------------------------------------------------------


def _healthy(arm: Arm, *, teaching: bool = False, grace_s: float = FEEDBACK_GRACE_S) -> ArmState:
    """The arm's state once it reports no fault. A feedback gap (a loaded host, a lost frame)
    is waited out for `grace_s`; any other fault raises at once. In teach mode the arm's own
    status (teach states) is not a fault: only fresh, error-free joint feedback matters."""
    deadline = time.monotonic() + grace_s
    while True:
        state = arm.state()
        faults = () if state is None else tuple(
            f for f in state.faults if not (teaching and f.startswith("arm_status:"))
        )
        if state is not None and not faults:
            return state
        lasting = [f for f in faults if not f.startswith(TRANSIENT_FAULTS)]
        if lasting:
            raise MotionError(f"the arm reports {', '.join(lasting)}")
        if time.monotonic() > deadline:
            what = "no joint feedback" if state is None else ", ".join(faults)
            raise MotionError(f"the arm reports {what} for more than {grace_s:.1f} s")
        time.sleep(0.01)


def move_to(
    arm: Arm,
    q_target: np.ndarray,
    *,
    max_speed_rad_s: float = 0.3,
    rate_hz: float = 100.0,
    tolerance_rad: float = 0.01,
    settle_timeout_s: float = 3.0,
    grace_s: float = FEEDBACK_GRACE_S,
) -> ArmState:
    """Stream a smooth joint-space move to `q_target` at no more than `max_speed_rad_s` per
    joint, then wait until the measured joints are there. The profile pauses while feedback
    is briefly missing and resumes without a jump; a lasting gap or any other fault holds the
    arm and raises MotionError."""
    start = _healthy(arm, grace_s=grace_s)
    q0 = np.asarray(start.q, dtype=np.float64)
    q1 = np.clip(np.asarray(q_target, dtype=np.float64), JOINT_LOWER_RAD, JOINT_UPPER_RAD)
    gripper = start.gripper_m
    # A cosine profile peaks at pi/2 times the mean speed.
    duration = max(float(np.abs(q1 - q0).max()) * math.pi / 2.0 / max_speed_rad_s, 0.2)
    period = 1.0 / rate_hz
    progress = 0.0
    last = time.monotonic()
    try:
        while progress < 1.0:
            _healthy(arm, grace_s=grace_s)
            now = time.monotonic()
            progress = min(progress + min(now - last, 2.0 * period) / duration, 1.0)
            last = now
            arm.command(q0 + (q1 - q0) * (1.0 - math.cos(math.pi * progress)) / 2.0, gripper)
            time.sleep(period)
        deadline = time.monotonic() + settle_timeout_s
        while True:
            state = _healthy(arm, grace_s=grace_s)
            error = np.abs(np.asarray(state.q) - q1)
            if error.max() <= tolerance_rad:
                return state
            if time.monotonic() > deadline:
                worst = int(np.argmax(error))
                raise MotionError(f"joint {worst + 1} stopped {error[worst]:.3f} rad short of its target")
            arm.command(q1, gripper)
            time.sleep(period)
    except BaseException:
        try:
            arm.hold()
        finally:
            raise


def still_frame(
    camera: Camera,
    arm: Arm,
    *,
    teaching: bool = False,
    settle_s: float = 0.3,
    still_rad: float = 0.002,
    timeout_s: float = 3.0,
    grace_s: float = FEEDBACK_GRACE_S,
) -> tuple[Frame, ArmState]:
    """A frame exposed while the arm was still, with the joints read just before and after it.

    Waits `settle_s` first (vibration, the end of a move); raises MotionError when the joints
    changed by more than `still_rad` across the exposure (a hand still on the arm).
    """
    time.sleep(settle_s)
    before = _healthy(arm, teaching=teaching, grace_s=grace_s)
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
    after = _healthy(arm, teaching=teaching, grace_s=grace_s)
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
        self,
        arm: Arm,
        camera: Camera,
        model: CameraModel,
        spec: BoardSpec,
        *,
        fk_variant: str = "2deg",
        teaching: bool = False,
        grace_s: float = FEEDBACK_GRACE_S,
    ) -> None:
        self.arm = arm
        self.teaching = teaching
        self.grace_s = grace_s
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
            frame, state = still_frame(self.camera, self.arm, teaching=self.teaching, grace_s=self.grace_s)
        except MotionError as exc:
            outcome = ViewOutcome(label, None, str(exc))
        else:
            if frame.intrinsics is not None and frame.intrinsics != self.model.intrinsics:
                if self.views:
                    raise CalibrationError(f"the {self.camera.name} camera's intrinsics changed during the session")
                # The device's factory intrinsics describe the stream better than the setup file.
                self.model = replace(self.model, intrinsics=frame.intrinsics)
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
        move_to(session.arm, q, max_speed_rad_s=max_speed_rad_s, grace_s=session.grace_s)
        report(session.capture())


# --- a calibration run, end to end ----------------------------------------------------------


class Operator(Protocol):
    """The person at the bench, as the command line presents them to a calibration run."""

    def say(self, text: str) -> None: ...

    def confirm(self, question: str) -> bool:
        """True to go ahead (always True with --yes)."""

    def ready(self, prompt: str) -> bool:
        """Wait until the arm is placed (Enter: True) or the person is done (False)."""


@dataclass(frozen=True)
class CalibrationRequest:
    camera: str
    source: Path  # the setup file the cameras are read from
    target: Path  # where the calibration is written (`source` itself, or a new copy of it)
    sim: bool
    views: int
    poses: Literal["auto", "teach"]
    max_speed_rad_s: float
    spec: BoardSpec


@dataclass
class CalibrationCell:
    arm: Arm
    camera: Camera
    model: CameraModel
    start: Callable[[], None]
    stop: Callable[[], None]
    feedback_grace_s: float = FEEDBACK_GRACE_S


def firmware_speed_percent(max_speed_rad_s: float, configured_percent: int) -> int:
    """The arm's own speed limit during automatic moves: 1.5 x the host's limit (so it does not
    distort the host's profile), never above the setup's."""
    return int(min(max(math.ceil(150.0 * max_speed_rad_s / MAX_JOINT_SPEED_RAD_S), 5), configured_percent))


def geometry_from(config: AppConfig) -> CellGeometry:
    return CellGeometry(
        table_height_m=config.scene.table_height_m if config.scene is not None else 0.0,
        joint_lower_rad=np.array(config.limits.joint_lower_rad),
        joint_upper_rad=np.array(config.limits.joint_upper_rad),
        fk_variant=config.arm.fk_variant,
    )


def sim_calibration_cell(request: CalibrationRequest, config: AppConfig, geometry: CellGeometry) -> CalibrationCell:
    """The simulated cell with the board where `sim_board_mount` puts it, the table cleared,
    and the arm starting where the camera sees the board (as a person would have placed it)."""
    from drivers.sim_cell import SimCell

    models = load_camera_models(request.source)
    model = models[request.camera]
    mount = sim_board_mount(model.parent, request.spec, geometry.table_height_m)
    candidates = start_candidates(request.spec, viewing_distances(model, request.spec))
    q0, _ = find_start(setup_for(model), model, request.spec, mount.T_parent_board, candidates, np.zeros(6), geometry)
    cell = SimCell(
        models,
        (),
        table_height_m=geometry.table_height_m,
        q0=q0,
        speed_percent=firmware_speed_percent(request.max_speed_rad_s, config.arm.speed_percent),
        fk_variant=geometry.fk_variant,
        fps={name: SIM_CAMERA_FPS for name in models},
    )
    cell.scene.add_overlay(mount, layer="table" if mount.parent == "base" else "top")

    def start() -> None:
        cell.start()
        for name, camera in cell.sim_cameras.items():
            if name != request.camera:
                camera.stop()  # only the camera being calibrated needs frames

    # A simulated arm's feedback gaps are host load, not a failing bus: wait them out longer.
    return CalibrationCell(cell.arm, cell.cameras[request.camera], model, start, cell.stop, feedback_grace_s=SIM_FEEDBACK_GRACE_S)


def hardware_calibration_cell(request: CalibrationRequest, config: AppConfig) -> CalibrationCell:
    """The Piper on the setup's CAN bus (commanded for automatic poses, only listened to when
    taught by hand) and the RealSense camera being calibrated."""
    from drivers.piper.arm import PiperArm
    from drivers.realsense import realsense_camera

    if config.arm.driver != "piper":
        raise CalibrationError(f"[arm] driver is {config.arm.driver!r}: without --sim the setup must use driver = \"piper\"")
    settings = config.cameras[request.camera]
    if settings.driver != "realsense" or not settings.serial:
        raise CalibrationError(f"[cameras.{request.camera}] needs driver = \"realsense\" and its serial to calibrate on hardware")
    arm_settings = config.arm
    arm = PiperArm(
        interface=arm_settings.interface,
        channel=arm_settings.channel,
        speed_percent=firmware_speed_percent(request.max_speed_rad_s, arm_settings.speed_percent),
        gripper_effort_nm=arm_settings.gripper_effort_nm,
    )
    camera = realsense_camera(
        request.camera, settings.serial, width=settings.width, height=settings.height, fps=settings.fps,
        stale_after_s=config.watchdog.frame_s,
    )
    bring_up = arm.listen if request.poses == "teach" else arm.connect

    def start() -> None:
        bring_up(timeout=arm_settings.connect_timeout_s)
        try:
            camera.start()
        except BaseException:
            arm.close()
            raise

    def stop() -> None:
        camera.stop()
        arm.close()

    return CalibrationCell(arm, camera, load_camera_model(request.source, request.camera), start, stop)


def describe(outcome: ViewOutcome) -> str:
    if outcome.view is None:
        return f"{outcome.label}: {outcome.problem}"
    seen = outcome.view.observation
    return f"{outcome.label}: board seen, {seen.corner_count} corners, reprojection {seen.reprojection_rms_px:.2f} px"


def _capture_taught(session: CaptureSession, request: CalibrationRequest, operator: Operator) -> None:
    operator.say(
        "Teach mode: press the arm's teach button and move it by hand; the app sends it no commands. "
        f"For each view, put the board fully in the {request.camera} camera's image from a new angle "
        "(tilt it 20 to 40 degrees about different axes), let go, and press Enter."
    )
    for i in range(1, request.views + 1):
        if not operator.ready(f"pose {i} of {request.views}: press Enter to capture (or type q to finish)"):
            break
        operator.say(describe(session.capture()))


def _capture_planned(session: CaptureSession, request: CalibrationRequest, geometry: CellGeometry, operator: Operator) -> None:
    first = session.capture()
    operator.say(describe(first))
    if first.view is None:
        raise CalibrationError(
            f"automatic poses start from a view of the board where the arm is now ({first.problem}): "
            f"move the arm so the {request.camera} camera sees the whole board, then run again"
        )
    T_other_board, T_board_camera = session.board_prior()
    q_start = np.asarray(_healthy(session.arm, grace_s=session.grace_s).q)
    plan = plan_views(session.setup, session.model, request.spec, T_other_board, T_board_camera, q_start, request.views - 1, geometry)
    run_planned(
        session, plan, confirm=operator.confirm, report=lambda o: operator.say(describe(o)), max_speed_rad_s=request.max_speed_rad_s
    )


def run_calibration(request: CalibrationRequest, config: AppConfig, operator: Operator) -> tuple[HandEyeResult, CameraModel]:
    """Capture the views, solve, and write the camera's calibration to `request.target`."""
    geometry = geometry_from(config)
    cell = sim_calibration_cell(request, config, geometry) if request.sim else hardware_calibration_cell(request, config)
    operator.say(f"board: {request.spec.describe()}")
    cell.start()
    try:
        session = CaptureSession(
            cell.arm,
            cell.camera,
            cell.model,
            request.spec,
            fk_variant=geometry.fk_variant,
            teaching=request.poses == "teach",
            grace_s=cell.feedback_grace_s,
        )
        if request.poses == "teach":
            _capture_taught(session, request, operator)
        else:
            _capture_planned(session, request, geometry, operator)
        result = session.solve()
        model = calibrated_model(session.model, result, datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
    finally:
        cell.stop()
    if request.target != request.source:
        request.target.write_text(request.source.read_text())
    save_camera_model(request.target, model)
    return result, model
