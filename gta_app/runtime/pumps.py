"""How driver output reaches the recorder and the viewer without slowing any driver down.

`Fanout` calls several sinks with one message; the frame and state pumps move the newest
values out of the drivers' latest-value slots on threads of their own, so a camera reader or
the CAN RX thread only ever publishes.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Iterable
from typing import Any

from drivers.base import Arm, Camera


class Fanout:
    """Calls every sink with a message; a failing sink is reported once and never stops the rest."""

    def __init__(self, name: str, sinks: Iterable[Callable[[Any], Any]] = ()) -> None:
        self.name = name
        self.sinks = list(sinks)
        self._failed: set[int] = set()

    def __call__(self, message: Any) -> None:
        for i, sink in enumerate(self.sinks):
            try:
                sink(message)
            except Exception as exc:  # a sink bug must not take the producer thread down
                if i not in self._failed:
                    self._failed.add(i)
                    print(f"warning: {self.name} sink {getattr(sink, '__qualname__', sink)} failed: {exc}", file=sys.stderr)


class FramePump(threading.Thread):
    """Every new frame of one camera, from the one after its latest at start, into `sink`."""

    def __init__(self, camera: Camera, sink: Callable[[Any], Any]) -> None:
        super().__init__(name=f"pump-{camera.name}", daemon=True)
        self.camera, self.sink = camera, sink
        self.frames = 0
        self._halt = threading.Event()

    def run(self) -> None:
        frame = self.camera.latest()
        seq = 0 if frame is None else frame.seq
        while not self._halt.is_set():
            frame = self.camera.wait_newer(seq, 0.1)
            if frame is not None:
                seq = frame.seq
                self.frames += bool(self.sink(frame))

    def stop(self) -> None:
        self._halt.set()
        if self.is_alive():
            self.join()


class StatePump(threading.Thread):
    """The state of a bus-less (replayed) arm, whenever its stamp moves on, polled at `rate_hz`."""

    def __init__(self, arm: Arm, sink: Callable[[Any], Any], rate_hz: float) -> None:
        super().__init__(name="pump-arm", daemon=True)
        self.arm, self.sink, self.period_s = arm, sink, 1.0 / rate_hz
        self._halt = threading.Event()

    def run(self) -> None:
        last = 0
        while not self._halt.wait(self.period_s):
            state = self.arm.state()
            if state is not None and state.stamp_ns > last:
                last = state.stamp_ns
                self.sink(state)

    def stop(self) -> None:
        self._halt.set()
        if self.is_alive():
            self.join()

