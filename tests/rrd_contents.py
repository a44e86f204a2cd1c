"""Read an .rrd back into plain rows per entity, with rerun's own reader, for assertions."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import pyarrow as pa
from rerun.chunk import RrdReader


def _column(batch: pa.RecordBatch, name: str) -> list[Any]:
    column = batch.column(name)
    if pa.types.is_timestamp(column.type):
        return column.cast(pa.int64()).to_pylist()  # nanoseconds, exact
    return column.to_pylist()


def read_rrd(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Rows per entity path (no leading slash), sorted by `time`; static rows have time None.

    Each row maps component names (e.g. "Scalars:scalars") to the logged values.
    """
    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n not in ("rerun.controls.RowId", "log_time")]
        columns = {name: _column(batch, name) for name in names}
        for i in range(batch.num_rows):
            row = {name: values[i] for name, values in columns.items()}
            row.setdefault("time", None)
            rows[chunk.entity_path.lstrip("/")].append(row)
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda row: (row["time"] is not None, row["time"] or 0))
    return dict(rows)


def timed(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Only the rows on the `time` timeline (not static)."""
    return [row for row in rows if row["time"] is not None]


def rgba(color: tuple[int, ...]) -> int:
    """A colour as rerun stores it: packed 0xRRGGBBAA (opaque unless alpha is given)."""
    r, g, b, a = (*color, 0xFF) if len(color) == 3 else color
    return (r << 24) | (g << 16) | (b << 8) | a
