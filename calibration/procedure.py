"""One calibration run end to end, as `gta-app calibrate` drives it: the cell (simulated or
the real arm and camera), capturing the views (planned or taught), solving, and writing the
result into the setup file.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np

from calibration.capture import (
    FEEDBACK_GRACE_S,
    CaptureSession,
    ViewOutcome,
    healthy_state,
    run_planned,
)
from calibration.charuco import BoardSpec
from calibration.handeye import (
    CalibrationError,
    HandEyeResult,
    calibrated_model,
    setup_for,
)
from calibration.poses import (
    CellGeometry,
    find_start,
    plan_views,
    start_candidates,
    viewing_distances,
)
from calibration.synthetic import sim_board_mount
from drivers.base import Arm, Camera
from drivers.camera_model import (
    CameraModel,
    load_camera_model,
    load_camera_models,
    save_camera_model,
)
from drivers.piper.kinematics import MAX_JOINT_SPEED_RAD_S

if TYPE_CHECKING:
    from gta_app.config import AppConfig

SIM_FEEDBACK_GRACE_S = 3.0
SIM_CAMERA_FPS = 10.0  # views are taken still: a slow simulated camera leaves the CPU to the arm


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


def capture_taught(session: CaptureSession, request: CalibrationRequest, operator: Operator) -> None:
    operator.say(
        "Teach mode: press the arm's teach button and move it by hand; the app sends it no commands. "
        f"For each view, put the board fully in the {request.camera} camera's image from a new angle "
        "(tilt it 20 to 40 degrees about different axes), let go, and press Enter."
    )
    for i in range(1, request.views + 1):
        if not operator.ready(f"pose {i} of {request.views}: press Enter to capture (or type q to finish)"):
            break
        operator.say(describe(session.capture()))


def capture_planned(session: CaptureSession, request: CalibrationRequest, geometry: CellGeometry, operator: Operator) -> None:
    first = session.capture()
    operator.say(describe(first))
    if first.view is None:
        raise CalibrationError(
            f"automatic poses start from a view of the board where the arm is now ({first.problem}): "
            f"move the arm so the {request.camera} camera sees the whole board, then run again"
        )
    T_other_board, T_board_camera = session.board_prior()
    q_start = np.asarray(healthy_state(session.arm, grace_s=session.grace_s).q)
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
            capture_taught(session, request, operator)
        else:
            capture_planned(session, request, geometry, operator)
        result = session.solve()
        model = calibrated_model(session.model, result, datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
    finally:
        cell.stop()
    if request.target != request.source:
        request.target.write_text(request.source.read_text())
    save_camera_model(request.target, model)
    return result, model
