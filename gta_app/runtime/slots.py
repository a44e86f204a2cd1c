"""Latest-value slots: how one producer hands its newest value to any number of readers.

A reader never blocks a producer and never sees a half-written value; `wait_newer` lets a
consumer sleep until something newer than what it already has arrives.
"""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """Holds the newest value and a sequence number that grows with every publish."""

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._value: T | None = None
        self._seq = 0

    def publish(self, value: T) -> int:
        with self._cond:
            self._seq += 1
            self._value = value
            self._cond.notify_all()
            return self._seq

    def latest(self) -> T | None:
        return self._value

    def latest_with_seq(self) -> tuple[int, T | None]:
        with self._cond:
            return self._seq, self._value

    def wait_newer(self, seq: int, timeout: float | None) -> tuple[int, T] | None:
        """Wait until the slot's sequence exceeds `seq`; None on timeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._seq > seq, timeout):
                return None
            assert self._value is not None
            return self._seq, self._value
