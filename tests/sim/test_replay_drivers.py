"""Replayed cameras and arm keep recorded timing, loop, stay in sync, and follow commands."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.base import Arm, Camera
from gta_app.recording.replay import ReplayArm, ReplayCamera, ReplayClock
from gta_app.recording.writer import Recorder
from gta_core.messages import Frame
from recording_samples import INTRINSICS, SampleCamera, arm_state, textured_image

T0 = 1_765_000_000_000_000_000
FRAME_NS = 50_000_000  # 20 FPS
STATE_NS = 10_000_000  # 100 Hz
N_FRAMES = 8


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("replay") / "episode.mcap"
    with Recorder(path, {"task": "replay"}) as recorder:
        recorder.record_calibration(SampleCamera("primary", INTRINSICS, "base", np.eye(4)), T0)
        for i in range(N_FRAMES):
            recorder.record_frame(Frame("primary", T0 + i * FRAME_NS, i + 1, textured_image(48, 64, i)))
        for i in range(N_FRAMES * FRAME_NS // STATE_NS):
            recorder.record_state(arm_state(T0 + i * STATE_NS, np.full(6, i * 0.01), 0.01))
    return path


def collect(camera: ReplayCamera, count: int, timeout: float = 3.0) -> list[tuple[Frame, float]]:
    frames: list[tuple[Frame, float]] = []
    seq = 0
    deadline = time.monotonic() + timeout
    while len(frames) < count and time.monotonic() < deadline:
        frame = camera.wait_newer(seq, 0.5)
        if frame is not None:
            frames.append((frame, time.monotonic()))
            seq = frame.seq
    return frames


def test_frames_keep_recorded_timing_scaled_by_speed_on_a_fresh_clock(recording):
    camera = ReplayCamera(recording, "primary", speed=2.0)
    assert isinstance(camera, Camera) and camera.latest() is None
    started_ns = time.time_ns()
    camera.start()
    try:
        frames = collect(camera, N_FRAMES)
    finally:
        camera.stop()
    assert [f.seq for f, _ in frames] == list(range(1, N_FRAMES + 1))
    stamps = [f.stamp_ns for f, _ in frames]
    assert all(b - a == FRAME_NS // 2 for a, b in zip(stamps, stamps[1:]))  # exactly half the recorded interval
    assert abs(stamps[0] - started_ns) < 200_000_000  # shifted onto the current wall clock
    assert [camera.recorded_stamp_ns(f) for f, _ in frames] == [T0 + i * FRAME_NS for i in range(N_FRAMES)]
    wall = frames[-1][1] - frames[0][1]
    assert (N_FRAMES - 1) * FRAME_NS / 2e9 - 0.03 < wall < (N_FRAMES - 1) * FRAME_NS / 2e9 + 0.3
    first = frames[0][0]
    assert first.intrinsics == INTRINSICS and first.rgb.shape == (48, 64, 3) and first.camera == "primary"
    assert camera.finished.is_set() and camera.error is None


def test_loop_repeats_the_recording_with_growing_seq_and_stamps(recording):
    camera = ReplayCamera(recording, "primary", speed=4.0, loop=True)
    camera.start()
    try:
        frames = [f for f, _ in collect(camera, 2 * N_FRAMES + 3)]
    finally:
        camera.stop()
    assert len(frames) == 2 * N_FRAMES + 3
    stamps = [f.stamp_ns for f in frames]
    assert all(b - a == FRAME_NS // 4 for a, b in zip(stamps, stamps[1:]))  # the loop seam keeps the pace
    recorded = [camera.recorded_stamp_ns(f) for f in frames]
    assert recorded[N_FRAMES] == recorded[2 * N_FRAMES] == T0
    assert np.array_equal(frames[1].rgb, frames[N_FRAMES + 1].rgb)


def test_missing_camera_is_a_clear_error(recording):
    with pytest.raises(ValueError, match="no frames on /camera/wrist/image"):
        ReplayCamera(recording, "wrist").start()


def test_arm_serves_recorded_states_in_sync_with_the_cameras_and_keeps_commands(recording):
    clock = ReplayClock(speed=2.0)
    camera = ReplayCamera(recording, "primary", clock=clock)
    arm = ReplayArm(recording, clock=clock)
    assert isinstance(arm, Arm) and arm.state() is None
    camera.start()
    arm.connect()
    try:
        frame = camera.wait_newer(2, 2.0)  # the third frame: recorded at T0 + 100 ms
        before = clock.now_ns()
        state = arm.state()
        after = clock.now_ns()
    finally:
        camera.stop()
    # Both serve the recording instant the shared clock says is due: the frame is not early,
    # and the state is the newest one recorded by then.
    assert camera.recorded_stamp_ns(frame) == T0 + 2 * FRAME_NS <= before
    state_recorded_ns = T0 + round(state.q[0] / 0.01) * STATE_NS
    assert before - STATE_NS < state_recorded_ns <= after
    assert state.stamp_ns == clock.wall_ns_for(state_recorded_ns)
    assert frame.stamp_ns == clock.wall_ns_for(T0 + 2 * FRAME_NS)
    arm.command(np.full(6, 0.2), 0.03)
    arm.hold()
    commands = arm.commands
    assert len(commands) == 2 and np.array_equal(commands[0].q, np.full(6, 0.2)) and commands[0].gripper_m == 0.03
    assert commands[1].q[0] == pytest.approx(arm.state().q[0], abs=0.05)
    with pytest.raises(ValueError, match="6 finite joint angles"):
        arm.command(np.array([0.0, np.nan, 0, 0, 0, 0]), 0.0)
    with pytest.raises(ValueError, match="conflicts"):
        ReplayArm(recording, speed=3.0, clock=clock)


def test_follow_mode_moves_toward_commands_with_a_speed_limit_and_converges(recording):
    arm = ReplayArm(recording, follow_commands=True, max_joint_speed=1.0, lag_s=0.02)
    arm.connect()
    start = arm.state()
    np.testing.assert_allclose(start.q, np.zeros(6), atol=1e-12)  # the first recorded state
    target = np.array([0.3, 0.5, -0.2, 0.1, -0.1, 0.4])
    arm.command(target, 0.05)
    t_command = time.monotonic()
    time.sleep(0.1)
    midway = arm.state()
    elapsed = time.monotonic() - t_command
    assert np.all(np.abs(midway.q) <= 1.0 * elapsed + 1e-3)  # never faster than the joint limit
    assert np.abs(midway.q[1]) > 0.05  # but moving toward the target
    time.sleep(0.8)
    final = arm.state()
    np.testing.assert_allclose(final.q, target, atol=1e-3)
    assert final.gripper_m == pytest.approx(0.05, abs=1e-3)
