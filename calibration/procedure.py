"""One calibration run, as `gta-app calibrate` drives it on a cell it has built and started:
capturing the views (planned or taught) with the arm and the camera, solving, and writing
the result into the setup file. The simulated cell's start pose is chosen here too, where a
person would have placed the arm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Literal, Protocol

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
from calibration.synthetic import MountedBoard, sim_board_mount
from drivers.base import Arm, Camera
from drivers.camera_model import CameraModel, save_camera_model
from drivers.piper.kinematics import MAX_JOINT_SPEED_RAD_S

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


def firmware_speed_percent(max_speed_rad_s: float, configured_percent: int) -> int:
    """The arm's own speed limit during automatic moves: 1.5 x the host's limit (so it does not
    distort the host's profile), never above the setup's."""
    return int(min(max(math.ceil(150.0 * max_speed_rad_s / MAX_JOINT_SPEED_RAD_S), 5), configured_percent))


def sim_start(model: CameraModel, spec: BoardSpec, geometry: CellGeometry) -> tuple[np.ndarray, MountedBoard]:
    """Where the simulated cell puts the board (`sim_board_mount`) and the joints the arm starts
    at, where the camera sees the board (as a person would have placed it)."""
    mount = sim_board_mount(model.parent, spec, geometry.table_height_m)
    candidates = start_candidates(spec, viewing_distances(model, spec))
    q0, _ = find_start(setup_for(model), model, spec, mount.T_parent_board, candidates, np.zeros(6), geometry)
    return q0, mount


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


def calibrate(request: CalibrationRequest, arm: Arm, camera: Camera, model: CameraModel, geometry: CellGeometry,
              operator: Operator, *, grace_s: float = FEEDBACK_GRACE_S) -> tuple[HandEyeResult, CameraModel]:
    """Capture the views with the started arm and camera and solve: the camera's new model."""
    session = CaptureSession(
        arm, camera, model, request.spec, fk_variant=geometry.fk_variant, teaching=request.poses == "teach", grace_s=grace_s,
    )
    if request.poses == "teach":
        capture_taught(session, request, operator)
    else:
        capture_planned(session, request, geometry, operator)
    result = session.solve()
    return result, calibrated_model(session.model, result, datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))


def write_calibration(request: CalibrationRequest, model: CameraModel) -> None:
    """The model into `request.target` (first a copy of the source setup, when it is another file)."""
    if request.target != request.source:
        request.target.write_text(request.source.read_text())
    save_camera_model(request.target, model)
