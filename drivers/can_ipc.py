"""A CAN bus between processes of one machine: python-can's `BusABC` over a Unix socket hub.

The simulated hardware runs in a process of its own, as a real arm's firmware runs on the
arm, so the app must reach it over something that crosses processes and still looks like a
bus to python-can (`can.Bus(interface="gta_ipc", channel=NAME)`, registered as a python-can
plugin in pyproject.toml). python-can's own `udp_multicast` crosses processes but delivers a
sender's own frames back to it and sends multicast out of the default route, onto the lab's
network; this bus stays inside the machine (an abstract Unix socket) and behaves as SocketCAN
does:

- `CanHub` is the bus itself, owned by the process that powers it: every frame one node
  sends reaches every other node, never the sender, in the order sent.
- A frame crosses as SocketCAN's `struct can_frame` (id with its EFF/RTR/ERR flag bits, dlc,
  8 data bytes) after the 8-byte wire time the sender stamped it with, which a receiver
  takes as its reception stamp (a real interface stamps frames as they arrive off the wire).
  The hub passes on what a node sent meanwhile as one packet (a feedback cycle's frames,
  typically), so a receiver reads a burst of frames in one call instead of waiting for the
  interpreter lock once per frame.
- A node hears every frame sent after its bus was opened (the hub confirms it has taken
  the node on before `can.Bus(...)` returns), as a node on a wire does once powered.
- A node that stops reading loses frames, as a CAN controller's full receive buffer does;
  the hub never waits for it (`CanHub.overruns` counts them). A hub that is gone reads as a
  silent bus; sending to it raises `CanOperationError`, as a bus nobody acknowledges does.
"""

from __future__ import annotations

import collections
import errno
import itertools
import os
import select
import selectors
import socket
import struct
import threading
import time
from typing import Any

from can import BusABC, CanOperationError, Message

from gta_core.realtime import request_fifo

INTERFACE = "gta_ipc"
FRAME = struct.Struct("<qIB3x8s")  # wire time (ns), can_id with flags, dlc, data
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
SEND_TIMEOUT_S = 0.05
RELAY_BATCH = 64  # frames the hub reads from one sender and passes on as one packet
ATTACHED = b"\x01"  # the hub's one message of its own: a new node hears every frame from now on
NODE_BUFFER_BYTES = 1 << 20  # what the hub may queue for one node: ~1300 frames, ~0.3 s of a Piper's feedback
_names = itertools.count()


def unique_channel() -> str:
    """A channel name no other bus on this machine uses."""
    return f"gta-sim-{os.getpid()}-{next(_names)}"


def _address(channel: str) -> str:
    return f"\0gta-can/{channel}"  # Linux's abstract namespace: no file to clean up


def pack(msg: Message) -> bytes:
    can_id = msg.arbitration_id & CAN_EFF_MASK
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    stamp_ns = round(msg.timestamp * 1e9) if msg.timestamp else time.time_ns()
    return FRAME.pack(stamp_ns, can_id, msg.dlc, bytes(msg.data))


def receive(sock: socket.socket, flags: int = 0) -> bytes | None:
    """One packet off a node's socket: b"" once its peer closed, None if nothing is waiting.

    A peer that closes with frames it never read makes the kernel report a reset once, ahead
    of the frames it sent before closing; those are still read, then the end."""
    for _ in range(2):
        try:
            return sock.recv(FRAME.size * RELAY_BATCH, flags)
        except BlockingIOError:
            return None
        except ConnectionResetError:
            continue
        except OSError:
            return b""
    return b""


def unpack(packet: bytes, channel: str) -> Message:
    stamp_ns, can_id, dlc, data = FRAME.unpack(packet)
    return Message(
        timestamp=stamp_ns * 1e-9, arbitration_id=can_id & CAN_EFF_MASK, is_extended_id=bool(can_id & CAN_EFF_FLAG),
        is_remote_frame=bool(can_id & CAN_RTR_FLAG), is_error_frame=bool(can_id & CAN_ERR_FLAG),
        dlc=dlc, data=data[:dlc], channel=channel, is_rx=True,
    )


class CanHub:
    """The bus: relays each node's frames to every other node, on a thread of its own."""

    def __init__(self, channel: str | None = None, *, node_buffer_bytes: int = NODE_BUFFER_BYTES,
                 realtime_priority: int | None = None) -> None:
        """`realtime_priority`: the relaying thread's SCHED_FIFO priority (`gta_core.realtime`),
        so a frame crosses when it is sent, not when the process's other threads let it."""
        self.channel = channel or unique_channel()
        self._node_buffer_bytes = node_buffer_bytes
        self._realtime_priority = realtime_priority
        self.frames = 0
        self.overruns = 0
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._listener.bind(_address(self.channel))
        except OSError as exc:
            self._listener.close()
            raise OSError(f"CAN bus {INTERFACE}:{self.channel} is already powered by another process ({exc})") from exc
        self._listener.listen()
        self._listener.setblocking(False)
        self._wake_r, self._wake_w = socket.socketpair()
        self._nodes: list[socket.socket] = []
        self._thread = threading.Thread(target=self._run, name=f"can-hub-{self.channel}", daemon=True)
        self._running = True
        self._thread.start()

    def settle(self, timeout_s: float = 2.0) -> bool:
        """Wait until every node has closed its bus, so everything they sent has been relayed
        (a node's end is read after its last frame); whether that happened within `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while self._nodes or self._listener_backlog():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def _listener_backlog(self) -> bool:
        """Whether a node connected that the hub has not taken on yet."""
        readable, _, _ = select.select([self._listener], [], [], 0)
        return bool(readable)

    def close(self) -> None:
        """Power the bus down: every node reads silence from now on."""
        self._running = False
        self._wake_w.send(b"x")
        self._thread.join(timeout=2.0)
        for sock in (*self._nodes, self._listener, self._wake_r, self._wake_w):
            sock.close()
        self._nodes.clear()

    def _run(self) -> None:
        request_fifo(self._realtime_priority)  # refused: it relays at normal priority (the app says why)
        selector = selectors.DefaultSelector()
        selector.register(self._listener, selectors.EVENT_READ)
        selector.register(self._wake_r, selectors.EVENT_READ)
        while self._running:
            for key, _ in selector.select():
                sock = key.fileobj
                if sock is self._listener:
                    node, _ = self._listener.accept()
                    node.setblocking(False)
                    node.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._node_buffer_bytes)
                    self._nodes.append(node)
                    selector.register(node, selectors.EVENT_READ)
                    node.send(ATTACHED)  # from now on it hears every frame
                elif sock is not self._wake_r:
                    self._relay(sock, selector)  # type: ignore[arg-type]
        selector.close()

    def _relay(self, sender: socket.socket, selector: selectors.BaseSelector) -> None:
        """Every frame the sender has sent so far, to every other node as one packet."""
        frames: list[bytes] = []
        closed = False
        while len(frames) < RELAY_BATCH:
            packet = receive(sender)
            if packet is None:
                break
            if not packet:  # the node closed its bus (after the frames it sent before)
                closed = True
                break
            frames.append(packet)
        if frames:
            batch = b"".join(frames)
            count = len(batch) // FRAME.size
            self.frames += count
            for node in self._nodes:
                if node is not sender:
                    try:
                        node.send(batch)
                    except BlockingIOError:
                        self.overruns += count  # that node's receive buffer is full: the frames are lost for it
                    except OSError:
                        pass  # it is closing; its own end is handled when it is read
        if closed:
            selector.unregister(sender)
            self._nodes.remove(sender)
            sender.close()


class IpcBus(BusABC):
    """A node on a `CanHub`'s bus; see the module docstring."""

    def __init__(self, channel: Any = None, *, connect_timeout_s: float = 2.0, **kwargs: Any) -> None:
        if not channel:
            raise ValueError(f"the {INTERFACE} interface needs the channel of a powered simulated bus")
        self.channel = str(channel)
        self.channel_info = f"{INTERFACE}:{self.channel}"
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        deadline = time.monotonic() + connect_timeout_s
        while True:
            try:
                self._sock.connect(_address(self.channel))
                break
            except (ConnectionRefusedError, FileNotFoundError) as exc:
                if time.monotonic() >= deadline:
                    self._sock.close()
                    raise CanOperationError(f"no simulated CAN bus powers {self.channel_info} ({exc})") from exc
                time.sleep(0.01)
        readable, _, _ = select.select([self._sock], [], [], max(deadline - time.monotonic(), 0.1))
        if not readable or self._sock.recv(FRAME.size) != ATTACHED:
            self._sock.close()
            raise CanOperationError(f"the simulated CAN bus {self.channel_info} did not take this node on")
        self._silent = False  # the hub is gone: nothing more arrives
        self._pending: collections.deque[Message] = collections.deque()  # the rest of the last packet
        super().__init__(channel=self.channel, **kwargs)

    # The receiving (Notifier) and sending (control) threads share the socket: each call says
    # for itself that it must not block (MSG_DONTWAIT) and waits with select, so neither
    # changes a timeout the other relies on.

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: Message, timeout: float | None = None) -> None:
        packet = pack(msg)
        try:
            try:
                self._sock.send(packet, socket.MSG_DONTWAIT)
            except BlockingIOError:
                _, writable, _ = select.select([], [self._sock], [], SEND_TIMEOUT_S if timeout is None else timeout)
                if not writable:
                    raise CanOperationError(f"{self.channel_info}: transmit buffer full", errno.ENOBUFS) from None
                self._sock.send(packet, socket.MSG_DONTWAIT)
        except CanOperationError:
            raise
        except OSError as exc:
            raise CanOperationError(f"{self.channel_info}: {exc.strerror or exc}", exc.errno) from exc

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if self._pending:
            return self._pending.popleft(), False
        if self._silent:
            if timeout:
                time.sleep(timeout)
            return None, False
        if timeout != 0:
            readable, _, _ = select.select([self._sock], [], [], timeout)
            if not readable:
                return None, False
        packet = receive(self._sock, socket.MSG_DONTWAIT)
        if packet is None:
            return None, False
        if not packet:
            self._silent = True
            return None, False
        self._pending.extend(unpack(packet[i:i + FRAME.size], self.channel) for i in range(0, len(packet), FRAME.size))
        return self._pending.popleft(), False

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()
