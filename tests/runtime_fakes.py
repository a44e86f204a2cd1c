"""Fakes of the arm, cameras and policy for the runtime tests (they follow drivers/base.py)."""

from __future__ import annotations

import threading

import numpy as np

from drivers.camera import SlotCamera
from gta_app.config import LimitsConfig
from gta_app.runtime.safety import SafetyLimits, safety_limits
from gta_core.clock import wall_ns
from gta_core.messages import ArmState, Frame, frozen_array


def arm_limits(max_velocity_rad_s: float = 1.5, max_gripper_velocity_m_s: float = 0.1) -> SafetyLimits:
    """The arm's whole range, these velocity caps and steps of 0.02 rad and 2 mm a tick,
    built by the app's own factory from a `[limits]` section."""
    return safety_limits(LimitsConfig(max_velocity_rad_s=(max_velocity_rad_s,) * 6,
                                      max_gripper_velocity_m_s=max_gripper_velocity_m_s,
                                      max_step_rad=(0.02,) * 6, max_gripper_step_m=0.002))


class FakeArm:
    """Reports a settable pose and records every command it is sent."""

    def __init__(self, q=(0.0, 1.0, -1.0, 0.0, 0.0, 0.0), gripper_m: float = 0.03) -> None:
        self.q = np.array(q, dtype=float)
        self.gripper_m = gripper_m
        self.faults: tuple[str, ...] = ()
        self.stamp_ns: int | None = None  # None: always fresh
        self.commands: list[tuple[np.ndarray, float]] = []
        self.follow = False  # when True the measured pose follows the commands
        self.lock = threading.Lock()

    def connect(self, timeout: float = 5.0) -> None:
        pass

    def state(self) -> ArmState:
        return ArmState(
            stamp_ns=wall_ns() if self.stamp_ns is None else self.stamp_ns,
            q=frozen_array(self.q),
            gripper_m=self.gripper_m,
            enabled=(True,) * 7,
            ctrl_mode=1,
            arm_status=0,
            faults=self.faults,
        )

    def command(self, q: np.ndarray, gripper_m: float) -> None:
        with self.lock:
            self.commands.append((np.array(q, dtype=float), float(gripper_m)))
        if self.follow:
            self.q = np.array(q, dtype=float)
            self.gripper_m = float(gripper_m)

    def hold(self) -> None:
        self.command(self.q, self.gripper_m)

    def close(self) -> None:
        pass

    def command_array(self) -> np.ndarray:
        with self.lock:
            return np.array([np.append(q, g) for q, g in self.commands])


class FakeCamera(SlotCamera):
    """Publishes frames on demand, stamped now or at a given time."""

    def __init__(self, name: str, size: tuple[int, int] = (64, 48)) -> None:
        super().__init__(name)
        self._size = size

    def push(self, stamp_ns: int | None = None) -> Frame:
        w, h = self._size
        frame = Frame(self.name, wall_ns() if stamp_ns is None else stamp_ns, self._next_seq(), np.zeros((h, w, 3), np.uint8))
        self._slot.publish(frame)
        return frame

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass
