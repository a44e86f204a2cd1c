"""What an evaluation shows: one table row per policy (success rate with its Wilson 95 %
interval, time to success, holds, watchdog trips, why episodes failed), the JSON of every
episode, and a contact sheet of primary frames with the chain of thought drawn over them."""

from __future__ import annotations

import json
import statistics
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rich.table import Table

from gta_app.eval.runner import EpisodeResult
from gta_app.eval.stats import wilson_interval
from gta_app.overlays import annotation_layers

THUMB_SIZE = (320, 240)
SHEET_COLUMNS = 4
LABEL_BGR = (255, 255, 255)


@dataclass(frozen=True)
class Row:
    """All episodes one policy ran."""

    policy: str
    episodes: tuple[EpisodeResult, ...]

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    @property
    def success_rate(self) -> float:
        return self.successes / len(self.episodes)

    @property
    def ci95(self) -> tuple[float, float]:
        return wilson_interval(self.successes, len(self.episodes))

    @property
    def times_to_success(self) -> list[float]:
        return [e.time_to_success_s for e in self.episodes if e.time_to_success_s is not None]

    def failures(self) -> Counter[str]:
        """Failed episodes by the kind of reason (timeout, hold, wrong object, error)."""
        return Counter(e.reason.split(":")[0] for e in self.episodes if not e.success)

    def as_json(self) -> dict[str, Any]:
        times = self.times_to_success
        return {"policy": self.policy, "episodes": [e.as_json() for e in self.episodes],
                "success_rate": self.success_rate, "ci95": list(self.ci95),
                "median_time_to_success_s": statistics.median(times) if times else None,
                "holds": sum(e.holds for e in self.episodes),
                "watchdog_trips": sum(e.watchdog_trips for e in self.episodes),
                "failures": dict(self.failures())}


def results_table(scenario: str, guidance: str, rows: Sequence[Row]) -> Table:
    table = Table("policy", "success", "rate", "Wilson 95 %", "median s to success", "holds",
                  "watchdog trips", "failures", title=f"gta-app eval: {scenario}, guidance {guidance}")
    for row in rows:
        low, high = row.ci95
        times = row.times_to_success
        failures = ", ".join(f"{kind} {n}" for kind, n in sorted(row.failures().items())) or "-"
        table.add_row(row.policy, f"{row.successes}/{len(row.episodes)}", f"{row.success_rate:.0%}",
                      f"{low:.0%} .. {high:.0%}", f"{statistics.median(times):.1f}" if times else "-",
                      str(sum(e.holds for e in row.episodes)), str(sum(e.watchdog_trips for e in row.episodes)), failures)
    return table


def results_json(scenario: str, guidance: str, seed: int, rows: Sequence[Row]) -> dict[str, Any]:
    """The first row (the policy under evaluation) at the top level, every row under `rows`."""
    return {"scenario": scenario, "guidance": guidance, "seed": seed, **rows[0].as_json(),
            "rows": [row.as_json() for row in rows]}


def write_json(path: Path, document: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document, indent=2) + "\n")


def contact_sheet(row: Row, path: Path) -> None:
    """A PNG grid: one line of SHEET_COLUMNS primary frames per episode, evenly through it,
    with the CoT and the guidance drawn as the recording's annotations draw them."""
    lines = []
    for episode in row.episodes:
        picks = _evenly(episode.snapshots, SHEET_COLUMNS)
        thumbs = [_thumbnail(s.frame.rgb, s.reasoning, episode) for s in picks]
        thumbs += [np.zeros((THUMB_SIZE[1], THUMB_SIZE[0], 3), np.uint8)] * (SHEET_COLUMNS - len(thumbs))
        line = np.hstack(thumbs)
        verdict = "success" if episode.success else episode.reason
        cv2.putText(line, f"seed {episode.spec.seed}: {verdict}"[:90], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    LABEL_BGR, 1, cv2.LINE_AA)
        lines.append(line)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.vstack(lines)):
        raise OSError(f"cannot write the contact sheet {path}")


def _evenly(items: Sequence[Any], count: int) -> list[Any]:
    if len(items) <= count:
        return list(items)
    return [items[round(i * (len(items) - 1) / (count - 1))] for i in range(count)]


def _thumbnail(rgb: np.ndarray, reasoning: Any, episode: EpisodeResult) -> np.ndarray:
    """The frame in BGR with the CoT's and the operator's layers drawn, scaled to THUMB_SIZE."""
    image = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    height, width = image.shape[:2]
    if reasoning is not None:
        layers = annotation_layers(reasoning.cot, episode.spec.guidance, (width, height))
        for box, rgba in layers["boxes"]:
            colour = _bgr(rgba)
            cv2.rectangle(image, (int(box.x1), int(box.y1)), (int(box.x2), int(box.y2)), colour, 2)
            if box.phrase:
                cv2.putText(image, box.phrase, (int(box.x1), max(12, int(box.y1) - 4)), cv2.FONT_HERSHEY_SIMPLEX,
                            0.45, colour, 1, cv2.LINE_AA)
        for (x, y), rgba, _ in layers["points"]:
            cv2.circle(image, (int(x), int(y)), 5, _bgr(rgba), -1)
        for points, rgba in layers["paths"]:
            cv2.polylines(image, [np.array(points, np.int32)], False, _bgr(rgba), 2)
    return cv2.resize(image, THUMB_SIZE, interpolation=cv2.INTER_AREA)


def _bgr(rgba: tuple[float, float, float, float]) -> tuple[int, int, int]:
    r, g, b, _ = rgba
    return int(b * 255), int(g * 255), int(r * 255)
