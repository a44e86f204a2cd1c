"""The control loop's clock: fixed-rate wake-ups on absolute deadlines, and how late they came.

Each wake-up sleeps until `spin_s` before its monotonic deadline, then spins to it, so the
OS timer's slack falls on the sleep and not on the tick. A tick that overran skips the
deadlines it missed (counted) instead of bunching up to catch up. The lateness of every
wake-up goes into a fixed 10 us-bin histogram and a running worst, so recording a tick
allocates nothing.

Two process-level knobs tighten the timing when model threads share the cores: a SCHED_FIFO
priority for the loop thread (`realtime_priority`, `gta_core.realtime`)
and a shorter GIL switch interval (`gil_switch_interval_s`, process-wide while the loop runs),
which bounds how long a model thread can keep the loop waiting for the interpreter.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Sequence

from gta_core.clock import monotonic_ns, wall_ns
from gta_core.realtime import request_fifo

HISTOGRAM_BIN_US = 10
HISTOGRAM_BINS = 2000  # 0..20 ms in 10 us bins, then one overflow bin


def histogram_percentile(histogram: Sequence[int], q: float) -> float:
    """The q-quantile (0..1) in microseconds of a 10 us-bin histogram (bin upper edge)."""
    total = sum(histogram)
    if total == 0:
        return 0.0
    rank = q * total
    running = 0
    for i, count in enumerate(histogram):
        running += count
        if running >= rank:
            return float((i + 1) * HISTOGRAM_BIN_US)
    return float(len(histogram) * HISTOGRAM_BIN_US)


def period_error_us(histogram: Sequence[int], max_late_ns: int) -> dict[str, float]:
    """p50, p90, p99 and max lateness of the wake-ups; bins give upper edges, so no
    percentile is reported above the true worst."""
    worst_us = max_late_ns / 1000.0
    return {
        **{f"p{round(q * 100)}": min(histogram_percentile(histogram, q), worst_us) for q in (0.5, 0.9, 0.99)},
        "max": worst_us,
    }


class LoopClock:
    """Calls a tick at `rate_hz` on absolute deadlines; see the module docstring."""

    def __init__(self, rate_hz: float, *, spin_s: float, realtime_priority: int | None = None,
                 gil_switch_interval_s: float | None = None) -> None:
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz
        self.period_ns = round(1e9 / rate_hz)
        self.spin_ns = round(spin_s * 1e9)
        self.realtime_priority = realtime_priority
        self.gil_switch_interval_s = gil_switch_interval_s
        self._saved_switch_interval: float | None = None
        self.histogram = [0] * (HISTOGRAM_BINS + 1)  # lateness of each wake-up
        self.max_late_ns = 0
        self.missed = 0  # deadlines skipped after ticks that overran

    def tighten(self) -> None:
        """Shorten the GIL switch interval (if set) until `relax()`; called as the loop starts."""
        if self.gil_switch_interval_s is not None:
            self._saved_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.gil_switch_interval_s)

    def relax(self) -> None:
        """Give the process back the switch interval it had before `tighten()`."""
        if self._saved_switch_interval is not None:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None

    def raise_priority(self) -> str | None:
        """Ask for SCHED_FIFO on the calling thread (if set); why it was refused, or None."""
        return request_fifo(self.realtime_priority)

    def run(self, tick: Callable[[int], None], stop: threading.Event) -> None:
        """Call `tick(wall_ns())` at every deadline, the first one period from now, until `stop` is set."""
        period = self.period_ns
        spin = self.spin_ns
        histogram = self.histogram
        top = HISTOGRAM_BINS
        bin_ns = HISTOGRAM_BIN_US * 1000
        sleep = time.sleep
        clock = monotonic_ns
        deadline = clock() + period
        while not stop.is_set():
            remaining = deadline - clock()
            if remaining > spin:
                sleep((remaining - spin) * 1e-9)
            now = clock()
            while now < deadline:
                now = clock()
            late = now - deadline
            histogram[min(late // bin_ns, top)] += 1
            if late > self.max_late_ns:
                self.max_late_ns = late
            tick(wall_ns())
            deadline += period
            behind = clock() - deadline
            if behind > 0:
                skipped = behind // period + 1
                self.missed += skipped
                deadline += skipped * period
