"""Piper codec: vendor vectors, wire round trips over full ranges, and AgileX's parser as a referee."""

from __future__ import annotations

import enum
import math
import struct

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from piper_sdk.piper_msgs.msg_v2 import (
    ArmMsgMasterSlaveModeConfig,
    ArmMsgMotionCtrl_1,
    ArmMsgMotorEnableDisableConfig,
    ArmMsgSearchMotorMaxAngleSpdAccLimit,
    ArmMsgType,
    PiperMessage,
)
from piper_sdk.protocol.protocol_v2.piper_protocol_v2 import C_PiperParserV2

from drivers.piper import codec

I32 = st.integers(-(2**31), 2**31 - 1)
I16 = st.integers(-(2**15), 2**15 - 1)
U16 = st.integers(0, 2**16 - 1)
I8 = st.integers(-128, 127)
U8 = st.integers(0, 255)
SDK = C_PiperParserV2()


def sdk_decode(can_id: int, data: bytes, msg: PiperMessage | None = None) -> PiperMessage:
    msg = PiperMessage() if msg is None else msg
    assert SDK.DecodeMessage(can.Message(arbitration_id=can_id, data=data), msg)
    return msg


def sdk_encode(msg: PiperMessage) -> tuple[int, bytes]:
    frame = can.Message()
    assert SDK.EncodeMessage(msg, frame)
    return frame.arbitration_id, bytes(frame.data)


def as_int(value: object) -> int:
    return value.value if isinstance(value, enum.Enum) else int(value)  # type: ignore[arg-type]


# ---------------------------------------------------------------- vendor vectors


def test_known_good_vectors_from_the_vendor_encoder() -> None:
    assert codec.encode_joint_pair(1000 * codec.RAD_PER_MDEG, -1000 * codec.RAD_PER_MDEG) == bytes.fromhex(
        "000003e8fffffc18"
    )
    assert codec.encode_motion_ctrl_2(100, codec.MOVE_J, codec.CTRL_MODE_CAN, 0) == bytes.fromhex(
        "0101640000000000"
    )
    assert codec.encode_gripper_command(0.05, 1.0, codec.GRIPPER_ENABLE, 0) == bytes.fromhex("0000c35003e80100")
    assert codec.encode_motor_enable(codec.ALL_MOTORS, True) == bytes.fromhex("0702000000000000")


def test_joint_vector_decodes_to_radians() -> None:
    value = codec.decode_frame(0x155, bytes.fromhex("000003e8fffffc18"))
    assert value == codec.JointPair(0, math.radians(1.0), math.radians(-1.0))


# ---------------------------------------------------------------- round trips over wire ranges


@given(a=I32, b=I32, index=st.integers(0, 2))
def test_joint_frames_round_trip(a: int, b: int, index: int) -> None:
    data = struct.pack(">ii", a, b)
    for ids in (codec.JOINT_FEEDBACK_IDS, codec.JOINT_TARGET_IDS):
        value = codec.decode_frame(ids[index], data)
        assert isinstance(value, codec.JointPair) and value.pair == index
        assert codec.encode_joint_pair(value.first_rad, value.second_rad) == data


@given(a=I32, b=I32, part=st.integers(0, 2))
def test_pose_frames_round_trip(a: int, b: int, part: int) -> None:
    data = struct.pack(">ii", a, b)
    for ids in (codec.END_POSE_IDS, codec.POSE_TARGET_IDS):
        value = codec.decode_frame(ids[part], data)
        assert isinstance(value, codec.PosePair) and value.part == part
        assert codec.encode_pose_pair(part, value.first, value.second) == data


@given(fields=st.tuples(*[U8] * 8))
def test_arm_status_round_trip(fields: tuple[int, ...]) -> None:
    value = codec.decode_frame(codec.ARM_STATUS, bytes(fields))
    assert isinstance(value, codec.ArmStatus)
    assert codec.encode_arm_status(value) == bytes(fields)


@given(stroke=I32, effort=I16, status=U8)
def test_gripper_feedback_round_trip(stroke: int, effort: int, status: int) -> None:
    data = struct.pack(">ihBx", stroke, effort, status)
    value = codec.decode_frame(codec.GRIPPER_FEEDBACK, data)
    assert isinstance(value, codec.GripperFeedback)
    assert value.enabled == bool(status & 0x40) and value.fault_bits == status & 0x3F
    assert codec.encode_gripper_feedback(value.stroke_m, value.effort_nm, value.status) == data


@given(speed=I16, current=I16, pos=I32, joint=st.integers(1, 6))
def test_motor_high_speed_round_trip(speed: int, current: int, pos: int, joint: int) -> None:
    data = struct.pack(">hhi", speed, current, pos)
    value = codec.decode_frame(0x250 + joint, data)
    assert isinstance(value, codec.MotorHighSpeed) and value.joint == joint
    assert codec.encode_motor_high_speed(value.speed_rad_s, value.current_a, value.position_raw) == data


@given(volt=U16, driver=I16, motor=I8, status=U8, bus=U16, joint=st.integers(1, 6))
def test_motor_low_speed_round_trip(volt: int, driver: int, motor: int, status: int, bus: int, joint: int) -> None:
    data = struct.pack(">HhbBH", volt, driver, motor, status, bus)
    value = codec.decode_frame(0x260 + joint, data)
    assert isinstance(value, codec.MotorLowSpeed) and value.joint == joint
    assert value.enabled == bool(status & 0x40)
    assert codec.encode_motor_low_speed(
        value.voltage_v, value.driver_temp_c, value.motor_temp_c, value.status, value.bus_current_a
    ) == data


@given(motor=U8, hi=I16, lo=I16, speed=U16)
def test_motor_limits_round_trip(motor: int, hi: int, lo: int, speed: int) -> None:
    data = struct.pack(">BhhHx", motor, hi, lo, speed)
    value = codec.decode_frame(codec.MOTOR_LIMITS_REPLY, data)
    assert isinstance(value, codec.MotorLimits)
    assert codec.encode_motor_limits(value.motor, value.max_angle_rad, value.min_angle_rad, value.max_speed_rad_s) == data


def test_motor_limit_speed_unit_is_configurable() -> None:
    data = codec.encode_motor_limits(1, 1.0, -1.0, 3.0)
    assert codec.decode_motor_limits(data).max_speed_rad_s == pytest.approx(3.0)
    assert codec.decode_motor_limits(data, speed_unit_rad_s=0.001).max_speed_rad_s == pytest.approx(0.3)


@given(stroke=I32, effort=st.integers(0, 5000), code=st.integers(0, 3), zero=st.sampled_from([0, 0xAE]))
def test_gripper_command_round_trip(stroke: int, effort: int, code: int, zero: int) -> None:
    data = struct.pack(">iHBB", stroke, effort, code, zero)
    value = codec.decode_frame(codec.GRIPPER_COMMAND, data)
    assert isinstance(value, codec.GripperCommand)
    assert codec.encode_gripper_command(value.stroke_m, value.effort_nm, value.code, value.set_zero) == data


@given(ctrl=U8, move=st.integers(0, 5), speed=st.integers(0, 100), mit=st.sampled_from([0, 0xAD]), dwell=U8, mount=U8)
def test_motion_ctrl_2_round_trip(ctrl: int, move: int, speed: int, mit: int, dwell: int, mount: int) -> None:
    data = codec.encode_motion_ctrl_2(speed, move, ctrl, mit, dwell, mount)
    assert codec.decode_frame(codec.MOTION_CTRL_2, data) == codec.MotionCtrl2(ctrl, move, speed, mit, dwell, mount)
    assert data[6:] == b"\x00\x00"


def test_small_commands_round_trip() -> None:
    for stop in (0, 1, 2):
        assert codec.decode_frame(0x150, codec.encode_motion_ctrl_1(stop, 3, 4)) == codec.MotionCtrl1(stop, 3, 4)
    for motor in range(1, 8):
        for enable in (True, False):
            assert codec.decode_frame(0x471, codec.encode_motor_enable(motor, enable)) == codec.MotorEnable(motor, enable)
    assert codec.decode_frame(0x472, codec.encode_motor_query(3, 2)) == codec.MotorQuery(3, 2)
    assert codec.decode_frame(0x470, codec.encode_leader_follower(0xFC)) == codec.LeaderFollower(0xFC)
    assert codec.decode_frame(0x476, codec.encode_instruction_ack(0x71, 1)) == codec.InstructionAck(0x71, 1)
    assert codec.decode_frame(0x4AF, b"S-V1.6-3") == codec.FirmwareChunk(b"S-V1.6-3")


def test_every_frame_is_dlc_8() -> None:
    frames = [
        codec.encode_arm_status(codec.ArmStatus(1, 0, 1, 0, 0, 0, 0, 0)),
        codec.encode_pose_pair(1, 0.1, 0.2), codec.encode_joint_pair(0.1, 0.2),
        codec.encode_gripper_feedback(0.01, 0.5, 0x40), codec.encode_motor_high_speed(0.1, 0.2, 3),
        codec.encode_motor_low_speed(24.0, 30, 30, 0x40, 0.1), codec.encode_motor_limits(1, 1.0, -1.0, 3.0),
        codec.encode_instruction_ack(1), codec.encode_motion_ctrl_1(1), codec.encode_motion_ctrl_2(50),
        codec.encode_gripper_command(0.01, 1.0), codec.encode_leader_follower(0xFA),
        codec.encode_motor_enable(1, True), codec.encode_motor_query(1), codec.FIRMWARE_QUERY,
    ]
    assert all(len(f) == 8 for f in frames)


# ---------------------------------------------------------------- bad input


def test_unknown_id_decodes_to_none() -> None:
    assert codec.decode_frame(0x123, bytes(8)) is None


@pytest.mark.parametrize("can_id", sorted(codec.KNOWN_IDS - {codec.FIRMWARE}))
def test_short_frame_raises_malformed_with_id(can_id: int) -> None:
    with pytest.raises(codec.MalformedFrame) as info:
        codec.decode_frame(can_id, b"")
    assert info.value.arbitration_id == can_id and f"0x{can_id:03X}" in str(info.value)


def test_bad_enable_flag_is_malformed() -> None:
    with pytest.raises(codec.MalformedFrame, match="enable flag"):
        codec.decode_frame(0x471, bytes([7, 5, 0, 0, 0, 0, 0, 0]))


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: codec.encode_motion_ctrl_2(101), "speed percent"),
        (lambda: codec.encode_motion_ctrl_2(-1), "speed percent"),
        (lambda: codec.encode_gripper_command(0.01, 5.001), "gripper effort"),
        (lambda: codec.encode_gripper_command(0.01, -0.1), "gripper effort"),
        (lambda: codec.encode_joint_pair(float("nan"), 0.0), "joint angles"),
        (lambda: codec.encode_joints([0.0, 0.0, float("inf"), 0.0, 0.0, 0.0]), "joint angles"),
        (lambda: codec.encode_motor_high_speed(40.0, 0.0, 0), "motor speed"),
        (lambda: codec.encode_arm_status(codec.ArmStatus(256, 0, 0, 0, 0, 0, 0, 0)), "arm status"),
        (lambda: codec.encode_pose_pair(0, 3000.0, 0.0), "pose part 0"),
        (lambda: codec.encode_joint_pair(1e6, 0.0), "joint angle"),
        (lambda: codec.encode_motor_enable(0, True), "motor"),
        (lambda: codec.encode_motion_ctrl_1(3), "stop code"),
        (lambda: codec.encode_leader_follower(0x01), "role"),
        (lambda: codec.encode_joints([0.0] * 5), "6 joint"),
    ],
)
def test_out_of_range_values_are_rejected_by_name(call, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=message):
        call()


# ---------------------------------------------------------------- AgileX's parser as referee


@settings(max_examples=50)
@given(a=I32, b=I32, c=I32, d=I32, e=I32, f=I32)
def test_sdk_reads_our_joint_and_pose_frames(a: int, b: int, c: int, d: int, e: int, f: int) -> None:
    rad = codec.RAD_PER_MDEG
    frames = codec.encode_joints([a * rad, b * rad, c * rad, d * rad, e * rad, f * rad])
    msg = PiperMessage()
    for can_id, data in zip(codec.JOINT_FEEDBACK_IDS, frames):
        sdk_decode(can_id, data, msg)
    joints = msg.arm_joint_feedback
    assert (joints.joint_1, joints.joint_2, joints.joint_3, joints.joint_4, joints.joint_5, joints.joint_6) == (a, b, c, d, e, f)
    for can_id, data in zip(codec.JOINT_TARGET_IDS, frames):
        sdk_decode(can_id, data, msg)
    ctrl = msg.arm_joint_ctrl
    assert (ctrl.joint_1, ctrl.joint_2, ctrl.joint_3, ctrl.joint_4, ctrl.joint_5, ctrl.joint_6) == (a, b, c, d, e, f)
    um = codec.M_PER_UM
    for part, (first, second) in enumerate(((a * um, b * um), (c * um, d * rad), (e * rad, f * rad))):
        sdk_decode(codec.END_POSE_IDS[part], codec.encode_pose_pair(part, first, second), msg)
    pose = msg.arm_end_pose
    assert (pose.X_axis, pose.Y_axis, pose.Z_axis, pose.RX_axis, pose.RY_axis, pose.RZ_axis) == (a, b, c, d, e, f)


@given(fields=st.tuples(st.sampled_from([0, 1, 2]), st.integers(0, 15), st.integers(0, 5), st.integers(0, 7),
                        st.integers(0, 1), U8, st.integers(0, 63), st.integers(0, 63)))
def test_sdk_reads_our_arm_status(fields: tuple[int, ...]) -> None:
    status = codec.ArmStatus(*fields)
    msg = sdk_decode(codec.ARM_STATUS, codec.encode_arm_status(status)).arm_status_msgs
    assert (as_int(msg.ctrl_mode), as_int(msg.arm_status), as_int(msg.mode_feed), as_int(msg.teach_status),
            as_int(msg.motion_status), msg.trajectory_num) == fields[:6]
    errors = msg.err_status
    for j in range(6):
        assert getattr(errors, f"joint_{j + 1}_angle_limit") == bool(status.angle_limit_flags >> j & 1)
        assert getattr(errors, f"communication_status_joint_{j + 1}") == bool(status.comm_error_flags >> j & 1)


@given(stroke=I32, effort=I16, status=U8, speed=I16, current=I16, pos=I32, volt=U16, temp=I16, mtemp=I8, bus=U16)
def test_sdk_reads_our_gripper_and_motor_frames(
    stroke: int, effort: int, status: int, speed: int, current: int, pos: int, volt: int, temp: int, mtemp: int, bus: int
) -> None:
    g = sdk_decode(0x2A8, codec.encode_gripper_feedback(stroke * 1e-6, effort * 1e-3, status)).gripper_feedback
    assert (g.grippers_angle, g.grippers_effort, g.status_code) == (stroke, effort, status)
    h = sdk_decode(0x253, codec.encode_motor_high_speed(speed * 1e-3, current * 1e-3, pos)).arm_high_spd_feedback_3
    assert (h.motor_speed, h.current, h.pos) == (speed, current, pos)
    low = sdk_decode(0x265, codec.encode_motor_low_speed(volt * 0.1, temp, mtemp, status, bus * 1e-3)).arm_low_spd_feedback_5
    assert (low.vol, low.foc_temp, low.motor_temp, low.foc_status_code, low.bus_current) == (volt, temp, mtemp, status, bus)


def test_sdk_reads_our_limits_ack_and_control_frames() -> None:
    limits = sdk_decode(0x473, codec.encode_motor_limits(2, 3.0, -0.5, 3.0)).arm_feedback_current_motor_angle_limit_max_spd
    assert (limits.motor_num, limits.max_angle_limit, limits.min_angle_limit, limits.max_joint_spd) == (
        2, round(math.degrees(3.0) * 10), round(math.degrees(-0.5) * 10), 300)
    ack = sdk_decode(0x476, codec.encode_instruction_ack(0x75, 1)).arm_feedback_resp_set_instruction
    assert (ack.instruction_index, ack.is_set_zero_successfully) == (0x75, 1)
    ctrl = sdk_decode(0x151, codec.encode_motion_ctrl_2(37, codec.MOVE_J, codec.CTRL_MODE_CAN)).arm_motion_ctrl_2
    assert (ctrl.ctrl_mode, ctrl.move_mode, ctrl.move_spd_rate_ctrl, ctrl.mit_mode) == (1, 1, 37, 0)
    grip = sdk_decode(0x159, codec.encode_gripper_command(0.0345, 2.5, codec.GRIPPER_ENABLE_CLEAR)).arm_gripper_ctrl
    assert (grip.grippers_angle, grip.grippers_effort, grip.status_code, grip.set_zero) == (34500, 2500, 3, 0)


def test_sdk_encodes_the_commands_its_parser_cannot_read_like_ours() -> None:
    for stop in (0, 1, 2):
        msg = PiperMessage(type_=ArmMsgType.PiperMsgMotionCtrl_1, arm_motion_ctrl_1=ArmMsgMotionCtrl_1(stop, 0, 0))
        assert sdk_encode(msg) == (codec.MOTION_CTRL_1, codec.encode_motion_ctrl_1(stop))
    for motor in range(1, 8):
        for flag in (1, 2):
            msg = PiperMessage(type_=ArmMsgType.PiperMsgMotorEnableDisableConfig,
                               arm_motor_enable=ArmMsgMotorEnableDisableConfig(motor, flag))
            assert sdk_encode(msg) == (codec.MOTOR_ENABLE, codec.encode_motor_enable(motor, flag == 2))
    for motor in range(1, 7):
        msg = PiperMessage(type_=ArmMsgType.PiperMsgSearchMotorMaxAngleSpdAccLimit,
                           arm_search_motor_max_angle_spd_acc_limit=ArmMsgSearchMotorMaxAngleSpdAccLimit(motor, 1))
        assert sdk_encode(msg) == (codec.MOTOR_QUERY, codec.encode_motor_query(motor, 1))
    for role in (codec.ROLE_LEADER, codec.ROLE_FOLLOWER):
        msg = PiperMessage(type_=ArmMsgType.PiperMsgMasterSlaveModeConfig,
                           arm_ms_config=ArmMsgMasterSlaveModeConfig(role, 0, 0, 0))
        assert sdk_encode(msg) == (codec.LEADER_FOLLOWER, codec.encode_leader_follower(role))
