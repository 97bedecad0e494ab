"""The recorder a producer writes through while a live view runs (:mod:`flight_logs.live`).

:class:`LiveRecorder` feeds the view's sink the encoded channels and messages of
:class:`~flight_logs.encoder.RecordEncoder`: beside an MCAP writer (a tee: the writer's own
methods, whose :attr:`~flight_logs.writer.FlightLogWriter.mirror` is the sink, so live and
logged bytes are the same and encoded once) or alone (no ``--log``). The sink is anything with
the :class:`~flight_logs.encoder.Mirror` calls, ``publish_queued(max_items)`` and an
``owner_delay_s`` attribute (:class:`flight_logs.live.LiveSink`).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

from flight_logs.encoder import RecordEncoder
from flight_logs.encoding import encode_json
from flight_logs.writer import FlightLogWriter


class LiveRecorder(RecordEncoder):
    """A :class:`~flight_logs.recorder.Recorder` feeding a live view, with ``writer``'s log or
    without one.

    With a writer the write methods are the writer's, bound (no extra call per record). Idle
    writing (``write_queued``, ``owner_delay_s``) serves both: the live view first (a viewer
    waits for it), then the file (whose thread writes what waits longer anyway).
    """

    def __init__(self, sink: Any, writer: FlightLogWriter | None = None) -> None:
        super().__init__()
        self._sink = sink
        self.writer = writer
        self._lock = threading.Lock()
        if writer is not None:
            writer.mirror = sink
            self.write_mavlink = writer.write_mavlink  # type: ignore[method-assign]
            self.write_json = writer.write_json  # type: ignore[method-assign]
            self.write_pose = writer.write_pose  # type: ignore[method-assign]
            self.write_poses = writer.write_poses  # type: ignore[method-assign]
            self.write_log = writer.write_log  # type: ignore[method-assign]

    # -- without a writer: the encoder's channels and messages go to the sink -------------------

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

    # -- the rest of the Recorder ---------------------------------------------------------------

    @property
    def path(self) -> Any:
        """The log file, None without a writer."""
        return None if self.writer is None else self.writer.path

    @property
    def error(self) -> str | None:
        """Why the log failed (the writer's), None while it works or without one."""
        return None if self.writer is None else self.writer.error

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """To the log (the live protocol has no metadata records)."""
        if self.writer is not None:
            self.writer.add_metadata(name, data)

    def add_attachment(self, name: str, data: bytes, media_type: str) -> None:
        """To the log (the live protocol has no attachments)."""
        if self.writer is not None:
            self.writer.add_attachment(name, data, media_type)

    def stats(self) -> dict[str, Any]:
        """The log's counters with a writer, the view's without."""
        return self._sink.stats() if self.writer is None else self.writer.stats()

    def write_queued(self, max_items: int = 8) -> int:
        """Publish, else write to the log, up to ``max_items`` queued entries now; how many."""
        done = self._sink.publish_queued(max_items)
        return done if done or self.writer is None else self.writer.write_queued(max_items)

    @property
    def owner_delay_s(self) -> float | None:
        """See :attr:`FlightLogWriter.owner_delay_s`: the same policy for the view's thread."""
        return self._sink.owner_delay_s

    @owner_delay_s.setter
    def owner_delay_s(self, delay_s: float | None) -> None:
        if self.writer is not None:
            self.writer.owner_delay_s = delay_s  # validates it
        self._sink.owner_delay_s = delay_s

    def flush(self) -> None:
        """Flush the log; live messages go out as they are published."""
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        """Close the log file, if any (the :class:`~flight_logs.live.LiveView` is closed by its owner)."""
        if self.writer is not None:
            self.writer.close()
