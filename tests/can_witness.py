"""A bystander on a python-can virtual channel, for tests that check the bytes on the wire."""

from __future__ import annotations

import can

from drivers.piper import codec

HOST_IDS = frozenset({codec.MOTION_CTRL_1, codec.MOTION_CTRL_2, *codec.JOINT_TARGET_IDS, codec.GRIPPER_COMMAND,
                      codec.MOTOR_ENABLE, codec.LEADER_FOLLOWER, 0x474, 0x475, 0x47A, 0x47D})
"""The ids only a host (or a leader arm) sends to a Piper."""


class Witness:
    """Records every frame on the channel from its own bus, like `candump`."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []
        self.notifier = can.Notifier(self.bus, [self.frames.append], timeout=0.05)

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()

    def sent_by_host(self, since: float = 0.0) -> list[can.Message]:
        """Host commands seen, optionally only those stamped at or after `since` (time.time())."""
        return [m for m in list(self.frames) if m.arbitration_id in HOST_IDS and m.timestamp >= since]
