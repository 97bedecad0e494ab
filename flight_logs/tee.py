"""The recorders a producer writes through while a live view runs (:mod:`flight_logs.live`).

:class:`LiveTee` is the MCAP writer with the view beside it, :class:`LiveRecorder` the view
alone (no ``--log``). Both hand the view's sink the encoded channels and messages of
:class:`~flight_logs.encoder.RecordEncoder`, so live and logged bytes are the same. The sink is
anything with the :class:`~flight_logs.encoder.Mirror` calls, ``publish_queued(max_items)`` and
an ``owner_delay_s`` attribute (:class:`flight_logs.live.LiveSink`).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from types import TracebackType
from typing import Any

from flight_logs.encoder import RecordEncoder
from flight_logs.encoding import encode_json
from flight_logs.writer import FlightLogWriter


class LiveRecorder(RecordEncoder):
    """A :class:`~flight_logs.recorder.Recorder` that feeds a live view only (no log file)."""

    path = None
    error = None

    def __init__(self, sink: Any) -> None:
        super().__init__()
        self._sink = sink
        self._lock = threading.Lock()

    def _declare(self, topic: str, encoding: str, schema_name: str | None,
                 schema: Mapping[str, Any] | None, metadata: dict[str, str]) -> None:
        schema_bytes = None if schema is None else encode_json(dict(schema))
        with self._lock:
            if topic in self._known_topics:
                return
            self._known_topics.add(topic)
        self._sink.declare(topic, encoding, schema_name, schema_bytes, metadata)

    def _put(self, topic: str, log_time_ns: int, publish_ns: int, data: bytes) -> None:
        self._sink.put(topic, log_time_ns, publish_ns, data)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Nothing to do: the live protocol has no metadata records."""

    def add_attachment(self, name: str, data: bytes, media_type: str) -> None:
        """Nothing to do: the live protocol has no attachments."""

    def stats(self) -> dict[str, Any]:
        return self._sink.stats()

    def write_queued(self, max_items: int = 8) -> int:
        """Publish up to ``max_items`` queued messages now (the producer is idle); how many."""
        return self._sink.publish_queued(max_items)

    @property
    def owner_delay_s(self) -> float | None:
        """See :attr:`FlightLogWriter.owner_delay_s`; the same policy for the sink's thread."""
        return self._sink.owner_delay_s

    @owner_delay_s.setter
    def owner_delay_s(self, delay_s: float | None) -> None:
        self._sink.owner_delay_s = delay_s

    def flush(self) -> None:
        """Nothing to do: messages go out as soon as they are published."""

    def close(self) -> None:
        """Nothing to do: the :class:`LiveView` owns the sink."""


class LiveTee:
    """The MCAP writer with a live view beside it; a :class:`~flight_logs.recorder.Recorder`.

    The write methods are the writer's own (bound, not wrapped: no extra call per record); its
    :attr:`~FlightLogWriter.mirror` hands the sink the same channels and bytes. Idle writing
    (``write_queued``, ``owner_delay_s``) serves both: the live view first (a viewer waits for
    it), then the file (whose thread writes what waits longer anyway).
    """

    def __init__(self, writer: FlightLogWriter, sink: Any) -> None:
        writer.mirror = sink
        self.writer = writer
        self._sink = sink
        self.write_mavlink = writer.write_mavlink
        self.write_json = writer.write_json
        self.write_pose = writer.write_pose
        self.write_poses = writer.write_poses
        self.write_log = writer.write_log
        self.add_metadata = writer.add_metadata
        self.add_attachment = writer.add_attachment
        self.stats = writer.stats
        self.flush = writer.flush

    @property
    def path(self) -> Any:
        return self.writer.path

    @property
    def error(self) -> str | None:
        return self.writer.error

    def write_queued(self, max_items: int = 8) -> int:
        """Publish, else write, up to ``max_items`` queued records now; how many."""
        done = self._sink.publish_queued(max_items)
        return done if done else self.writer.write_queued(max_items)

    @property
    def owner_delay_s(self) -> float | None:
        return self.writer.owner_delay_s

    @owner_delay_s.setter
    def owner_delay_s(self, delay_s: float | None) -> None:
        self.writer.owner_delay_s = delay_s
        self._sink.owner_delay_s = self.writer.owner_delay_s

    def close(self) -> None:
        """Close the log file (the :class:`LiveView` is closed by its owner)."""
        self.writer.close()

    def __enter__(self) -> LiveTee:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
