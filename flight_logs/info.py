"""``flight-log info``: what a log holds (duration, channels with counts and rates, metadata)."""

from __future__ import annotations

from typing import Any

from flight_logs.reader import FlightLog


def describe(log: FlightLog) -> dict[str, Any]:
    """A JSON-ready summary of ``log``. Every chunk is read and CRC-checked first, so a damaged
    file is reported here rather than half-way through a plot."""
    spans: dict[str, list[int]] = {}
    for m in log.messages(log_time_order=False):
        span = spans.setdefault(m.topic, [m.log_time_ns, m.log_time_ns])
        span[0], span[1] = min(span[0], m.log_time_ns), max(span[1], m.log_time_ns)
    duration_s = log.duration_s
    channels = log.channels()
    return {
        "path": str(log.path),
        "duration_s": duration_s,
        "start_time_ns": log.start_ns,
        "end_time_ns": log.end_ns,
        "message_count": log.message_count,
        "channels": {c.topic: c.message_count for c in channels},
        "rates_hz": {c.topic: _rate_hz(c.message_count, spans.get(c.topic)) for c in channels},
        "schemas": {c.topic: c.schema_name for c in channels},
        "metadata": log.metadata(),
        "attachments": {a.name: {"media_type": a.media_type, "bytes": len(a.data)}
                        for a in log.attachments()},
    }


def _rate_hz(count: int, span: list[int] | None) -> float | None:
    """Mean rate over the channel's own time span ((n - 1) intervals); None if undefined."""
    if span is None or count < 2 or span[1] <= span[0]:
        return None
    return (count - 1) / ((span[1] - span[0]) / 1e9)


def format_text(info: dict[str, Any]) -> str:
    """The human-readable form of :func:`describe`'s result."""
    lines = [f"file:      {info['path']}",
             f"duration:  {info['duration_s']:.3f} s   messages: {info['message_count']}",
             "channels:"]
    width = max((len(t) for t in info["channels"]), default=0)
    for topic, count in info["channels"].items():
        rate = info["rates_hz"][topic]
        rate_text = f"{rate:9.2f} Hz" if rate is not None else "        - Hz"
        lines.append(f"  {topic:<{width}}  {count:8d} msgs {rate_text}  [{info['schemas'][topic] or '-'}]")
    for name, record in info["metadata"].items():
        lines.append(f"metadata {name}:")
        lines.extend(f"  {k} = {v}" for k, v in record.items())
    for name, att in info["attachments"].items():
        lines.append(f"attachment {name} ({att['media_type']}, {att['bytes']} bytes)")
    return "\n".join(lines)
