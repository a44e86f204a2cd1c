"""The contact sheet of an evaluation: primary frames with the chain of thought and the
operator's guidance drawn as the recording's annotations draw them, a line per episode.

Thumbnails are drawn while the episode runs, a bounded number per episode, so a long
evaluation never holds its frames in memory.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from gta_app.overlays import annotation_layers
from gta_core.messages import Frame, Guidance, ReasoningState

if TYPE_CHECKING:
    from gta_app.eval.report import Row

THUMB_SIZE = (320, 240)
SHEET_COLUMNS = 4
LABEL_BGR = (255, 255, 255)


def thumbnail(frame: Frame, reasoning: ReasoningState | None, guidance: Guidance) -> np.ndarray:
    """The frame in BGR with the CoT's and the operator's layers drawn, scaled to THUMB_SIZE."""
    image = cv2.cvtColor(np.ascontiguousarray(frame.rgb), cv2.COLOR_RGB2BGR)
    height, width = image.shape[:2]
    if reasoning is not None:
        layers = annotation_layers(reasoning.cot, guidance, (width, height))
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


def contact_sheet(row: Row, path: Path) -> None:
    """A PNG grid: one line of SHEET_COLUMNS thumbnails per episode, evenly through it."""
    lines = []
    for episode in row.episodes:
        thumbs = _evenly(episode.thumbnails, SHEET_COLUMNS)
        thumbs += [np.zeros((THUMB_SIZE[1], THUMB_SIZE[0], 3), np.uint8)] * (SHEET_COLUMNS - len(thumbs))
        line = np.hstack(thumbs)
        verdict = "success" if episode.success else episode.reason
        cv2.putText(line, f"seed {episode.spec.seed}: {verdict}"[:90], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    LABEL_BGR, 1, cv2.LINE_AA)
        lines.append(line)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.vstack(lines)):
        raise OSError(f"cannot write the contact sheet {path}")


def _evenly(items: Sequence[np.ndarray], count: int) -> list[np.ndarray]:
    if len(items) <= count:
        return list(items)
    return [items[round(i * (len(items) - 1) / (count - 1))] for i in range(count)]


def _bgr(rgba: tuple[float, float, float, float]) -> tuple[int, int, int]:
    r, g, b, _ = rgba
    return int(b * 255), int(g * 255), int(r * 255)
