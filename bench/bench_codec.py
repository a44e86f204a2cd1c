"""Piper CAN codec throughput against AgileX's own parser, on the same frames in the same run.

Decode: one second of the arm's feedback mix (0x2A1-0x2A8 and 0x251-0x256 at 200 Hz,
0x261-0x266 at 40 Hz), as the RX thread sees it. Encode: the 200 Hz control cycle
(0x151, 0x155-0x157, 0x159); ours starts from SI floats, the SDK's from its prepared
wire-integer messages. Run: `.venv/bin/python bench/bench_codec.py`.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable

import can
import numpy as np
from piper_sdk.piper_msgs.msg_v2 import (
    ArmMsgGripperCtrl,
    ArmMsgJointCtrl,
    ArmMsgMotionCtrl_2,
    ArmMsgType,
    PiperMessage,
)
from piper_sdk.protocol.protocol_v2.piper_protocol_v2 import C_PiperParserV2

from drivers.piper import codec
from drivers.piper.kinematics import flange_pose, rpy_from_rotation


def feedback_second() -> list[tuple[int, bytes]]:
    """One second of the follower arm's feedback stream, with moving joints."""
    frames: list[tuple[int, bytes]] = []
    for tick in range(200):
        q = 0.5 * np.sin(np.arange(6) + tick * 0.01)
        q[1], q[2] = abs(q[1]), -abs(q[2])
        pose = flange_pose(q)
        rpy = rpy_from_rotation(pose[:3, :3])
        x, y, z = pose[:3, 3]
        frames.append((0x2A1, codec.encode_arm_status(codec.ArmStatus(1, 0, 1, 0, 0, 0, 0, 0))))
        frames.append((0x2A2, codec.encode_pose_pair(0, x, y)))
        frames.append((0x2A3, codec.encode_pose_pair(1, z, rpy[0])))
        frames.append((0x2A4, codec.encode_pose_pair(2, rpy[1], rpy[2])))
        frames += zip(codec.JOINT_FEEDBACK_IDS, codec.encode_joints(q))
        frames.append((0x2A8, codec.encode_gripper_feedback(0.03, 0.2, 0x40)))
        frames += [(0x251 + j, codec.encode_motor_high_speed(0.1 * j, 0.4, j)) for j in range(6)]
        if tick % 5 == 0:
            frames += [(0x261 + j, codec.encode_motor_low_speed(24.0, 35, 30, 0x40, 0.2)) for j in range(6)]
    return frames


def rates(fns: tuple[Callable[[], int], ...], repeats: int) -> list[float]:
    """Best-of-`repeats` items per second of each fn (each returns how many items it did).

    The candidates take turns within every repeat, so load from other processes on a
    shared machine falls on both alike.
    """
    best = [0.0] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            n = fn()
            best[i] = max(best[i], n / (time.perf_counter() - t0))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds-of-traffic", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    logging.disable(logging.CRITICAL)

    frames = feedback_second() * args.seconds_of_traffic
    messages = [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in frames]
    sdk = C_PiperParserV2()
    sdk_msg = PiperMessage()
    decode = codec.decode_frame

    def ours_decode() -> int:
        for m in messages:
            decode(m.arbitration_id, m.data)
        return len(messages)

    def sdk_decode() -> int:
        for m in messages:
            sdk.DecodeMessage(m, sdk_msg)
        return len(messages)

    cycles = 200 * args.seconds_of_traffic
    targets = [0.3 * np.sin(np.arange(6) + k * 0.01) for k in range(cycles)]
    targets = [np.array([t[0], abs(t[1]), -abs(t[2]), t[3], t[4], t[5]]) for t in targets]

    def ours_encode() -> int:
        for q in targets:
            codec.encode_motion_ctrl_2(50)
            codec.encode_joints(q)
            codec.encode_gripper_command(0.03, 1.0, codec.GRIPPER_ENABLE)
        return 5 * cycles

    wire = [[round(v * codec.MDEG_PER_RAD) for v in q] for q in targets]
    sdk_msgs = [
        (
            PiperMessage(type_=ArmMsgType.PiperMsgMotionCtrl_2, arm_motion_ctrl_2=ArmMsgMotionCtrl_2(1, 1, 50, 0)),
            PiperMessage(type_=ArmMsgType.PiperMsgJointCtrl_12, arm_joint_ctrl=ArmMsgJointCtrl(*w)),
            PiperMessage(type_=ArmMsgType.PiperMsgJointCtrl_34, arm_joint_ctrl=ArmMsgJointCtrl(*w)),
            PiperMessage(type_=ArmMsgType.PiperMsgJointCtrl_56, arm_joint_ctrl=ArmMsgJointCtrl(*w)),
            PiperMessage(type_=ArmMsgType.PiperMsgGripperCtrl, arm_gripper_ctrl=ArmMsgGripperCtrl(30000, 1000, 1, 0)),
        )
        for w in wire
    ]
    tx = can.Message()

    def sdk_encode() -> int:
        for cycle in sdk_msgs:
            for msg in cycle:
                sdk.EncodeMessage(msg, tx)
        return 5 * cycles

    print(f"frames: {len(frames)} feedback, {5 * cycles} command; best of {args.repeats}")
    for name, ours, theirs in (("decode", ours_decode, sdk_decode), ("encode", ours_encode, sdk_encode)):
        r_ours, r_sdk = rates((ours, theirs), args.repeats)
        print(f"{name}: ours {r_ours:,.0f} frames/s  piper_sdk {r_sdk:,.0f} frames/s  ratio x{r_ours / r_sdk:.1f}")


if __name__ == "__main__":
    main()
