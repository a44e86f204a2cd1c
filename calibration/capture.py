"""Taking hand-eye views: moving the arm slowly to a pose, waiting until it is still, and
keeping each view with the flange pose read from joint feedback at that moment.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from calibration.charuco import BoardNotFoundError, BoardSpec, observe_board
from calibration.handeye import (
    MIN_VIEWS,
    CalibrationError,
    HandEyeResult,
    HandEyeView,
    setup_for,
    solve_hand_eye,
)
from drivers.base import Arm, Camera
from drivers.camera_model import CameraModel
from drivers.piper.kinematics import JOINT_LOWER_RAD, JOINT_UPPER_RAD, flange_pose
from gta_core.messages import ArmState, Frame

# Feedback gaps shorter than this pause a move instead of ending it; other faults end it at once.
FEEDBACK_GRACE_S = 0.5
TRANSIENT_FAULTS = ("bus_silent", "feedback_stale", "tx_failed")


class MotionError(RuntimeError):
    """The arm did not get where it was sent; it holds where it is."""


def healthy_state(arm: Arm, *, teaching: bool = False, grace_s: float = FEEDBACK_GRACE_S) -> ArmState:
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
    start = healthy_state(arm, grace_s=grace_s)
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
            healthy_state(arm, grace_s=grace_s)
            now = time.monotonic()
            progress = min(progress + min(now - last, 2.0 * period) / duration, 1.0)
            last = now
            arm.command(q0 + (q1 - q0) * (1.0 - math.cos(math.pi * progress)) / 2.0, gripper)
            time.sleep(period)
        deadline = time.monotonic() + settle_timeout_s
        while True:
            state = healthy_state(arm, grace_s=grace_s)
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
    before = healthy_state(arm, teaching=teaching, grace_s=grace_s)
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
    after = healthy_state(arm, teaching=teaching, grace_s=grace_s)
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
