"""The simulated hardware of a cell: Piper firmware on a virtual CAN bus and the scene its
true state moves.

Only the hardware is simulated: the arm driver is the same `PiperArm` that runs the real arm
and speaks the same frames, and the cameras render this scene; both are built above the
drivers, like the real devices (`gta_app/runtime/devices.py`), so everything above the
firmware is exercised as on the bench.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence

import numpy as np

from drivers.piper.sim import SimPiper
from drivers.sim_scene import Appearance, EventSink, SceneObject, SimScene

_channels = itertools.count()


def unique_channel() -> str:
    """A virtual CAN channel name no other cell in this process uses."""
    return f"gta-sim-{os.getpid()}-{next(_channels)}"


class SimCell:
    """The firmware and the scene of one simulated cell; the fingers stop on what they hold."""

    def __init__(
        self,
        objects: Sequence[SceneObject],
        *,
        table_height_m: float = 0.0,
        channel: str | None = None,
        on_event: EventSink | None = None,
        seed: int = 0,
        q0: np.ndarray | None = None,
        fk_variant: str = "2deg",
        appearance: Appearance = Appearance(),
    ) -> None:
        self.channel = channel or unique_channel()
        self.firmware = SimPiper(self.channel, interface="virtual", q0=q0, seed=seed)
        self.scene = SimScene(
            objects, table_height_m, arm_state=self.firmware.true_state, on_event=on_event, fk_variant=fk_variant,
            appearance=appearance,
        )
        self.firmware.gripper_stall_m = self.scene.held_width_m  # fingers stop on what they hold

    def start(self) -> None:
        """Power the firmware: it answers on its virtual channel from now on."""
        self.firmware.start()

    def stop(self) -> None:
        """Power it off; the bus channel is free for another cell."""
        self.firmware.stop()
