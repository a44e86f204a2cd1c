"""One reading from the three frames the Piper sends it in: joints (0x2A5-0x2A7) or end pose
(0x2A2-0x2A4), two values per frame.

Each 5 ms cycle the arm sends the three parts back to back, but nothing in them says which
cycle they belong to. Overwriting six running values frame by frame (what a naive decoder
does) mixes cycles whenever a frame is lost or another node puts frames on the bus, and
stamps the mix with its newest frame: a state that claims to be new while holding old
values. So a reading is only taken whole: all three parts, each once, within `max_span_ns`
of each other (less than a cycle period, so two cycles cannot merge even if the frames
between them are lost), and stamped with its newest frame's time. A part seen twice or too
late starts a new cycle and the incomplete one is counted and discarded; a whole reading
not later than the previous one is counted and discarded too, so readings never go back.
"""

from __future__ import annotations

from dataclasses import dataclass

PARTS = 3


@dataclass(frozen=True, slots=True)
class CycleReading:
    """Six values from one cycle's three frames, stamped when the last of them arrived."""

    stamp_ns: int
    values: tuple[float, float, float, float, float, float]


class CycleAssembler:
    """Frames in, whole readings out; not thread-safe (the driver calls it under its lock)."""

    def __init__(self, max_span_ns: int) -> None:
        if max_span_ns <= 0:
            raise ValueError(f"max_span_ns must be positive, got {max_span_ns}")
        self.max_span_ns = max_span_ns
        self.incomplete = 0  # cycles discarded because a part was missing or late
        self.out_of_order = 0  # whole readings discarded because they were not newer
        self._parts: dict[int, tuple[int, float, float]] = {}
        self._latest_ns = 0

    def add(self, part: int, stamp_ns: int, first: float, second: float) -> CycleReading | None:
        """One frame's part (0, 1 or 2) and values; the whole reading when this completes one."""
        if not 0 <= part < PARTS:
            raise ValueError(f"part must be 0..{PARTS - 1}, got {part}")
        if self._parts and (part in self._parts or not self._within_span(stamp_ns)):
            self.incomplete += 1
            self._parts.clear()
        self._parts[part] = (stamp_ns, first, second)
        if len(self._parts) < PARTS:
            return None
        parts = [self._parts[k] for k in range(PARTS)]
        self._parts.clear()
        stamp = max(p[0] for p in parts)
        if stamp <= self._latest_ns:
            self.out_of_order += 1
            return None
        self._latest_ns = stamp
        a, b, c = parts
        return CycleReading(stamp, (a[1], a[2], b[1], b[2], c[1], c[2]))

    def _within_span(self, stamp_ns: int) -> bool:
        stamps = [p[0] for p in self._parts.values()]
        return max(stamps + [stamp_ns]) - min(stamps + [stamp_ns]) <= self.max_span_ns
