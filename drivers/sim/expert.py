"""A scripted expert that plays the leader arm in the simulated cell.

It does what an operator holding a Piper leader arm does, and puts on the bus what that
leader arm would: the follower's control cycle at 200 Hz, 0x151 (CAN, joint mode, speed %),
0x155-0x157 (joint targets) and 0x159 (gripper), encoded by the same codec. The simulated
follower firmware executes those frames; nothing else in the cell is driven, so what gets
recorded is exactly what a teleoperated demonstration on the bench would record.

A pick has four phases: move above the object while opening the gripper, descend
straight onto it, close the gripper (gently across the object's width), lift straight up. Joint targets come from the
kinematics' IK along the Cartesian path, fingers closing across the radial direction and
the gripper leaning 30 degrees away from the base (the Piper's wrist cannot point straight
down close to the table), turned onto a block's faces when it stands at a yaw. Between demonstrations the leader stays where it last was.

On the bench the follower is enabled before teleoperation starts; the simulated firmware
starts unpowered and has no leader/follower linkage, so `start()` sends the enable (0x471) a
follower needs, twice as the vendor advises, before streaming. The app never sends it.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from drivers.piper import codec
from drivers.piper.bus_node import BusNode
from drivers.piper.kinematics import GRIPPER_MAX_M, inverse_kinematics
from drivers.sim.geometry import FINGER_CENTER_Z_M
from drivers.sim.scene import ArmStateSource, SceneObject, SimScene

RATE_HZ = 200.0
TILT_RAD = math.radians(30.0)
REACH_SEED = np.array([0.0, 1.77, -0.84, 0.0, 0.78, 0.0])  # a forward, fingers-down posture
ABOVE_M = 0.10  # pre-grasp height over the grasp point
LIFT_M = 0.15
APPROACH_SPEED_RAD_S = 1.2  # sets the approach duration from the largest joint move
MIN_APPROACH_S = 1.0
DESCEND_S = 0.8
SETTLE_S = 0.2
# Closing: quickly to just wider than the object, gently across its width (as an operator
# feels for contact, and so the fingers' approach is seen at any camera rate), then shut.
CLOSE_NEAR_S, CLOSE_CONTACT_S, CLOSE_SHUT_S = 0.2, 0.5, 0.2
CONTACT_BAND_M = 0.01
LIFT_S = 0.8
RELEASE_S = 0.4  # placing: the fingers open over this long, the object resting on the table
PLACE_CLEARANCE_M = 0.003  # placing: how far above the table the object is let go
PATH_STEPS = 10  # IK points along each straight segment


@dataclass(frozen=True)
class _Segment:
    """Joint targets from `start_s` to `start_s + duration_s`, eased at both ends."""

    start_s: float
    duration_s: float
    q: np.ndarray  # (n, 6) waypoints, evenly spaced along the segment
    gripper: tuple[float, float]

    def at(self, t: float) -> tuple[np.ndarray, float]:
        s = min(max((t - self.start_s) / self.duration_s, 0.0), 1.0)
        s = s * s * (3.0 - 2.0 * s)  # smoothstep: no velocity jump at either end
        x = s * (len(self.q) - 1)
        i = min(int(x), len(self.q) - 2)
        q = self.q[i] + (x - i) * (self.q[i + 1] - self.q[i])
        g0, g1 = self.gripper
        return q, g0 + s * (g1 - g0)

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


def grasp_point(obj: SceneObject, table_height_m: float) -> np.ndarray:
    """Where the expert closes the fingers on `obj` standing where the setup puts it: over
    its centre, half its height up (at least 2.5 cm, the fingers' reach over the table)."""
    x, y = obj.position_m
    return np.array([x, y, table_height_m + max(obj.height_m / 2.0, 0.025)])


def grasp_yaw(obj: SceneObject) -> float:
    """Heading of the gripper for `obj`: away from the base, turned (by at most 45 degrees)
    so that on a block the fingers close onto two opposite faces."""
    x, y = obj.position_m
    radial = math.atan2(y, x)
    if obj.shape == "cup":
        return radial
    quarter = math.pi / 2
    turn = (obj.yaw_rad - radial + quarter / 2) % quarter - quarter / 2
    return radial + turn


def grasp_pose(x: float, y: float, tcp_z: float, yaw: float | None = None) -> np.ndarray:
    """Flange pose putting the grasp centre at (x, y, tcp_z), fingers closing across the
    heading `yaw` (default: the line from the base), approach leaning TILT_RAD along it."""
    yaw = math.atan2(y, x) if yaw is None else yaw
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    tilted = np.column_stack(
        [(-math.cos(TILT_RAD), 0.0, -math.sin(TILT_RAD)), (0.0, 1.0, 0.0), (math.sin(TILT_RAD), 0.0, -math.cos(TILT_RAD))]
    )
    pose = np.eye(4)
    pose[:3, :3] = rz @ tilted
    pose[:3, 3] = np.array([x, y, tcp_z]) - FINGER_CENTER_Z_M * pose[:3, 2]
    return pose


@dataclass(frozen=True)
class PickPlan:
    """The joint targets and gripper openings of one pick, as a function of time."""

    segments: tuple[_Segment, ...]

    @property
    def duration_s(self) -> float:
        return self.segments[-1].end_s

    def at(self, t: float) -> tuple[np.ndarray, float]:
        """Joints (rad) and gripper opening (m) `t` seconds into the pick."""
        active = next((seg for seg in self.segments if t < seg.end_s), self.segments[-1])
        return active.at(t)


def plan_pick(obj: SceneObject, table_height_m: float, q_now: np.ndarray, fk_variant: str = "2deg", *,
              place_at: tuple[float, float] | None = None,
              approach_speed_rad_s: float = APPROACH_SPEED_RAD_S) -> PickPlan:
    """A pick of `obj` from the joints `q_now` and, given `place_at` (x, y on the table), its
    place there: carried over the spot, lowered onto the table, let go, the gripper raised.
    The moves between places take the largest joint's travel at `approach_speed_rad_s` on
    average (1.5 times that at their peak). ValueError names an object or a spot out of reach."""
    x, y, grasp_z = (float(c) for c in grasp_point(obj, table_height_m))
    seed = REACH_SEED.copy()
    seed[0] = math.atan2(y, x)
    yaw = grasp_yaw(obj)

    def ik(at: tuple[float, float], heading: float, z: float, q_seed: np.ndarray) -> np.ndarray:
        q = inverse_kinematics(grasp_pose(at[0], at[1], z, heading), q_seed, variant=fk_variant)
        if q is None:
            what = f"{obj.name!r} at" if at == (x, y) else f"placing {obj.name!r} at"
            raise ValueError(f"{what} ({at[0]:.3f}, {at[1]:.3f}) m: no joint solution puts the gripper at z = {z:.3f} m")
        return q

    def line(at: tuple[float, float], heading: float, z0: float, z1: float, q0: np.ndarray) -> np.ndarray:
        """IK along a vertical line, each point seeded by the previous one (no branch jumps)."""
        points = [q0]
        for z in np.linspace(z0, z1, PATH_STEPS + 1)[1:]:
            points.append(ik(at, heading, float(z), points[-1]))
        return np.stack(points)

    above = ik((x, y), yaw, grasp_z + ABOVE_M, seed)
    descent = line((x, y), yaw, grasp_z + ABOVE_M, grasp_z, above)
    lift = line((x, y), yaw, grasp_z, grasp_z + LIFT_M, descent[-1])
    approach_s = max(MIN_APPROACH_S, float(np.abs(above - q_now).max()) / approach_speed_rad_s)
    t = 0.0
    # Open at once: the fingers must be wide before they reach the object.
    segments = [_Segment(t, approach_s, np.stack([q_now, above]), (GRIPPER_MAX_M, GRIPPER_MAX_M))]
    t += approach_s
    segments.append(_Segment(t, DESCEND_S, descent, (GRIPPER_MAX_M, GRIPPER_MAX_M)))
    t += DESCEND_S + SETTLE_S
    hold = np.stack([descent[-1], descent[-1]])
    near = min(obj.width_m + CONTACT_BAND_M, GRIPPER_MAX_M)
    past = max(obj.width_m - CONTACT_BAND_M, 0.0)
    for duration, opening in ((CLOSE_NEAR_S, (GRIPPER_MAX_M, near)), (CLOSE_CONTACT_S, (near, past)),
                              (CLOSE_SHUT_S, (past, 0.0))):
        segments.append(_Segment(t, duration, hold, opening))
        t += duration
    t += SETTLE_S
    segments.append(_Segment(t, LIFT_S, lift, (0.0, 0.0)))
    t += LIFT_S
    if place_at is not None:
        spot = (float(place_at[0]), float(place_at[1]))
        # The held object keeps its turn relative to the gripper's heading.
        heading = math.atan2(spot[1], spot[0]) + (yaw - math.atan2(y, x))
        carry_seed = lift[-1].copy()
        carry_seed[0] = math.atan2(spot[1], spot[0])
        over = ik(spot, heading, grasp_z + LIFT_M, carry_seed)
        lower = line(spot, heading, grasp_z + LIFT_M, grasp_z + PLACE_CLEARANCE_M, over)
        carry_s = max(MIN_APPROACH_S, float(np.abs(over - lift[-1]).max()) / approach_speed_rad_s)
        segments.append(_Segment(t, carry_s, np.stack([lift[-1], over]), (0.0, 0.0)))
        t += carry_s
        segments.append(_Segment(t, DESCEND_S, lower, (0.0, 0.0)))
        t += DESCEND_S + SETTLE_S
        segments.append(_Segment(t, RELEASE_S, np.stack([lower[-1], lower[-1]]), (0.0, GRIPPER_MAX_M)))
        t += RELEASE_S + SETTLE_S
        retreat = line(spot, heading, grasp_z + PLACE_CLEARANCE_M, grasp_z + ABOVE_M, lower[-1])
        segments.append(_Segment(t, DESCEND_S, retreat, (GRIPPER_MAX_M, GRIPPER_MAX_M)))
    return PickPlan(tuple(segments))


class SimExpert(BusNode):
    """The leader arm's stand-in on a virtual bus: streams commands, demonstrates picks."""

    thread_name = "sim-expert"

    def __init__(
        self,
        channel: str,
        scene: SimScene,
        arm_state: ArmStateSource,
        *,
        interface: str = "virtual",
        speed_percent: int = 100,
        gripper_effort_nm: float = 1.0,
        fk_variant: str = "2deg",
        realtime_priority: int | None = None,
    ) -> None:
        self._motion_ctrl = codec.encode_motion_ctrl_2(speed_percent)
        codec.encode_gripper_command(0.0, gripper_effort_nm)  # validates the effort
        super().__init__(channel, interface, realtime_priority)
        self.scene = scene
        self.gripper_effort_nm = gripper_effort_nm
        self.fk_variant = fk_variant
        self._arm_state = arm_state
        self._lock = threading.Lock()
        self._plan: PickPlan | None = None
        self._t0 = 0.0
        self._target: tuple[np.ndarray, float] | None = None

    # ------------------------------------------------------------ lifecycle

    def _on_open(self) -> None:
        """Enable the follower, then stream its current pose as the leader's command."""
        q, gripper_m = self._arm_state()
        self._target = (np.asarray(q, dtype=float).copy(), float(gripper_m))
        enable = codec.encode_motor_enable(codec.ALL_MOTORS, True)
        for _ in range(2):
            self._transmit(codec.MOTOR_ENABLE, enable)

    # ------------------------------------------------------------ demonstrations

    def demonstrate(self, target: str, place_at: tuple[float, float] | None = None) -> float:
        """Pick up the scene object `target`, starting now from where the leader is, and put it
        down at `place_at` (x, y) when given. Returns the planned duration in seconds; raises
        ValueError naming what is wrong."""
        if target not in self.scene.objects:
            raise ValueError(f"no object {target!r} in the scene; objects: {', '.join(self.scene.objects)}")
        with self._lock:
            current = self._target
        if current is None:
            raise RuntimeError("start the expert before asking for a demonstration")
        plan = plan_pick(self.scene.objects[target], self.scene.table_height_m, current[0], self.fk_variant,
                         place_at=place_at)
        with self._lock:
            self._t0 = time.monotonic()
            self._plan = plan
        return plan.duration_s

    def busy(self) -> bool:
        """True while a demonstration is being played."""
        with self._lock:
            return self._plan is not None and time.monotonic() - self._t0 < self._plan.duration_s

    # ------------------------------------------------------------ streaming

    def _run(self) -> None:
        assert self._bus is not None
        period = 1.0 / RATE_HZ
        deadline = time.monotonic()
        while self._running.is_set():
            deadline += period
            # Waiting on the bus doubles as draining what the follower streams at us.
            while (remaining := deadline - time.monotonic()) > 0.0:
                self._bus.recv(timeout=remaining)
            now = time.monotonic()
            if now - deadline > 10 * period:  # fell far behind (paused process): resynchronise
                deadline = now
            with self._lock:
                if self._plan is not None:
                    self._target = self._plan.at(now - self._t0)
                q, gripper_m = self._target  # type: ignore[misc]
            self._send_cycle(q, gripper_m)

    def _send_cycle(self, q: np.ndarray, gripper_m: float) -> None:
        j12, j34, j56 = codec.encode_joints(q)
        grip = codec.encode_gripper_command(
            min(max(gripper_m, 0.0), GRIPPER_MAX_M), self.gripper_effort_nm, codec.GRIPPER_ENABLE
        )
        self._transmit(codec.MOTION_CTRL_2, self._motion_ctrl)
        for can_id, data in zip(codec.JOINT_TARGET_IDS, (j12, j34, j56), strict=True):
            self._transmit(can_id, data)
        self._transmit(codec.GRIPPER_COMMAND, grip)

