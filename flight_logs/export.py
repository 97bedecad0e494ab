"""``flight-log export``: one topic as CSV, JSON flattened to columns, raw frames as hex."""

from __future__ import annotations

import csv
from collections.abc import Iterator
from typing import Any, TextIO

from flight_logs.errors import UsageError
from flight_logs.reader import FlightLog

TIME_COLUMNS = ("log_time_ns", "publish_time_ns", "sequence")


def flatten(value: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``{"a": {"b": [1, 2]}}`` → ``("a.b.0", 1), ("a.b.1", 2)``; null stays empty in CSV."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from flatten(item, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from flatten(item, f"{prefix}.{i}" if prefix else str(i))
    else:
        yield prefix or "value", value


def export_rows(log: FlightLog, topic: str) -> tuple[list[str], list[dict[str, Any]]]:
    """Columns (time columns first, then fields in order of first appearance) and rows."""
    if topic not in log.topics():
        available = ", ".join(log.topics()) or "none"
        raise UsageError(f"topic {topic!r} is not in {log.path} (topics: {available})")
    columns: dict[str, None] = dict.fromkeys(TIME_COLUMNS)
    rows = []
    for m in log.messages(topic):
        row: dict[str, Any] = {"log_time_ns": m.log_time_ns, "publish_time_ns": m.publish_time_ns,
                               "sequence": m.sequence}
        if m.payload is None:
            row["data_hex"] = m.data.hex()
        else:
            row.update(flatten(m.payload))
        columns.update(dict.fromkeys(row))
        rows.append(row)
    return list(columns), rows


def write_csv(log: FlightLog, topic: str, out: TextIO) -> int:
    """Write ``topic`` as CSV to ``out``; return the number of rows."""
    columns, rows = export_rows(log, topic)
    writer = csv.DictWriter(out, fieldnames=columns, restval="", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return len(rows)
