"""The whole simulated cell: Piper firmware on a virtual CAN bus, the real driver talking to
it, the scene the firmware's true state moves, and the primary and wrist cameras.

Only the hardware is simulated: the driver is the same `PiperArm` that runs the real arm and
speaks the same frames, so everything above it is exercised as on the bench. Faults for
`gta-app run --sim-fault` go to the part of the cell that would fail on hardware.
"""

from __future__ import annotations

import itertools
import os
import threading
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from drivers.base import Camera, FrameTap
from drivers.camera_model import CameraModel, load_camera_models
from drivers.piper.arm import PiperArm
from drivers.piper.sim import SimPiper
from drivers.sim_scene import Appearance, EventSink, SceneObject, SimCamera, SimScene, load_scene
from gta_core.names import CAMERA_ROLES, CAN_SILENCE, CELL_FAULTS, PRIMARY, WRIST

_channels = itertools.count()


def unique_channel() -> str:
    """A virtual CAN channel name no other cell in this process uses."""
    return f"gta-sim-{os.getpid()}-{next(_channels)}"


class SimCell:
    """Firmware, driver, scene and cameras of one simulated cell, with their lifecycle."""

    def __init__(
        self,
        camera_models: Mapping[str, CameraModel],
        objects: Sequence[SceneObject],
        *,
        table_height_m: float = 0.0,
        channel: str | None = None,
        tap: FrameTap | None = None,
        on_event: EventSink | None = None,
        seed: int = 0,
        fps: Mapping[str, float] | None = None,
        q0: np.ndarray | None = None,
        speed_percent: int = 100,
        gripper_effort_nm: float = 1.0,
        fk_variant: str = "2deg",
        feedback_timeout_s: float = 0.05,
        appearance: Appearance = Appearance(),
    ) -> None:
        missing = [name for name in CAMERA_ROLES if name not in camera_models]
        if missing:
            raise ValueError(f"a simulated cell needs camera models for primary and wrist; missing: {', '.join(missing)}")
        if camera_models[WRIST].parent != "flange":
            raise ValueError("the wrist camera model must have parent 'flange' (eye-in-hand)")
        self.channel = channel or unique_channel()
        self.firmware = SimPiper(self.channel, interface="virtual", q0=q0, seed=seed)
        self.arm = PiperArm(
            interface="virtual",
            channel=self.channel,
            speed_percent=speed_percent,
            gripper_effort_nm=gripper_effort_nm,
            tap=tap,
            feedback_timeout_s=feedback_timeout_s,
        )
        self.scene = SimScene(
            objects, table_height_m, arm_state=self.firmware.true_state, on_event=on_event, fk_variant=fk_variant,
            appearance=appearance,
        )
        self.firmware.gripper_stall_m = self.scene.held_width_m  # fingers stop on what they hold
        rates = fps or {}
        self.sim_cameras = {
            name: SimCamera(name, self.scene, camera_models[name], rates.get(name, 30.0)) for name in CAMERA_ROLES
        }
        self.cameras: dict[str, Camera] = dict(self.sim_cameras)
        self._timers: list[threading.Timer] = []
        self._started: list[Callable[[], None]] = []

    @classmethod
    def from_setup(cls, path: str | Path, **kwargs: object) -> SimCell:
        """A cell from a setup file's `[cameras.*]` and `[scene]` sections; keyword arguments
        (channel, tap, on_event, seed, ...) go to the constructor."""
        path = Path(path)
        objects, table_height_m = load_scene(path)
        with path.open("rb") as f:
            cameras = tomllib.load(f).get("cameras", {})
        fps = {name: float(section.get("fps", 30)) for name, section in cameras.items()}
        return cls(load_camera_models(path), objects, table_height_m=table_height_m, fps=fps, **kwargs)  # type: ignore[arg-type]

    def start(self, connect_timeout: float = 5.0, *, listen_only: bool = False) -> None:
        """Power the firmware, connect the driver, then start the cameras; on any failure
        whatever already started is stopped again before the error propagates.
        `listen_only`: the driver only listens (`PiperArm.listen`), because a leader arm or
        its stand-in commands the firmware."""
        if self._started:
            raise RuntimeError("SimCell already started")
        try:
            self.firmware.start()
            self._started.append(self.firmware.stop)
            if listen_only:
                self.arm.listen(timeout=connect_timeout)
            else:
                self.arm.connect(timeout=connect_timeout)
            self._started.append(self.arm.close)
            for camera in self.sim_cameras.values():
                camera.start()
                self._started.append(camera.stop)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        """Tear down in reverse order; the driver only stops commanding (the arm holds)."""
        for timer in self._timers:
            timer.cancel()
        self._timers.clear()
        while self._started:
            self._started.pop()()

    def __enter__(self) -> SimCell:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def inject(self, kind: str, at_s: float | None = None, *, camera: str = PRIMARY) -> None:
        """A `--sim-fault`: "can-silence" (the bus goes quiet, as on bus-off or a pulled
        cable) or "camera-freeze" of `camera` (its frames stop, as a stalled USB camera's).
        `at_s` is seconds since start (None: now)."""
        if kind not in CELL_FAULTS:
            raise ValueError(f"unknown simulated fault {kind!r}; known: {', '.join(CELL_FAULTS)}")
        if not self._started:
            raise RuntimeError("start the cell before injecting faults (at_s counts from start)")
        if kind == CAN_SILENCE:
            self.firmware.inject("silence", at_s)
            return
        if camera not in self.sim_cameras:
            raise ValueError(f"camera-freeze: no camera {camera!r}; cameras: {', '.join(self.sim_cameras)}")
        freeze = self.sim_cameras[camera].freeze
        delay = 0.0 if at_s is None else at_s - self.firmware.clock_s()
        if delay <= 0.0:
            freeze()
            return
        timer = threading.Timer(delay, freeze)
        timer.daemon = True
        self._timers.append(timer)
        timer.start()

    def clear_faults(self) -> None:
        """Undo every injected fault: the bus talks again and the cameras resume."""
        for timer in self._timers:
            timer.cancel()
        self._timers.clear()
        self.firmware.clear_faults()
        for camera in self.sim_cameras.values():
            camera.unfreeze()
