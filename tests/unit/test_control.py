import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from control_cell import DT, HOME, TICK_NS, ControlCell, ramp
from runtime_fakes import FakeArm, arm_limits

from gta_app.runtime.control import ControlLoop
from gta_app.runtime.safety import SafetyFilter, SafetyLimits, Watchdogs
from gta_core.clock import wall_ns
from gta_core.messages import ActionChunk, ReasoningState, frozen_array

WIDE = SafetyLimits(lower=[-10] * 7, upper=[10] * 7, max_step=[10] * 7, max_velocity=[1e4] * 7)
NO_WATCHDOGS = Watchdogs(feedback_s=0, frame_s=0, reasoning_s=0, chunk_s=0)


def make_loop(arm, limits=WIDE, watchdogs=NO_WATCHDOGS, events=None, **kwargs):
    kwargs.setdefault("blend_s", 0.2)
    kwargs.setdefault("ease_in_s", 0.0)
    on_event = events.append if events is not None else None
    return ControlLoop(arm, SafetyFilter(limits, watchdogs), rate_hz=200, on_event=on_event, **kwargs)


def run_ticks(loop, start_ns, n):
    for i in range(n):
        loop.step(start_ns + i * TICK_NS)
    return start_ns + n * TICK_NS


def expected(chunk, t_ns):
    x = (t_ns - chunk.due_ns(0)) / (chunk.dt * 1e9)
    k = min(int(x), len(chunk.actions) - 2)
    return chunk.actions[k] + (x - k) * (chunk.actions[k + 1] - chunk.actions[k])


def test_executes_the_chunk_by_time_with_linear_interpolation():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    loop = make_loop(arm)
    t0 = 1_000_000_000_000
    chunk = ramp(t0 - 50_000_000)  # observed 50 ms ago
    loop.step(t0)
    loop.submit(chunk)
    run_ticks(loop, t0 + TICK_NS, 100)
    cmds = arm.command_array()
    assert np.allclose(cmds[0], HOME)
    for i in range(2, 100):  # after the one-tick start the target is exactly the interpolated chunk
        assert np.allclose(cmds[i], expected(chunk, t0 + i * TICK_NS), atol=1e-12), i
    stats = loop.stats()
    assert stats.chunks_started == 1 and stats.active_chunk.reasoning_version == 1
    assert stats.active_chunk.start_delay_ms == pytest.approx(55.0)  # observed 50 ms before t0, started a tick later


def test_hand_over_blends_without_a_jump_and_ends_on_the_new_chunk():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    loop = make_loop(arm, blend_s=0.2)
    t0 = 1_000_000_000_000
    old = ramp(t0, n=60)
    loop.step(t0)
    loop.submit(old)
    t = run_ticks(loop, t0 + TICK_NS, 60)
    offset = np.array([0.15, -0.1, 0.1, 0.05, -0.05, 0.1, 0.005])
    new = ramp(t - 40_000_000, start=HOME + offset, velocity=(-0.2, 0.1, 0.1, 0.0, 0.2, 0.0, 0.0), n=60, version=2)
    loop.submit(new)
    run_ticks(loop, t, 80)
    cmds = arm.command_array()
    steps = np.abs(np.diff(cmds, axis=0))
    chunk_speed = 0.3 * TICK_NS / 1e9  # fastest axis of either chunk per tick
    window = [t + i * TICK_NS for i in range(41)]
    gap = max(np.abs(expected(new, u) - expected(old, u)).max() for u in window)
    blend_speed = 1.5 * gap / 0.2 * TICK_NS / 1e9  # peak slope of a smoothstep crossfade
    assert steps.max() <= chunk_speed + blend_speed + 1e-9
    hand_over = 61
    assert np.abs(cmds[hand_over] - cmds[hand_over - 1]).max() <= chunk_speed + 1e-9  # no jump at the switch
    end = t + 79 * TICK_NS
    assert np.allclose(cmds[-1], expected(new, end), atol=1e-12)
    assert loop.stats().active_chunk.reasoning_version == 2 and not loop.stats().blending


def test_a_chunk_runs_its_execution_horizon_before_a_newer_one_replaces_it_but_a_new_epoch_at_once():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    epoch = [0]
    loop = make_loop(arm, execute_s=0.5, epoch=lambda: epoch[0])
    t = 1_000_000_000_000
    started = []  # (tick, version) of each chunk the loop started
    for i in range(300):  # a chunk every 0.1 s (20 ticks) for 1.5 s
        if i % 20 == 0:
            loop.submit(ramp(t, version=i // 20 + 1, epoch=epoch[0]))
        if i == 250:
            epoch[0] = 1  # the operator's guidance: its first chunk arrives at tick 260
        loop.step(t)
        version = loop.stats().active_chunk.reasoning_version if loop.stats().active_chunk else None
        if version is not None and (not started or started[-1][1] != version):
            started.append((i, version))
        t += TICK_NS
    # Started at once, then the newest pending chunk each time the running one has run 0.5 s;
    # the new epoch's first chunk as soon as it arrives.
    assert started == [(0, 1), (100, 6), (200, 11), (260, 14)]
    assert loop.stats().chunks_started == 4
    with pytest.raises(ValueError, match="execute_s"):
        make_loop(arm, execute_s=-0.1)


def test_chunks_of_an_older_epoch_or_entirely_past_are_not_started():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    epoch = [2]
    loop = make_loop(arm, epoch=lambda: epoch[0])
    t0 = 1_000_000_000_000
    loop.step(t0)
    loop.submit(ramp(t0, epoch=1))
    run_ticks(loop, t0 + TICK_NS, 10)
    assert loop.stats().chunks_skipped_epoch == 1 and loop.stats().chunks_started == 0
    loop.submit(ramp(t0 - 2_000_000_000, epoch=2))  # its last action was due 1 s ago
    run_ticks(loop, t0 + 11 * TICK_NS, 10)
    assert loop.stats().chunks_skipped_past == 1 and loop.stats().chunks_started == 0
    assert np.allclose(arm.command_array(), HOME)  # held all along
    epoch[0] = 3
    loop.submit(ramp(t0 + 21 * TICK_NS, epoch=3))
    loop.step(t0 + 22 * TICK_NS)
    epoch[0] = 2  # an epoch source that lags cannot let an older chunk back in
    loop.submit(ramp(t0 + 22 * TICK_NS, epoch=2))
    loop.step(t0 + 23 * TICK_NS)
    assert loop.stats().chunks_started == 1 and loop.stats().chunks_skipped_epoch == 2


def test_holds_when_starved_and_when_the_chunk_is_exhausted():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    loop = make_loop(arm)
    t0 = 1_000_000_000_000
    t = run_ticks(loop, t0, 20)
    assert np.allclose(arm.command_array(), HOME) and len(arm.commands) == 20
    chunk = ramp(t, n=10)  # lasts 0.3 s
    loop.submit(chunk)
    run_ticks(loop, t, 200)
    cmds = arm.command_array()
    assert np.allclose(cmds[-120:], chunk.actions[-1], atol=1e-12)  # holds the final target, still sending
    assert loop.stats().active_chunk is None and len(arm.commands) == 220


def test_start_eases_in_from_the_measured_pose():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    loop = make_loop(arm, ease_in_s=1.0)
    t0 = 1_000_000_000_000
    away = HOME + np.array([0.4, 0.3, -0.3, 0.2, 0.2, 0.2, 0.02])
    loop.step(t0)
    loop.submit(ramp(t0, start=away, velocity=np.zeros(7), n=100))
    run_ticks(loop, t0 + TICK_NS, 300)
    cmds = arm.command_array()
    assert np.allclose(cmds[0], HOME) and np.allclose(cmds[1], HOME)
    steps = np.abs(np.diff(cmds, axis=0))
    assert steps.max() <= 1.5 * 0.4 / 1.0 * TICK_NS / 1e9 + 1e-9
    assert np.allclose(cmds[202:], away)  # arrived after ease_in_s


def test_velocity_limit_is_applied_to_every_command():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    limits = arm_limits(0.5, 0.05)
    loop = make_loop(arm, limits=limits, blend_s=0.0)
    t0 = 1_000_000_000_000
    loop.step(t0)
    loop.submit(ramp(t0, velocity=(3, -3, 3, 3, 3, 3, 0.5), n=30))
    run_ticks(loop, t0 + TICK_NS, 100)
    steps = np.abs(np.diff(arm.command_array(), axis=0))
    assert steps[:, :6].max() <= 0.5 * 0.005 + 1e-12 and steps[:, 6].max() <= 0.05 * 0.005 + 1e-12
    assert loop.stats().clamped_ticks > 50


def test_non_finite_chunk_is_rejected_with_an_event_and_the_arm_holds():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    events = []
    loop = make_loop(arm, events=events)
    t0 = 1_000_000_000_000
    actions = np.array(ramp(t0).actions)
    actions[5, 2] = np.nan
    loop.step(t0)
    loop.submit(ActionChunk(t0, 4, 0, DT, frozen_array(actions)))
    run_ticks(loop, t0 + TICK_NS, 10)
    assert np.allclose(arm.command_array(), HOME)
    assert [(e.kind, e.message) for e in events] == [("fault", "chunk from reasoning v4 rejected: non-finite actions")]


def test_a_chunk_of_the_wrong_shape_is_rejected_with_an_event():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    events = []
    loop = make_loop(arm, events=events)
    t0 = 1_000_000_000_000
    loop.step(t0)
    loop.submit(ActionChunk(t0, 9, 0, DT, frozen_array(np.zeros((20, 10)))))  # ee6d, not converted
    run_ticks(loop, t0 + TICK_NS, 5)
    assert np.allclose(arm.command_array(), HOME) and loop.stats().chunks_rejected == 1
    assert events[0].message == "chunk from reasoning v9 rejected: chunk actions must be N x 7 with N >= 1, got shape (20, 10)"


def creeping_cell() -> ControlCell:
    """Every watchdog armed, every source fresh each tick and chunks creeping from home."""
    return ControlCell(WIDE, blend_s=0.2, reasoning_every=1, chunk_every=1, velocity=np.full(7, 0.01), start=HOME)


@pytest.mark.parametrize(
    ("source", "limit_s", "kind", "message"),
    [
        ("arm", 0.05, "watchdog", "arm feedback watchdog: arm feedback is {age} old (limit 50.0 ms)"),
        ("frame", 0.2, "watchdog", "frame watchdog: camera primary frame is {age} old (limit 200.0 ms)"),
        ("reasoning", 2.0, "watchdog",
         "reasoning watchdog: no reasoning published for {age} (limit 2000.0 ms): the reasoner is stalled"),
        ("chunk", 1.0, "watchdog", "chunk watchdog: newest action chunk is {age} old (limit 1000.0 ms)"),
    ],
)
def test_each_watchdog_trips_within_its_period_plus_a_tick_and_clears_only_with_go(source, limit_s, kind, message):
    cell = creeping_cell()
    for _ in range(20):
        cell.tick()
    last_fresh = cell.t - TICK_NS
    tripped_at = None
    while tripped_at is None and cell.t < last_fresh + 3e9:
        cell.tick(**{source: False})
        if cell.events:
            tripped_at = cell.t - TICK_NS
    assert tripped_at is not None
    assert tripped_at - last_fresh <= limit_s * 1e9 + TICK_NS
    age = f"{(tripped_at - last_fresh) / 1e6:.1f} ms"
    assert [(e.kind, e.message) for e in cell.events] == [(kind, message.format(age=age))]
    held = arm_last(cell)
    for _ in range(5):
        cell.tick(**{source: False})
    assert np.allclose(cell.arm.command_array()[-5:], held)
    assert cell.loop.stats().holding
    assert cell.loop.resume() is False and "resume refused" in cell.events[-1].message
    assert cell.loop.stats().hold_reasons == (message.format(age=age),)
    for _ in range(5):
        cell.tick()  # cause gone, but the trip stays latched until go
    assert np.allclose(cell.arm.command_array()[-5:], held)
    assert cell.loop.stats().hold_reasons == (message.format(age=age) + " (cleared: go resumes)",)
    assert cell.loop.resume() is True
    for _ in range(5):
        cell.tick()
    assert cell.events[-1].kind == "resume" and not cell.loop.stats().holding
    assert not np.allclose(cell.arm.command_array()[-1], held)  # moving again


def run_reasoner(cell, cycle_s, seconds, frame_age_s=0.3):
    """Tick the cell with a reasoner that publishes every `cycle_s`, its frame `frame_age_s` old when taken."""
    next_publish = cell.t + round(cycle_s * 1e9)
    end = cell.t + round(seconds * 1e9)
    while cell.t < end:
        if cell.t >= next_publish:
            cell.version += 1
            source = cell.t - round((cycle_s + frame_age_s) * 1e9)
            cell.cache.publish(ReasoningState(cell.version, 0, source, "", "", None, None), now_ns=cell.t)
            next_publish += round(cycle_s * 1e9)
        cell.tick(reasoning=False)


def test_a_healthy_reasoner_never_holds_the_arm_with_the_shipped_limit():
    cell = creeping_cell()
    cell.tick()
    run_reasoner(cell, cycle_s=1.6, seconds=12)  # its frames are up to 3.5 s old, but it publishes every 1.6 s
    assert cell.events == [] and not cell.loop.stats().holding


def test_a_reasoner_slower_than_the_limit_holds_once_naming_its_cycle_and_the_setting():
    cell = creeping_cell()
    cell.tick(reasoning=False)
    run_reasoner(cell, cycle_s=2.5, seconds=2.4)
    assert cell.events == []  # nothing published yet: not watched
    run_reasoner(cell, cycle_s=2.5, seconds=12)  # 2.5 s a cycle, from a frame 0.3 s old: 2.8 s each
    assert [(e.kind, e.message) for e in cell.events] == [("watchdog", (
        "reasoning watchdog: the reasoner takes 2800.0 ms a cycle, longer than watchdog.reasoning_s (2000.0 ms) "
        "allows; holding while it stays that slow: --set watchdog.reasoning_s=4.5 (or run the reasoner on a "
        "faster device, e.g. --set policy.reasoner_device=cuda:0)"))]
    assert cell.loop.stats().holding and cell.loop.resume() is False
    assert len(cell.loop.stats().hold_reasons) == 1


def test_a_reasoner_that_turns_slow_is_held_as_stalled_then_named_slow():
    cell = creeping_cell()
    cell.tick()
    run_reasoner(cell, cycle_s=3.0, seconds=10)
    assert [e.message.split(":")[1].split(",")[0] for e in cell.events] == [
        " no reasoning published for 2005.0 ms (limit 2000.0 ms)", " the reasoner takes 3300.0 ms a cycle"]
    assert cell.loop.stats().holding


def arm_last(cell):
    return cell.arm.command_array()[-1]


def test_arm_fault_trips_names_the_fault_and_blocks_resume_until_cleared():
    cell = creeping_cell()
    for _ in range(10):
        cell.tick()
    cell.arm.faults = ("arm status 7: collision",)
    cell.tick()
    assert [(e.kind, e.message) for e in cell.events] == [("fault", "arm fault: arm status 7: collision")]
    assert cell.loop.resume() is False
    cell.arm.faults = ()
    cell.tick()
    assert cell.loop.resume() is True


def test_operator_hold_and_resume_ease_in_from_the_measured_pose():
    cell = creeping_cell()
    for _ in range(40):
        cell.tick()
    cell.loop.hold("operator typed stop")
    for _ in range(10):
        cell.tick()
    held = arm_last(cell)
    assert np.allclose(cell.arm.command_array()[-9:], held)
    sagged = held[:6] - 0.01
    cell.arm.q = sagged  # the arm moved under the hold
    assert cell.loop.resume() is True
    cell.tick()
    assert np.allclose(arm_last(cell)[:6], sagged)  # first command after go is the measured pose
    assert [e.kind for e in cell.events] == ["hold", "resume"]
    assert cell.events[0].message == "holding: operator typed stop"


def test_thread_runs_at_rate_survives_a_failing_send_and_stop_leaves_the_arm_holding():
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    events = []
    loop = make_loop(arm, events=events)
    failing = [True]
    original = arm.command

    def flaky(q, g):
        original(q, g)
        if failing[0]:
            failing[0] = False
            raise OSError("Transmit buffer full")

    arm.command = flaky
    began = time.monotonic()
    loop.start()
    loop.submit(ramp(wall_ns(), n=30))
    time.sleep(0.5)
    loop.stop()
    elapsed = time.monotonic() - began
    n = len(arm.commands)
    stats = loop.stats()
    assert stats.ticks == n - 1 and n > 20  # the failed send was counted as an error, not a tick
    deadlines = stats.ticks + stats.missed_deadlines + stats.errors  # late ticks skip deadlines, never burst
    assert abs(deadlines - 200 * elapsed) <= 0.1 * 200 * elapsed + 3
    assert events[0].message == "control tick failed: OSError: Transmit buffer full"
    errors_us = stats.period_error_us
    assert list(errors_us) == ["p50", "p90", "p99", "max"]
    assert errors_us["p50"] <= errors_us["p90"] <= errors_us["p99"] <= errors_us["max"]
    time.sleep(0.05)
    assert len(arm.commands) == n  # thread ended
    loop.start()
    with pytest.raises(RuntimeError, match="control loop already started"):
        loop.start()
    loop.stop()


def test_refused_real_time_priority_is_reported_and_the_loop_runs_on(monkeypatch):
    import errno
    import os
    import sys

    def refuse(*args):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    arm = FakeArm(q=HOME[:6], gripper_m=HOME[6])
    events = []
    before = sys.getswitchinterval()
    loop = make_loop(arm, events=events, realtime_priority=20, gil_switch_interval_s=0.0005)
    loop.start()
    assert sys.getswitchinterval() == pytest.approx(0.0005)
    time.sleep(0.1)
    loop.stop()
    assert sys.getswitchinterval() == before
    assert len(arm.commands) > 5
    assert events[0].kind == "control" and events[0].message.startswith(
        "real-time priority 20 refused (Operation not permitted); running at normal priority"
    )


chunk_actions = arrays(np.float64, st.tuples(st.integers(1, 12), st.just(7)),
                       elements=st.floats(-4.0, 4.0) | st.sampled_from([np.nan, np.inf]))
operations = st.lists(
    st.one_of(
        st.tuples(st.just("chunk"), chunk_actions, st.integers(-3, 3), st.integers(-400, 100)),
        st.tuples(st.just("hold")),
        st.tuples(st.just("go")),
        st.tuples(st.just("ticks"), st.integers(1, 40)),
    ),
    max_size=25,
)


@settings(max_examples=60, deadline=None)
@given(ops=operations, start=arrays(np.float64, 7, elements=st.floats(0.0, 1.0)))
def test_every_command_is_within_limits_and_one_step_of_the_last_whatever_arrives(ops, start):
    limits = arm_limits()
    pose = limits.lower + start * (limits.upper - limits.lower)
    arm = FakeArm(q=pose[:6], gripper_m=pose[6])
    arm.follow = True  # resume eases in from the measured pose: here, where the commands took it
    loop = make_loop(arm, limits=limits, blend_s=0.1, ease_in_s=0.2)
    bound = np.minimum(limits.max_step, limits.max_velocity * 0.005) + 1e-12
    t = 1_000_000_000_000
    for op in [*ops, ("ticks", 40)]:
        if op[0] == "chunk":
            _, actions, epoch, offset_ms = op
            loop.submit(ActionChunk(t + offset_ms * 1_000_000, 1, epoch, DT, frozen_array(actions)))
        elif op[0] == "hold":
            loop.hold("operator typed stop")
        elif op[0] == "go":
            loop.resume()
        t = run_ticks(loop, t, op[1] if op[0] == "ticks" else 1)
    cmds = arm.command_array()
    assert np.all(np.isfinite(cmds))
    assert np.all(cmds >= limits.lower - 1e-12) and np.all(cmds <= limits.upper + 1e-12)
    assert np.all(np.abs(np.diff(np.vstack([pose, cmds]), axis=0)) <= bound)
