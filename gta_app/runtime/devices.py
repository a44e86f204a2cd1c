"""Devices built from their setup sections: the one place the follower arm, the leader arm
and the simulated hardware are constructed, for `run`, `record` and `calibrate` (the cameras,
each by its driver, are `cameras.py`).

The drivers know nothing of the setup file: this module reads the validated sections and
hands them plain values, so every command gets the same arm settings (speed, gripper effort,
the feedback timeout the `watchdog.feedback_s` limit implies) and the same camera settings.
"""

# Each builder imports its driver inside itself, so a command loads only the hardware it
# drives: the simulator, the Piper's CAN driver or a recording's replay, not the others.

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drivers.base import FrameTap
from drivers.camera_model import CameraModel
from gta_app.config import AppConfig
from gta_app.scene import table_height_m
from gta_core.messages import Event, JointCommand

if TYPE_CHECKING:
    from drivers.piper.arm import PiperArm
    from drivers.piper.leader import PiperLeader
    from drivers.sim.cell import SimulatedHardware
    from drivers.sim.layout import Layout
    from drivers.sim.process import SimHardware
    from drivers.sim.stepped import SteppedHardware
    from gta_app.recording.replay import ReplayArm, ReplayClock
    from gta_core.clock import SimulatedClock


def build_sim(config: AppConfig, layout: Layout, models: dict[str, CameraModel], cameras: Iterable[str], *,
              seed: int, on_event: Callable[[Event], None] | None = None, fps: float | None = None,
              expert: bool = False) -> SimHardware:
    """The simulated hardware (firmware, scene, the cameras `cameras` at `fps` or the setup's,
    and with `expert` the scripted expert as the leader arm) set out as `layout`, in a process
    of its own; its firmware, leader and bus threads at the control loop's real-time priority."""
    from drivers.sim.process import CameraSpec, ExpertSpec, HardwareSpec, SimHardware

    spec = HardwareSpec(
        tuple(layout.objects), layout.appearance, table_height_m(config), np.array(layout.start_q_rad), seed,
        config.arm.fk_variant,
        tuple(CameraSpec(name, models[name], float(config.cameras[name].fps) if fps is None else fps) for name in cameras),
        ExpertSpec(config.arm.speed_percent, config.arm.gripper_effort_nm) if expert else None,
        realtime_priority=config.control.fifo_priority,
    )
    return SimHardware(spec, on_event=on_event)


def build_stepped_sim(config: AppConfig, layout: Layout, models: dict[str, CameraModel], clock: SimulatedClock, *,
                      seed: int, on_event: Callable[[Event], None] | None = None) -> SteppedHardware:
    """The simulated hardware set out as `layout` in this process, stepped by `clock`."""
    from drivers.sim.cell import SimCell
    from drivers.sim.stepped import SteppedHardware

    cell = SimCell(layout.objects, table_height_m=table_height_m(config), on_event=on_event, seed=seed,
                   q0=np.array(layout.start_q_rad), fk_variant=config.arm.fk_variant, appearance=layout.appearance)
    return SteppedHardware(clock, cell, [(name, models[name], float(settings.fps))
                                         for name, settings in config.cameras.items()])


def _bus(config: AppConfig, sim: SimulatedHardware | None) -> tuple[str, str]:
    return (sim.interface, sim.channel) if sim is not None else (config.arm.interface, config.arm.channel)


def bus_name(config: AppConfig, sim: SimulatedHardware | None = None) -> str:
    """Where the arm is, as interface:channel."""
    return ":".join(_bus(config, sim))


def build_arm(config: AppConfig, *, sim: SimulatedHardware | None = None, tap: FrameTap | None = None,
              speed_percent: int | None = None, polled: bool = False) -> PiperArm:
    """The follower Piper on the setup's bus (or the simulated hardware's): the setup's speed
    (unless a command limits it further), gripper effort, feedback timeout and the control
    loop's real-time priority for its feedback reader. `polled`: read by the episode's thread
    on simulated time instead of a Notifier thread."""
    from drivers.piper.arm import PiperArm

    interface, channel = _bus(config, sim)
    return PiperArm(
        interface=interface,
        channel=channel,
        speed_percent=config.arm.speed_percent if speed_percent is None else speed_percent,
        gripper_effort_nm=config.arm.gripper_effort_nm,
        tap=tap,
        feedback_timeout_s=config.watchdog.feedback_s,
        polled=polled,
        realtime_priority=config.control.fifo_priority,
    )


def build_leader(config: AppConfig, *, sim: SimulatedHardware | None = None, tap: FrameTap | None = None,
                 on_command: Callable[[JointCommand], None] | None = None) -> PiperLeader:
    """The listener of the leader arm on the follower's bus."""
    from drivers.piper.leader import PiperLeader

    interface, channel = _bus(config, sim)
    return PiperLeader(interface, channel, tap=tap, on_command=on_command)


@dataclass(frozen=True)
class ReplaySource:
    """A recording served on one replay clock."""

    recording: Path
    clock: ReplayClock
    speed: float = 1.0


def build_replay_arm(replay: ReplaySource) -> ReplayArm:
    """The recorded arm, following the commands it is sent."""
    from gta_app.recording.replay import ReplayArm

    return ReplayArm(replay.recording, follow_commands=True, speed=replay.speed, clock=replay.clock)
