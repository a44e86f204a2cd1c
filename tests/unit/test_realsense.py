"""The RealSense frame path on real librealsense frame objects from a software device.

No camera is attached here, so frames come from `rs.software_device()`: the same frame
objects a device pipeline yields, through our conversion, stamping, drop counting,
staleness and recovery logic.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pyrealsense2 as rs
import pytest
from polling import wait_until

from drivers.realsense import CameraError, PipelineSource, RealSenseCamera, connected_serials


class SoftwareSource:
    """A FrameSource fed by a software sensor; `push` injects frames, `fail_resets` faults."""

    def __init__(self, width: int = 64, height: int = 48, fail_resets: int = 0) -> None:
        self.device = rs.software_device()
        self.sensor = self.device.add_sensor("Color")
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = width, height, 50.0, 51.0, 32.0, 24.0
        intr.model = rs.distortion.brown_conrady
        intr.coeffs = [0.1, -0.05, 0.0, 0.0, 0.01]
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid = rs.stream.color, 0, 0
        stream.width, stream.height, stream.fps, stream.bpp, stream.fmt = width, height, 30, 3, rs.format.rgb8
        stream.intrinsics = intr
        self.profile = self.sensor.add_video_stream(stream).as_video_stream_profile()
        self.width, self.height = width, height
        self.queue = rs.frame_queue(8)
        self.sensor.open(self.profile)
        self.sensor.start(self.queue)
        self.fail_resets = fail_resets
        self.resets = 0
        self.opens = 0
        self.pixels: list[np.ndarray] = []  # keeps pushed buffers alive while librealsense reads them

    def push(self, number: int, stamp_ms: float, domain=rs.timestamp_domain.global_time, value: int = 0) -> np.ndarray:
        image = np.full((self.height, self.width, 3), value, np.uint8)
        image[0, 0] = (number % 256, 1, 2)
        self.pixels.append(image)
        frame = rs.software_video_frame()
        frame.pixels, frame.bpp, frame.stride = image, 3, self.width * 3
        frame.timestamp, frame.domain, frame.frame_number, frame.profile = stamp_ms, domain, number, self.profile
        self.sensor.on_video_frame(frame)
        return image

    def open(self) -> None:
        self.opens += 1

    def wait(self, timeout_ms: int):
        ok, frame = self.queue.try_wait_for_frame(timeout_ms)
        return frame if ok else None

    def close(self) -> None:
        pass

    def reset(self, timeout_s: float) -> None:
        self.resets += 1
        if self.resets <= self.fail_resets:
            raise CameraError("did not re-enumerate")


@pytest.fixture
def events():
    return []


def test_frames_are_copied_and_stamped_from_global_time(events):
    source = SoftwareSource()
    camera = RealSenseCamera("primary", source, on_event=events.append, stale_after_s=5.0)
    camera.start()
    try:
        stamp_ms = time.time() * 1000.0
        pushed = source.push(1, stamp_ms, value=77)
        frame = camera.wait_newer(0, 2.0)
        assert frame is not None
        assert frame.camera == "primary" and frame.seq == 1
        assert abs(frame.stamp_ns - stamp_ms * 1e6) < 1e3  # global time kept, in integer ns
        assert isinstance(frame.stamp_ns, int)
        assert frame.rgb.shape == (48, 64, 3) and frame.rgb.dtype == np.uint8
        assert np.array_equal(frame.rgb, pushed) and not frame.rgb.flags.writeable
        assert (frame.intrinsics.fx, frame.intrinsics.fy, frame.intrinsics.cx) == (50.0, 51.0, 32.0)
        assert frame.intrinsics.distortion_model == "plumb_bob"
        assert frame.intrinsics.distortion[0] == pytest.approx(0.1)
    finally:
        camera.stop()


def test_hardware_clock_frames_get_host_arrival_time():
    source = SoftwareSource()
    camera = RealSenseCamera("wrist", source, stale_after_s=5.0)
    camera.start()
    try:
        before = time.time_ns()
        source.push(1, 12.5, domain=rs.timestamp_domain.hardware_clock)
        frame = camera.wait_newer(0, 2.0)
        assert before <= frame.stamp_ns <= time.time_ns()
    finally:
        camera.stop()


def test_frame_number_gaps_count_drops_and_repeats_are_not_new():
    source = SoftwareSource()
    camera = RealSenseCamera("primary", source, stale_after_s=5.0)
    camera.start()
    try:
        now = time.time() * 1000
        for number in (1, 2, 5, 5, 6):
            source.push(number, now + number)
        assert wait_until(lambda: camera.latest() is not None and camera.latest().rgb[0, 0, 0] == 6)
        assert camera.drops == 2
        assert camera.latest().seq == 4  # 1, 2, 5, 6: the repeated 5 was not published again
    finally:
        camera.stop()


def test_stalled_stream_is_marked_stale_then_recovered(events):
    source = SoftwareSource(fail_resets=1)
    camera = RealSenseCamera("wrist", source, stale_after_s=0.05, backoff_s=(0.01,), on_event=events.append)
    camera.start()
    try:
        source.push(1, time.time() * 1000)
        assert camera.wait_newer(0, 2.0) is not None
        assert wait_until(lambda: camera.recoveries == 1)
        kinds = [e.kind for e in events]
        assert kinds[0] == "watchdog" and "no frame for 50 ms" in events[0].message
        assert source.resets == 2 and source.opens == 2  # start, then after the second (working) reset
        assert any("attempt 1 failed" in e.message for e in events)
        assert any("restarted after attempt 2" in e.message for e in events)
        assert camera.stale
        source.push(1, time.time() * 1000)  # numbering restarts after a reset
        assert camera.wait_newer(1, 2.0) is not None
        assert not camera.stale and events[-1].kind == "resume"
    finally:
        camera.stop()


def test_consumers_never_block_on_a_dead_stream():
    source = SoftwareSource()
    camera = RealSenseCamera("primary", source, stale_after_s=5.0)
    camera.start()
    try:
        start = time.perf_counter()
        for _ in range(1000):
            assert camera.latest() is None
        assert time.perf_counter() - start < 0.5
        assert camera.age_s is None
    finally:
        camera.stop()


def test_missing_serial_lists_what_is_connected():
    assert connected_serials() == []
    with pytest.raises(CameraError, match=r"RealSense 012345678 is not connected; connected serials: none"):
        PipelineSource("012345678", 640, 480, 30).open()


def test_stop_joins_the_reader_thread():
    source = SoftwareSource()
    camera = RealSenseCamera("primary", source, stale_after_s=5.0)
    camera.start()
    camera.stop()
    assert not any(t.name == "camera-primary" for t in threading.enumerate())
