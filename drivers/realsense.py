"""Intel RealSense colour cameras through pyrealsense2, one pipeline and reader thread each.

Why it looks like this: users report frames that stop until a replug, the same frame
returned after a USB drop, and slow cameras dragging the control loop. So the reader thread
is the only code that waits on the device; consumers read a latest-frame slot and never
block; a stream that stops is marked stale at once and recovered (stop, hardware reset, wait
for the serial to re-enumerate, restart) with backoff, each step reported as an Event.
"""

from __future__ import annotations

import errno
import itertools
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from drivers.camera import ThreadedCamera
from gta_core.clock import monotonic, wall_ns
from gta_core.messages import Event, Frame, Intrinsics, frozen_array

try:  # libusb missing makes the import itself fail; say what to install instead of a traceback
    import pyrealsense2 as rs
except ImportError as exc:  # pragma: no cover - exercised only on machines without libusb
    rs = None
    _IMPORT_ERROR: ImportError | None = exc
else:
    _IMPORT_ERROR = None

EventSink = Callable[[Event], None]


class CameraError(RuntimeError):
    """A camera cannot be used as configured; the message says what to change."""


def require_pyrealsense() -> None:
    if rs is None:
        hint = " (install Debian's libusb-1.0-0)" if "libusb" in str(_IMPORT_ERROR) else ""
        raise CameraError(f"pyrealsense2 cannot be imported: {_IMPORT_ERROR}{hint}")


def connected_serials(context: rs.context | None = None) -> list[str]:
    require_pyrealsense()
    devices = (context or rs.context()).query_devices()
    return [d.get_info(rs.camera_info.serial_number) for d in devices]


def colour_modes(device: rs.device) -> list[tuple[int, int, int, str]]:
    """Every (width, height, fps, format) colour mode the device offers."""
    modes = set()
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            if profile.stream_type() == rs.stream.color and profile.is_video_stream_profile():
                video = profile.as_video_stream_profile()
                modes.add((video.width(), video.height(), profile.fps(), str(profile.format()).split(".")[-1]))
    return sorted(modes)


def intrinsics_from(profile: rs.video_stream_profile) -> Intrinsics:
    raw = profile.get_intrinsics()
    model = "plumb_bob" if raw.model in (rs.distortion.brown_conrady, rs.distortion.modified_brown_conrady) else str(raw.model).split(".")[-1]
    return Intrinsics(raw.width, raw.height, raw.fx, raw.fy, raw.ppx, raw.ppy, model, tuple(float(c) for c in raw.coeffs))


class FrameSource(Protocol):
    """Where the reader thread gets librealsense frames from: a device pipeline, or a test rig."""

    def open(self) -> None: ...
    def wait(self, timeout_ms: int) -> rs.video_frame | None: ...
    def close(self) -> None: ...
    def reset(self, timeout_s: float) -> None: ...


class PipelineSource:
    """A colour stream of one device, selected by serial, on its own `rs.pipeline`."""

    def __init__(self, serial: str, width: int, height: int, fps: int, context: rs.context | None = None) -> None:
        require_pyrealsense()
        self.serial, self.width, self.height, self.fps = serial, width, height, fps
        self._context = context or rs.context()
        self._pipeline: rs.pipeline | None = None

    def _device(self) -> rs.device:
        for device in self._context.query_devices():
            if device.get_info(rs.camera_info.serial_number) == self.serial:
                return device
        serials = connected_serials(self._context)
        listed = ", ".join(serials) if serials else "none (check the USB cable, and the RealSense udev rules for non-root access)"
        raise CameraError(f"RealSense {self.serial} is not connected; connected serials: {listed}")

    def open(self) -> None:
        device = self._device()
        wanted = (self.width, self.height, self.fps, "rgb8")
        offered = colour_modes(device)
        if wanted not in offered:
            listed = ", ".join(f"{w}x{h}@{f} {fmt}" for w, h, f, fmt in offered)
            raise CameraError(f"RealSense {self.serial} has no colour mode {self.width}x{self.height}@{self.fps} rgb8; it offers: {listed}")
        config = rs.config()
        config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        pipeline = rs.pipeline(self._context)
        try:
            pipeline.start(config)
        except RuntimeError as exc:
            if "permission" in str(exc).lower() or getattr(exc, "errno", None) == errno.EACCES:
                raise CameraError(f"RealSense {self.serial}: no permission to open the device; install the RealSense udev rules") from exc
            raise CameraError(f"RealSense {self.serial} failed to start: {exc}") from exc
        self._pipeline = pipeline

    def wait(self, timeout_ms: int) -> rs.video_frame | None:
        assert self._pipeline is not None
        ok, frames = self._pipeline.try_wait_for_frames(timeout_ms)
        return frames.get_color_frame() if ok else None

    def close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass  # already stopped by a USB drop
            self._pipeline = None

    def reset(self, timeout_s: float) -> None:
        """Hardware reset, then wait until the serial has left and come back."""
        try:
            self._device().hardware_reset()
        except CameraError:
            pass  # already gone from the bus: just wait for it to return
        deadline = monotonic() + timeout_s
        time.sleep(1.0)  # the device leaves the bus first; polling at once would find the old entry
        while monotonic() < deadline:
            if self.serial in connected_serials(self._context):
                return
            time.sleep(0.2)
        raise CameraError(f"RealSense {self.serial} did not re-enumerate within {timeout_s:.0f} s of a hardware reset")


class RealSenseCamera(ThreadedCamera):
    """A Camera (drivers.base) over a FrameSource, with stamping, drop counting and recovery."""

    def __init__(
        self,
        name: str,
        source: FrameSource,
        *,
        stale_after_s: float = 0.2,
        backoff_s: Sequence[float] = (0.5, 1.0, 2.0, 5.0),
        reset_timeout_s: float = 10.0,
        on_event: EventSink | None = None,
    ) -> None:
        super().__init__(name)
        self._source = source
        self._stale_after_s = stale_after_s
        self._backoff_s = tuple(backoff_s)
        self._reset_timeout_s = reset_timeout_s
        self._on_event = on_event
        self._timeout_ms = max(1, int(min(stale_after_s, 0.05) * 1000))  # short, so stop() is prompt
        self._last_frame_number: int | None = None
        self._last_arrival = 0.0
        self.drops = 0
        self.recoveries = 0
        self.stale = False

    # the device hooks of ThreadedCamera ---------------------------------------------------
    def _open(self) -> None:
        self._source.open()
        self._last_arrival = monotonic()

    def _read(self) -> Frame | None:
        try:
            raw = self._source.wait(self._timeout_ms)
        except RuntimeError as exc:  # USB drop surfaces as an exception from librealsense
            self._emit("fault", f"stream error: {exc}")
            raw = None
        if raw is not None:
            return self._accept(raw)
        if monotonic() - self._last_arrival >= self._stale_after_s:
            self._recover()
        return None

    def _close(self) -> None:
        self._source.close()

    # reader thread ---------------------------------------------------------------------
    def _emit(self, kind: str, message: str) -> None:
        if self._on_event is not None:
            self._on_event(Event(wall_ns(), kind, f"camera {self.name}: {message}"))

    def _accept(self, raw: rs.video_frame) -> Frame | None:
        number = raw.get_frame_number()
        if self._last_frame_number is not None:
            if number == self._last_frame_number:
                return None  # the same frame handed out again after a USB hiccup: not new
            if number > self._last_frame_number + 1:
                self.drops += number - self._last_frame_number - 1
        self._last_frame_number = number
        self._last_arrival = monotonic()
        return self._frame(raw)

    def _frame(self, raw: rs.video_frame) -> Frame:
        """Copy the pixels out (librealsense reuses its buffers) and stamp the frame."""
        video = raw.as_video_frame()
        rgb = frozen_array(np.asanyarray(video.get_data()), np.uint8)
        if raw.get_frame_timestamp_domain() in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            stamp_ns = round(raw.get_timestamp() * 1e6)
        else:  # a bare device clock is not comparable with CAN stamps: use arrival time
            stamp_ns = wall_ns()
        intrinsics = intrinsics_from(video.get_profile().as_video_stream_profile())
        if self.stale:
            self.stale = False
            self._emit("resume", "frames flowing again")
        return Frame(self.name, stamp_ns, self._next_seq(), rgb, intrinsics)

    def _recover(self) -> None:
        """Stop, reset, wait for re-enumeration, restart; retry with backoff until it works."""
        if not self.stale:
            self.stale = True
            self._emit("watchdog", f"no frame for {self._stale_after_s * 1000:.0f} ms; recovering")
        pauses = itertools.chain(self._backoff_s, itertools.repeat(self._backoff_s[-1]))
        for attempt, pause in enumerate(pauses, start=1):
            if self._stop.is_set():
                return
            try:
                self._source.close()
                self._emit("recovery", f"attempt {attempt}: hardware reset")
                self._source.reset(self._reset_timeout_s)
                self._source.open()
            except (CameraError, RuntimeError) as exc:
                self._emit("recovery", f"attempt {attempt} failed: {exc}; retrying in {pause:.1f} s")
                if self._stop.wait(pause):
                    return
                continue
            self.recoveries += 1
            self._last_frame_number = None
            self._last_arrival = monotonic()
            self._emit("recovery", f"restarted after attempt {attempt}")
            return

    @property
    def age_s(self) -> float | None:
        """Seconds since the newest frame was captured, or None before the first."""
        frame = self._slot.latest()
        return None if frame is None else (wall_ns() - frame.stamp_ns) / 1e9


def realsense_camera(name: str, serial: str, *, width: int = 640, height: int = 480, fps: int = 30, **kwargs) -> RealSenseCamera:
    """The production camera: a device pipeline selected by serial."""
    return RealSenseCamera(name, PipelineSource(serial, width, height, fps), **kwargs)
