"""The simulated hardware of a cell: Piper firmware on a CAN bus and the scene its true
state moves, and what the app may ask of it.

Only the hardware is simulated: the arm driver is the same `PiperArm` that runs the real arm
and speaks the same frames, and the cameras render this scene; both are built above the
drivers, like the real devices (`gta_app/runtime/devices.py`), so everything above the
firmware is exercised as on the bench. The hardware runs in a process of its own for live
runs (`drivers/sim/process.py`) and in the episode's own thread on simulated time
(`drivers/sim/stepped.py`); both are `SimulatedHardware`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, TypeVar

import numpy as np

from drivers.base import Camera
from drivers.camera_model import CameraModel
from drivers.can_ipc import unique_channel
from drivers.piper.sim import SimPiper
from drivers.sim.scene import Appearance, EventSink, SceneObject, SceneState, SimScene

Box = tuple[float, float, float, float]
C = TypeVar("C")


def camera_named(cameras: Mapping[str, C], name: str) -> C:
    """The camera `name` of a simulated cell, or a ValueError naming it."""
    try:
        return cameras[name]
    except KeyError:
        raise ValueError(f"the simulated hardware has no camera {name!r}") from None


class SceneTruth(Protocol):
    """What the simulator knows of the scene, for the evaluation's judge and scripted policy."""

    objects: Mapping[str, SceneObject]
    table_height_m: float

    def update(self) -> SceneState:
        """A consistent snapshot of the arm and every object now."""

    def project_object(self, name: str, model: CameraModel) -> Box | None:
        """Object `name`'s pixel box in the view of `model` now."""


class SimulatedHardware(SceneTruth, Protocol):
    """The simulated cell's hardware as the app's cells and commands use it."""

    interface: str  # where the arm is: python-can interface and channel
    channel: str

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def ended(self) -> str | None:
        """Why the hardware stopped serving on its own; None while it serves."""

    def camera(self, name: str) -> Camera:
        """The driver of the view `name`."""

    def relayout(self, objects: Sequence[SceneObject], appearance: Appearance | None = None) -> None: ...

    def add_overlay(self, overlay: Any, *, layer: str = "top") -> None: ...

    def true_state(self) -> tuple[np.ndarray, float]: ...

    def inject(self, kind: str, **params: Any) -> None:
        """A firmware fault (`drivers.piper.sim.FAULT_KINDS`), now."""

    def freeze(self, camera: str) -> None:
        """Camera `camera` stops delivering frames."""

    def clear_faults(self) -> None:
        """Undo every injected fault."""


class SimCell:
    """The firmware and the scene of one simulated cell; the fingers stop on what they hold."""

    def __init__(
        self,
        objects: Sequence[SceneObject],
        *,
        table_height_m: float = 0.0,
        channel: str | None = None,
        interface: str = "virtual",
        on_event: EventSink | None = None,
        seed: int = 0,
        q0: np.ndarray | None = None,
        fk_variant: str = "2deg",
        appearance: Appearance = Appearance(),
        realtime_priority: int | None = None,
    ) -> None:
        self.channel = channel or unique_channel()
        self.interface = interface
        self.firmware = SimPiper(self.channel, interface=interface, q0=q0, seed=seed,
                                 realtime_priority=realtime_priority)
        self.scene = SimScene(
            objects, table_height_m, arm_state=self.firmware.true_state, on_event=on_event, fk_variant=fk_variant,
            appearance=appearance,
        )
        self.firmware.gripper_stall_m = self.scene.held_width_m  # fingers stop on what they hold

    def start(self) -> None:
        """Power the firmware: it answers on its channel from now on."""
        self.firmware.start()

    def stop(self) -> None:
        """Power it off; the bus channel is free for another cell."""
        self.firmware.stop()
