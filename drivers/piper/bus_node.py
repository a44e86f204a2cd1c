"""A simulated device on a python-can bus: one thread that owns the bus while it runs.

The simulated Piper firmware and the scripted leader arm are both such devices; this is
their shared lifecycle (open the bus, run, stop, release), so each keeps only its behaviour.
On simulated time a device is only opened (`open`) and stepped by the episode's one thread.
With `realtime_priority` the device's thread runs at SCHED_FIFO (`gta_core.realtime`), as a
real device's firmware keeps its cycle whatever the host's other programs do.
"""

from __future__ import annotations

import threading
from typing import Self

import can

from gta_core import clock
from gta_core.realtime import request_fifo


class BusNode:
    """Subclasses implement `_run` (loop while `_running` is set) and may extend `_on_open`."""

    thread_name = "bus-node"

    def __init__(self, channel: str, interface: str, realtime_priority: int | None = None) -> None:
        self.channel = channel
        self.interface = interface
        self.realtime_priority = realtime_priority
        self.frames_sent = 0
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()

    def open(self) -> None:
        """Open the bus (the device then answers only when stepped)."""
        if self._bus is not None:
            raise RuntimeError(f"{type(self).__name__} already started")
        # A virtual bus stamps frames when they are sent unless told to keep the sender's stamp.
        keep = {"preserve_timestamps": True} if self.interface == "virtual" else {}
        self._bus = can.Bus(interface=self.interface, channel=self.channel, **keep)
        self._on_open()

    def start(self) -> None:
        """Open the bus, then start the device's thread."""
        self.open()
        self._running.set()
        self._thread = threading.Thread(target=self._serve, name=f"{self.thread_name}-{self.channel}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and release the bus; safe to call twice."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _on_open(self) -> None:
        """Runs once the bus is open, before the thread starts."""

    def _serve(self) -> None:
        request_fifo(self.realtime_priority)  # refused: it runs on at normal priority (the app says why)
        self._run()

    def _run(self) -> None:
        raise NotImplementedError

    def _transmit(self, can_id: int, data: bytes, stamp_s: float | None = None) -> None:
        """Send one frame; `stamp_s` (wall seconds, default now) is when it crossed the wire,
        which a virtual bus passes on as the reception stamp and a real interface replaces."""
        assert self._bus is not None
        stamp = clock.wall_ns() * 1e-9 if stamp_s is None else stamp_s
        self._bus.send(can.Message(timestamp=stamp, arbitration_id=can_id, data=data, is_extended_id=False))
        self.frames_sent += 1
