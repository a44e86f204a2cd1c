"""The host side of a Piper bus: open it, hand every frame to a Notifier callback, release it.

`PiperArm` and `PiperLeader` share this lifecycle and the wait for the device to come up
(`wait_until`), and differ only in what they do with the frames (and, for the arm, what it
sends), the way `BusNode` is the shared lifecycle of the simulated devices. On simulated time there is no Notifier thread (`polled`): the episode's
one thread hands the frames over with `poll()`, in the order they arrived.

With `realtime_priority` the Notifier thread asks for SCHED_FIFO as it hands over its first
frame (`gta_core.realtime`): a feedback frame the models keep waiting on the interpreter for
reads as a stale arm. A refusal is not said here; the control loop asks for the same and says
why it was refused.
"""

from __future__ import annotations

from collections.abc import Callable

import can

from gta_core import clock
from gta_core.realtime import request_fifo

NOTIFIER_TIMEOUT_S = 0.05  # how long the Notifier thread waits per receive: bounds how late it stops
NOTIFIER_STOP_S = 1.0
RETRY_S = 0.01  # how often a bring-up looks again


def wait_until(ready: Callable[[], bool], timeout_s: float, between: Callable[[], object] | None = None) -> bool:
    """Whether `ready()` came true within `timeout_s`, looking every RETRY_S and running
    `between` (a request the device may have missed) before each pause. The pauses are on the
    process clock: on simulated time they are what lets the device's frames arrive."""
    deadline = clock.monotonic() + timeout_s
    while not ready():
        if clock.monotonic() > deadline:
            return False
        if between is not None:
            between()
        clock.sleep(RETRY_S)
    return True


class BusClient:
    """Subclasses implement `_on_frame` (the Notifier thread's callback, which must not raise)
    and `_open_error` (the exception that says what to check), and may extend `_on_bus_open`."""

    def __init__(self, interface: str, channel: str, bitrate: int | None, *, polled: bool = False,
                 realtime_priority: int | None = None) -> None:
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.polled = polled
        self.realtime_priority = realtime_priority
        self._priority_asked = realtime_priority is None
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None

    @property
    def where(self) -> str:
        """`interface:channel`, as the error messages name the bus."""
        return f"{self.interface}:{self.channel}"

    def _open_bus(self) -> None:
        """Open the bus, run `_on_bus_open`, then start the Notifier feeding `_on_frame`."""
        kwargs = {"bitrate": self.bitrate} if self.bitrate is not None else {}
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, **kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            raise self._open_error(f"cannot open CAN bus {self.where}: {exc}") from exc
        self._on_bus_open()
        if not self.polled:
            self._notifier = can.Notifier(self._bus, [self._deliver], timeout=NOTIFIER_TIMEOUT_S)

    def _deliver(self, msg: can.Message) -> None:
        """The Notifier's listener: the first frame asks for the thread's priority, then each goes to `_on_frame`."""
        if not self._priority_asked:
            self._priority_asked = True
            request_fifo(self.realtime_priority)
        self._on_frame(msg)

    def poll(self, now_ns: int = 0) -> None:
        """Hand every frame that arrived to `_on_frame` (a polled client; a ticker's signature)."""
        bus = self._bus
        if bus is not None:
            while (msg := bus.recv(timeout=0.0)) is not None:
                self._on_frame(msg)

    def _close_bus(self) -> None:
        """Stop the Notifier and release the bus; safe to call twice."""
        if self._notifier is not None:
            self._notifier.stop(timeout=NOTIFIER_STOP_S)
            self._notifier = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def _on_bus_open(self) -> None:
        """Runs once the bus is open, before the Notifier delivers the first frame."""

    def _open_error(self, message: str) -> Exception:
        raise NotImplementedError

    def _on_frame(self, msg: can.Message) -> None:
        raise NotImplementedError
