"""Every arm state holds one feedback cycle's joints, stamped with that cycle's frames, and
never older ones than the state before it: frames lost, parts reordered within a cycle, and
other nodes' frames (a leader arm's 0x155-0x157 share the joint layout) in between."""

from __future__ import annotations

import threading
import time
import uuid
from dataclasses import dataclass

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.piper import codec
from drivers.piper.arm import PiperArm, state_on_status_frame
from drivers.piper.feedback_cycle import CycleAssembler

PERIOD_NS = 5_000_000
FRAME_NS = 130_000  # one 8-byte frame at 1 Mbit/s
T0_NS = 1_700_000_000_000_000_000
angles = st.floats(-1.2, 1.2, allow_nan=False).map(lambda a: round(a, 3))  # 0.001 deg steps survive


@dataclass(frozen=True)
class Cycle:
    index: int
    q: tuple[float, ...]
    parts: tuple[int, ...]  # joint frames (0, 1, 2 = 0x2A5..0x2A7) in the order sent; lost ones left out
    status_sent: bool  # the cycle's 0x2A1
    leader_after: tuple[int, ...]  # 0x155-0x157 parts a leader sends after this cycle's frames
    start_ns: int

    def part_ns(self, slot: int) -> int:
        return self.start_ns + (1 + slot) * FRAME_NS

    @property
    def whole(self) -> bool:
        return sorted(self.parts) == [0, 1, 2]

    @property
    def stamp_ns(self) -> int:
        return max(self.part_ns(slot) for slot in range(len(self.parts)))


@st.composite
def cycles(draw: st.DrawFn, max_size: int = 40) -> list[Cycle]:
    count = draw(st.integers(2, max_size))
    loss = draw(st.sampled_from([0.0, 0.1, 0.5]))
    out, start = [], T0_NS
    for index in range(count):
        order = draw(st.permutations([0, 1, 2]))
        kept = tuple(p for p in order if draw(st.floats(0, 1)) >= loss)
        out.append(Cycle(
            index, tuple(draw(angles) for _ in range(6)), kept, draw(st.booleans()) or index == 0,
            tuple(draw(st.lists(st.integers(0, 2), max_size=3))), start,
        ))
        start += PERIOD_NS + draw(st.integers(-1_000_000, 1_000_000))  # the arm's cycle jitter
    return out


def wire(stream: list[Cycle]) -> list[can.Message]:
    """The frames of the cycles as the bus carries them, with their reception stamps."""
    messages = []
    joints = [codec.encode_joints(np.array(c.q)) for c in stream]
    for c, data in zip(stream, joints):
        if c.status_sent:
            messages.append((c.start_ns, codec.ARM_STATUS, bytes(8)))
        for slot, part in enumerate(c.parts):
            messages.append((c.part_ns(slot), codec.JOINT_FEEDBACK_IDS[part], data[part]))
        for k, part in enumerate(c.leader_after):  # a leader commanding other angles
            other = codec.encode_joints(-np.array(c.q))[part]
            messages.append((c.part_ns(3 + k), codec.JOINT_TARGET_IDS[part], other))
    return [can.Message(timestamp=ns / 1e9, arbitration_id=i, data=d, is_extended_id=False) for ns, i, d in messages]


def expected_at_each_status(stream: list[Cycle]) -> list[Cycle]:
    """The newest whole cycle before each 0x2A1, once per cycle (what the state tap passes on)."""
    newest, passed, out = None, None, []
    for c in stream:
        if c.status_sent and newest is not None and newest is not passed:
            out.append(newest)
            passed = newest
        if c.whole:
            newest = c
    return out


def received_ns(stamp_ns: int) -> int:
    """A stamp as the driver reads it back from python-can's float seconds."""
    return int(stamp_ns / 1e9 * 1e9)


def assert_states_match(states: list, stream: list[Cycle]) -> None:
    expected = expected_at_each_status(stream)
    assert [s.stamp_ns for s in states] == [received_ns(c.stamp_ns) for c in expected]
    for state, cycle in zip(states, expected):
        np.testing.assert_allclose(state.q, cycle.q, atol=2e-5)  # 0.001 deg on the wire
    assert all(b.stamp_ns > a.stamp_ns for a, b in zip(states, states[1:]))


@settings(max_examples=300, deadline=None)
@given(cycles())
def test_assembler_yields_only_whole_cycles_in_order(stream: list[Cycle]) -> None:
    assembler = CycleAssembler(max_span_ns=2_500_000)
    readings = []
    for c in stream:
        for slot, part in enumerate(c.parts):
            reading = assembler.add(part, c.part_ns(slot), *c.q[2 * part:2 * part + 2])
            if reading is not None:
                readings.append(reading)
    whole = [c for c in stream if c.whole]
    assert [r.stamp_ns for r in readings] == [c.stamp_ns for c in whole]
    assert [r.values for r in readings] == [c.q for c in whole]


def test_assembler_discards_what_is_not_newer() -> None:
    assembler = CycleAssembler(max_span_ns=2_500_000)
    assert assembler.add(0, 10, 1.0, 2.0) is None
    assert assembler.add(1, 11, 3.0, 4.0) is None
    assert assembler.add(2, 12, 5.0, 6.0).values == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    for part in range(3):
        assert assembler.add(part, 5 + part, 0.0, 0.0) is None  # whole, but older than the last
    assert assembler.out_of_order == 1
    with pytest.raises(ValueError, match="max_span_ns"):
        CycleAssembler(0)


def _listen(channel: str, tap) -> PiperArm:  # type: ignore[no-untyped-def]
    """A listening PiperArm on `channel`, primed with one whole cycle at T0 - 1 s."""
    arm = PiperArm("virtual", channel, tap=tap)
    listening = threading.Thread(target=arm.listen, kwargs={"timeout": 5.0})
    listening.start()
    primer = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        while listening.is_alive():
            for part, data in enumerate(codec.encode_joints(np.zeros(6))):
                stamp = (T0_NS - 1_000_000_000) / 1e9 + part * 1e-4
                primer.send(can.Message(timestamp=stamp, arbitration_id=codec.JOINT_FEEDBACK_IDS[part],
                                        data=data, is_extended_id=False))
            time.sleep(0.01)
    finally:
        primer.shutdown()
    return arm


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cycles(max_size=25))
def test_driver_on_a_virtual_bus_passes_on_only_whole_cycles(stream: list[Cycle]) -> None:
    channel = f"cycles-{uuid.uuid4().hex}"
    states: list = []
    holder: dict[str, PiperArm] = {}
    arm = holder["arm"] = _listen(channel, state_on_status_frame(lambda: holder["arm"], states.append))
    sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        states.clear()
        before = arm.rx_frames
        frames = wire(stream)
        for message in frames:
            sender.send(message)
        deadline = time.monotonic() + 5.0
        while arm.rx_frames < before + len(frames) and time.monotonic() < deadline:
            time.sleep(0.002)
        assert arm.rx_frames >= before + len(frames)
    finally:
        sender.shutdown()
        arm.close()
    assert_states_match([s for s in states if s.stamp_ns >= T0_NS], stream)
    assert arm.commands_heard == sum(len(c.leader_after) for c in stream)
