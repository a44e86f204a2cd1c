"""Listening to a leader arm: command frames -> JointCommands, and a host that never transmits."""

from __future__ import annotations

import math
import threading
import time
import uuid

import can
import numpy as np
import pytest
from can_witness import Witness
from piper_sdk.piper_msgs.msg_v2 import PiperMessage
from piper_sdk.protocol.protocol_v2.piper_protocol_v2 import C_PiperParserV2

from drivers.piper import codec
from drivers.piper.arm import PiperArm, PiperConnectionError
from drivers.piper.leader import LeaderDecoder, LeaderSilentError, PiperLeader
from drivers.piper.sim import SimPiper
from gta_core.messages import CanFrame, JointCommand

# One leader control cycle as it appears on the wire: J1 1 deg, J2 -1 deg (the vendor's
# vector), J3 100 deg, J4 -100 deg, J5 0, J6 30 deg; gripper 50 mm, 1 N*m, enabled.
CYCLE = (
    (0x151, "01 01 64 00 00 00 00 00"),
    (0x155, "00 00 03 e8 ff ff fc 18"),
    (0x156, "00 01 86 a0 ff fe 79 60"),
    (0x157, "00 00 00 00 00 00 75 30"),
    (0x159, "00 00 c3 50 03 e8 01 00"),
)
CYCLE_DEG = (1.0, -1.0, 100.0, -100.0, 0.0, 30.0)
CYCLE_GRIPPER_M = 0.05


def frames(cycle=CYCLE) -> list[tuple[int, bytes]]:
    return [(can_id, bytes.fromhex(text)) for can_id, text in cycle]


def test_a_wire_cycle_decodes_to_radians_and_metres_as_the_vendor_sdk_reads_it() -> None:
    decoder = LeaderDecoder()
    results = [decoder.feed(1_000 + i, can_id, data) for i, (can_id, data) in enumerate(frames())]
    assert results[:-1] == [None] * 4
    command = results[-1]
    assert isinstance(command, JointCommand)
    np.testing.assert_allclose(command.q, np.radians(CYCLE_DEG), rtol=0, atol=1e-12)
    assert command.gripper_m == pytest.approx(CYCLE_GRIPPER_M, abs=1e-12)
    assert command.stamp_ns == 1_004  # the newest frame of the cycle
    assert decoder.mode == codec.MotionCtrl2(1, 1, 100, 0, 0, 0)
    # The vendor's parser reads the same bytes as the same 0.001 deg / 0.001 mm integers.
    sdk, msg = C_PiperParserV2(), PiperMessage()
    for can_id, data in frames()[1:4]:
        assert sdk.DecodeMessage(can.Message(arbitration_id=can_id, data=data), msg)
    ctrl = msg.arm_joint_ctrl
    sdk_mdeg = (ctrl.joint_1, ctrl.joint_2, ctrl.joint_3, ctrl.joint_4, ctrl.joint_5, ctrl.joint_6)
    np.testing.assert_allclose(np.degrees(command.q) * 1000.0, sdk_mdeg, atol=1e-6)
    assert sdk.DecodeMessage(can.Message(arbitration_id=0x159, data=frames()[4][1]), msg)
    assert msg.arm_gripper_ctrl.grippers_angle == round(command.gripper_m * 1e6)


def test_a_command_needs_every_joint_frame_and_the_gripper_in_any_order() -> None:
    decoder = LeaderDecoder()
    j12, j34, j56, grip = (data for can_id, data in frames()[1:])
    assert decoder.feed(1, 0x159, grip) is None
    assert decoder.feed(2, 0x157, j56) is None
    assert decoder.feed(3, 0x157, j56) is None  # a repeat completes nothing
    assert decoder.feed(4, 0x155, j12) is None
    command = decoder.feed(5, 0x156, j34)
    assert command is not None and command.stamp_ns == 5
    # The next command needs a whole new set again.
    assert decoder.feed(6, 0x155, codec.encode_joint_pair(0.5, 0.25)) is None
    assert decoder.feed(7, 0x156, j34) is None
    assert decoder.feed(8, 0x157, j56) is None
    second = decoder.feed(9, 0x159, codec.encode_gripper_command(0.02, 1.0))
    assert second is not None
    np.testing.assert_allclose(second.q[:2], [0.5, 0.25], atol=1e-5)
    assert second.gripper_m == pytest.approx(0.02)


def test_feedback_unknown_and_malformed_frames_never_make_commands() -> None:
    decoder = LeaderDecoder()
    j12, j34, j56, grip = (data for can_id, data in frames()[1:])
    # A follower's joint feedback shares the layout of 0x155-0x157 but is not a command.
    for can_id in (0x2A5, 0x2A6, 0x2A7, 0x2A8, 0x123):
        assert decoder.feed(1, can_id, j12) is None
    assert decoder.feed(2, 0x155, b"\x00\x01") is None
    assert decoder.malformed_frames == 1
    assert decoder.feed(3, 0x156, j34) is None
    assert decoder.feed(4, 0x157, j56) is None
    assert decoder.feed(5, 0x159, grip) is None  # 0x155 never arrived intact
    assert decoder.feed(6, 0x155, j12) is not None


def test_the_listener_hears_a_leader_stream_through_its_tap_and_sends_nothing() -> None:
    channel = f"leader-{uuid.uuid4().hex}"
    witness = Witness(channel)
    leader_arm = can.Bus(interface="virtual", channel=channel)
    tapped: list[CanFrame] = []
    commands: list[JointCommand] = []
    listener = PiperLeader("virtual", channel, tap=tapped.append, on_command=commands.append)
    sent = 0

    def stream(q: np.ndarray, gripper_m: float) -> None:
        nonlocal sent
        cycle = [(0x151, codec.encode_motion_ctrl_2(80)),
                 *zip(codec.JOINT_TARGET_IDS, codec.encode_joints(q)),
                 (0x159, codec.encode_gripper_command(gripper_m, 1.0))]
        for can_id, data in cycle:
            leader_arm.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            sent += 1

    def hold_until_heard() -> None:  # a leader streams all the time, heard or not
        while listener.latest() is None:
            stream(np.zeros(6), 0.0)
            time.sleep(0.01)

    try:
        with pytest.raises(LeaderSilentError, match=rf"no leader arm commands .* on virtual:{channel}.*0x470 0xFA"):
            listener.start(timeout=0.2)
        holder = threading.Thread(target=hold_until_heard)
        holder.start()
        listener.start(timeout=2.0)  # the failed start left nothing open
        holder.join()
        targets = [np.radians([10.0 * k, 5.0, -20.0, 0.0, 15.0, -3.0]) for k in range(1, 6)]
        for k, q in enumerate(targets, start=1):
            stream(q, 0.01 * k)
        deadline = time.monotonic() + 2.0
        while not (commands and commands[-1].gripper_m > 0.045) and time.monotonic() < deadline:
            time.sleep(0.01)
        heard = commands[-len(targets):]
        for k, (command, q) in enumerate(zip(heard, targets, strict=True), start=1):
            np.testing.assert_allclose(command.q, q, atol=math.radians(0.001))
            assert command.gripper_m == pytest.approx(0.01 * k, abs=1e-6)
        assert [c.stamp_ns for c in commands] == sorted(c.stamp_ns for c in commands)
        assert listener.latest() == commands[-1] and listener.commands == len(commands)
        assert listener.mode() is not None and listener.mode().speed_percent == 80
    finally:
        listener.close()
        leader_arm.shutdown()
        time.sleep(0.1)
        witness.close()
    # Everything on the bus came from the leader: the listener transmitted nothing ...
    assert len(witness.frames) == sent
    # ... and its tap saw every frame from the moment it listened, as received.
    assert len(tapped) >= 5 * len(targets) and all(f.direction == "rx" for f in tapped)
    tail = witness.frames[-len(tapped):]
    assert [(f.arbitration_id, f.data) for f in tapped] == [(m.arbitration_id, bytes(m.data)) for m in tail]


def test_a_listen_only_follower_reads_feedback_and_refuses_to_transmit() -> None:
    channel = f"follower-{uuid.uuid4().hex}"
    q0 = np.array([0.1, 0.8, -0.7, 0.0, 0.3, 0.0])
    with SimPiper(channel, q0=q0) as firmware:
        witness = Witness(channel)
        arm = PiperArm("virtual", channel)
        try:
            arm.listen(timeout=2.0)
            state = arm.state()
            assert state is not None
            # Unpowered, joints 2 and 3 sag: what is heard is where the firmware really is.
            time.sleep(0.05)
            truth, _ = firmware.true_state()
            np.testing.assert_allclose(arm.state().q, truth, atol=0.02)
            assert arm.state().q[0] == pytest.approx(q0[0], abs=1e-5)
            with pytest.raises(RuntimeError, match="listening only"):
                arm.command(q0, 0.0)
            with pytest.raises(RuntimeError, match="listening only"):
                arm.hold()
        finally:
            arm.close()
            witness.close()
        assert firmware.frames_received == 0
        assert all(m.arbitration_id >= 0x200 for m in witness.frames)  # feedback only, no command ids
    silent = PiperArm("virtual", f"nobody-{uuid.uuid4().hex}")
    with pytest.raises(PiperConnectionError, match="no joint feedback .* within 0.2 s"):
        silent.listen(timeout=0.2)
