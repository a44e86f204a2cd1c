"""The cell an episode runs on: an arm and two cameras, real, simulated or replayed.

The session sees only the Arm and Camera Protocols; this module is where the setup file's
choice of hardware becomes objects, and where `--sim-fault` injections are aimed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.base import Arm, Camera, FrameTap
from drivers.camera_model import CameraModel, camera_model_from_table
from drivers.sim_layout import Layout, LayoutSpec, ObjectChoice, fixed_layout, sample_layout
from drivers.sim_scene import SceneObject
from gta_app.config import AppConfig, ConfigError
from gta_core.messages import Event
from gta_core.names import CAMERA_FREEZE, CAMERA_ROLES, CELL_FAULTS, PRIMARY, WORKER_FAULTS

if TYPE_CHECKING:
    from drivers.sim_cell import SimCell

@dataclass(frozen=True)
class SimFault:
    """A `--sim-fault KIND[:CAMERA]@SECONDS` request, seconds counted from the episode start."""

    kind: str
    at_s: float
    camera: str = PRIMARY


def parse_sim_fault(text: str) -> SimFault:
    kind_part, sep, at = text.partition("@")
    kind, _, camera = kind_part.partition(":")
    known = CELL_FAULTS + WORKER_FAULTS
    if not sep:
        raise ConfigError(f"--sim-fault {text!r}: expected KIND@SECONDS, e.g. camera-freeze:wrist@3 or can-silence@5")
    if kind not in known:
        raise ConfigError(f"--sim-fault {text!r}: unknown kind {kind!r}; known: {', '.join(known)}")
    try:
        at_s = float(at)
    except ValueError:
        raise ConfigError(f"--sim-fault {text!r}: {at!r} is not a number of seconds") from None
    if not at_s >= 0:
        raise ConfigError(f"--sim-fault {text!r}: the time must be >= 0 s")
    if camera and kind != CAMERA_FREEZE:
        raise ConfigError(f"--sim-fault {text!r}: only camera-freeze takes a camera")
    if camera and camera not in CAMERA_ROLES:
        raise ConfigError(f"--sim-fault {text!r}: camera must be primary or wrist, not {camera!r}")
    return SimFault(kind, at_s, camera or PRIMARY)


def camera_models(config: AppConfig) -> dict[str, CameraModel]:
    return {name: camera_model_from_table(name, cam.model_dump()) for name, cam in config.cameras.items()}


def scene_objects(config: AppConfig) -> list[SceneObject]:
    if config.scene is None or not config.scene.objects:
        raise ConfigError("the simulated cell needs a [scene] section with [[scene.objects]]")
    return [SceneObject(o.name, o.shape, tuple(o.color_rgb), tuple(o.position_m), tuple(o.size_m))
            for o in config.scene.objects]


def scene_layout(config: AppConfig, seed: int, *, include: tuple[str, ...] = ()) -> Layout:
    """The simulated scene of `seed`: drawn from the setup's [scene.random] when it has one,
    else its objects where it places them. `include`: objects every layout must contain."""
    if seed < 0:
        raise ConfigError(f"seed {seed}: a layout seed is a whole number >= 0")
    objects = scene_objects(config)
    random = config.scene.random
    if random is None:
        missing = [name for name in include if name not in {o.name for o in objects}]
        if missing:
            raise ConfigError(f"the scene has no object {missing[0]!r}")
        return fixed_layout(objects, seed)
    presence = {o.name: o.presence for o in config.scene.objects}
    try:
        spec = LayoutSpec(
            tuple(ObjectChoice(o, presence[o.name]) for o in objects), random.area_x_m, random.area_y_m,
            min_gap_m=random.min_gap_m, block_yaw_rad=math.radians(random.block_yaw_deg),
            table_rgb_jitter=random.table_rgb_jitter, ambient_jitter=random.ambient_jitter,
            light_azimuth_jitter_rad=math.radians(random.light_azimuth_jitter_deg),
            start_jitter_rad=random.start_jitter_rad,
        )
        return sample_layout(spec, seed, include=include)
    except ValueError as exc:
        raise ConfigError(f"[scene.random]: {exc}") from None


def realsense_cameras(config: AppConfig, on_event: Callable[[Event], None]) -> dict[str, Camera]:
    """The setup's cameras as RealSense devices, each selected by its serial."""
    from drivers.realsense import realsense_camera

    cameras: dict[str, Camera] = {}
    for name, cam in config.cameras.items():
        if cam.driver != "realsense" or not cam.serial:
            raise ConfigError(f"[cameras.{name}] needs driver = \"realsense\" and its serial to run on hardware")
        cameras[name] = realsense_camera(name, cam.serial, width=cam.width, height=cam.height, fps=cam.fps,
                                         stale_after_s=config.watchdog.frame_s, on_event=on_event)
    return cameras


def staged(steps: Iterable[tuple[Callable[[], None], Callable[[], None]]]) -> tuple[Callable[[], None], Callable[[], None]]:
    """start/stop from (start, stop) pairs: started in order, stopped in reverse, and a failed
    start stops whatever already started before the error propagates."""
    steps = list(steps)
    started: list[Callable[[], None]] = []

    def stop() -> None:
        while started:
            started.pop()()

    def start() -> None:
        try:
            for begin, end in steps:
                begin()
                started.append(end)
        except BaseException:
            stop()
            raise

    return start, stop


@dataclass
class Cell:
    """Arm, cameras and their models, with the lifecycle of whatever drives them."""

    arm: Arm
    cameras: dict[str, Camera]
    models: dict[str, CameraModel]
    kind: str
    serials: dict[str, str] = field(default_factory=dict)
    sim: SimCell | None = None  # the simulated cell behind the drivers, for its scene's truth
    _start: Callable[[], None] | None = None
    _stop: Callable[[], None] | None = None
    _inject: Callable[[SimFault], None] | None = None
    _ended: Callable[[], tuple[str, bool] | None] | None = None

    def ended(self) -> tuple[str, bool] | None:
        """(why, whether it failed) once the cell has nothing more to serve, as a replay at the
        end of its recording; None while it serves."""
        return None if self._ended is None else self._ended()

    def start(self) -> None:
        """Connect the arm and start the cameras; raises if the hardware cannot be reached."""
        assert self._start is not None
        self._start()

    def stop(self) -> None:
        """Stop the cameras and release the arm (it keeps holding its last target)."""
        if self._stop is not None:
            self._stop()

    def inject(self, fault: SimFault) -> None:
        """Inject `fault` now (the session schedules it)."""
        if self._inject is None:
            raise ConfigError(f"--sim-fault {fault.kind} needs the simulated cell (--sim)")
        self._inject(fault)


def sim_cell(config: AppConfig, *, tap: FrameTap, on_event: Callable[[Event], None], seed: int,
             layout: Layout | None = None) -> Cell:
    """The simulated cell set out as `layout` (default: the layout of `seed`)."""
    import numpy as np

    from drivers.sim_cell import SimCell

    layout = layout or scene_layout(config, seed)
    models = camera_models(config)
    sim = SimCell(
        models,
        layout.objects,
        table_height_m=config.scene.table_height_m,
        appearance=layout.appearance,
        q0=np.array(layout.start_q_rad),
        tap=tap,
        on_event=on_event,
        seed=seed,
        fps={name: float(cam.fps) for name, cam in config.cameras.items()},
        speed_percent=config.arm.speed_percent,
        gripper_effort_nm=config.arm.gripper_effort_nm,
        fk_variant=config.arm.fk_variant,
        feedback_timeout_s=config.watchdog.feedback_s,
    )
    return Cell(
        sim.arm, dict(sim.cameras), models, "sim", sim=sim,
        _start=lambda: sim.start(connect_timeout=config.arm.connect_timeout_s),
        _stop=sim.stop,
        _inject=lambda fault: sim.inject(fault.kind, None, camera=fault.camera),
    )


def replay_cell(config: AppConfig, recording: Path, *, speed: float = 1.0) -> Cell:
    """Cameras and an arm served from a recording; the arm follows the commands it is sent."""
    from gta_app.recording.replay import ReplayArm, ReplayCamera, ReplayClock

    clock = ReplayClock(speed=speed)
    cameras = {name: ReplayCamera(recording, name, speed=speed, clock=clock) for name in CAMERA_ROLES}
    arm = ReplayArm(recording, follow_commands=True, speed=speed, clock=clock)

    def start() -> None:
        arm.connect(timeout=config.arm.connect_timeout_s)
        for camera in cameras.values():
            camera.start()

    def stop() -> None:
        for camera in cameras.values():
            camera.stop()
        arm.close()

    def ended() -> tuple[str, bool] | None:
        failed = [f"camera {name}: {camera.error}" for name, camera in cameras.items() if camera.error is not None]
        if failed:
            return f"replaying {recording} failed ({'; '.join(failed)})", True
        if all(camera.finished.is_set() for camera in cameras.values()):
            return f"the replayed recording {recording} ended", False
        return None

    return Cell(arm, dict(cameras), camera_models(config), "replay", _start=start, _stop=stop, _ended=ended)


def hardware_cell(config: AppConfig, *, tap: FrameTap, on_event: Callable[[Event], None]) -> Cell:
    """The Piper on SocketCAN and RealSense cameras, as the setup file names them."""
    from drivers.piper.arm import PiperArm

    if config.arm.driver != "piper":
        raise ConfigError(f"[arm] driver is {config.arm.driver!r}: without --sim or --replay the setup must use driver = \"piper\"")
    arm = PiperArm(
        interface=config.arm.interface,
        channel=config.arm.channel,
        speed_percent=config.arm.speed_percent,
        gripper_effort_nm=config.arm.gripper_effort_nm,
        tap=tap,
        feedback_timeout_s=config.watchdog.feedback_s,
    )
    cameras = realsense_cameras(config, on_event)
    start, stop = staged([(lambda: arm.connect(timeout=config.arm.connect_timeout_s), arm.close),
                          *((camera.start, camera.stop) for camera in cameras.values())])
    serials = {name: cam.serial for name, cam in config.cameras.items()} | {"arm": f"{config.arm.interface}:{config.arm.channel}"}
    return Cell(arm, cameras, camera_models(config), "hardware", serials, _start=start, _stop=stop)
