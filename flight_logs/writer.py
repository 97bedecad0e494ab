"""``FlightLogWriter``: one MCAP file per process run, written by a background thread.

The calling thread (the control loop) only converts a payload to JSON bytes
(:class:`~flight_logs.encoder.RecordEncoder`) and appends it to a deque: it never waits on disk.
A bounded queue counts drops instead of blocking when the disk falls behind. See
:mod:`flight_logs.topics` for the channel layout.

A :attr:`FlightLogWriter.mirror` (the live view's sink) gets every channel and message the file
gets, as the same bytes: what is watched live is what is logged, at no second encoding.
"""

from __future__ import annotations

import atexit
import collections
import math
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.writer import LIBRARY_IDENTIFIER

from flight_logs import sink, topics
from flight_logs.encoder import Mirror, RecordEncoder
from flight_logs.encoding import encode_json, metadata_value
from flight_logs.errors import LogWriteError, PayloadError, UsageError
from flight_logs.runinfo import media_type_for, run_metadata

_ROLE = re.compile(r"^[A-Za-z0-9_]+$")
_CLOSE_TIMEOUT_S = 30.0
DEFAULT_MAX_QUEUED = 100_000


def log_file_name(role: str, start_time_ns: int, pid: int, attempt: int = 0) -> str:
    """``role-YYYYmmdd-HHMMSS-pid.mcap`` (UTC); ``-N`` appended only on a name collision."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(start_time_ns / 1e9))
    suffix = f"-{attempt}" if attempt else ""
    return f"{role}-{stamp}-{pid}{suffix}.mcap"


def _open_new_file(out_dir: Path, role: str, start_time_ns: int) -> tuple[Path, IO[bytes]]:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        for attempt in range(100):
            path = out_dir / log_file_name(role, start_time_ns, os.getpid(), attempt)
            try:
                return path, open(path, "xb")
            except FileExistsError:
                continue
    except OSError as exc:
        raise LogWriteError(out_dir, exc.strerror or str(exc)) from None
    raise LogWriteError(out_dir, "no free file name after 100 attempts")


class FlightLogWriter(RecordEncoder):
    """Records one process run into an MCAP file; satisfies :class:`flight_logs.Recorder`.

    Create it with :meth:`create`. All ``log_time_ns`` are the caller's clock (the vehicle's in
    lockstep simulation, wall clock otherwise); publish times are the wall clock at enqueue.
    """

    mirror: Mirror | None = None  # gets each channel and message too (set before the first write)

    def __init__(self, path: Path, stream: IO[bytes], chunk_size: int, flush_interval_s: float,
                 max_queued: int, on_error: Callable[[str], None] | None = None) -> None:
        super().__init__()
        self.path = path
        self._stream = stream
        self._queue: collections.deque[tuple[Any, ...]] = collections.deque()
        self._max_queued = max_queued
        self._lock = threading.Lock()
        self._closed = False
        self._queued = 0
        self._dropped = 0
        self._bytes_queued = 0
        library = f"flight_logs; {LIBRARY_IDENTIFIER}"
        try:
            self._sink = sink.LogSink(stream, self._queue, chunk_size, flush_interval_s, library,
                                      on_error=None if on_error is None else self._reporter(on_error))
        except OSError as exc:
            stream.close()
            raise LogWriteError(path, exc.strerror or str(exc)) from None
        self._sink.start()
        atexit.register(self._close_at_exit)

    @classmethod
    def create(cls, out_dir: str | os.PathLike[str], role: str = topics.ROLE_CONTROLLER,
               metadata: Mapping[str, Any] | None = None, attachments: Mapping[str, bytes] | None = None,
               chunk_size: int = 1 << 20, flush_interval_s: float = 1.0,
               max_queued: int = DEFAULT_MAX_QUEUED,
               on_error: Callable[[str], None] | None = None) -> FlightLogWriter:
        """Create ``out_dir`` (parents too) and start ``role-YYYYmmdd-HHMMSS-pid.mcap`` in it.

        ``metadata`` joins the ``run`` record (non-string values JSON-encoded); ``attachments``
        (name → bytes, e.g. the configuration and parameter files) are stored with a media type
        guessed from the name. Raises :class:`LogWriteError` if the directory is not writable.

        A failure later on (disk full, I/O error, the file deleted) never reaches the producers:
        later messages are dropped, :attr:`error` says why, ``on_error(message)`` is called once
        (from the writer thread, so it must be quick) and :meth:`close` raises it.
        """
        if not isinstance(role, str) or not _ROLE.match(role):
            raise UsageError(f"role must be letters, digits or '_', e.g. 'controller', got {role!r}")
        if not (chunk_size > 0 and flush_interval_s > 0 and max_queued > 0):
            raise UsageError(f"chunk_size ({chunk_size}), flush_interval_s ({flush_interval_s}) and "
                             f"max_queued ({max_queued}) must be positive")
        start_time_ns = time.time_ns()
        run = run_metadata(role, start_time_ns, metadata or {})  # bad metadata fails before the file
        for name, data in (attachments or {}).items():
            if not isinstance(data, bytes | bytearray | memoryview):
                raise PayloadError(f"attachment {name!r}: data must be bytes, got {type(data).__name__}")
        path, stream = _open_new_file(Path(out_dir), role, start_time_ns)
        log = cls(path, stream, chunk_size, flush_interval_s, max_queued, on_error)
        log.add_metadata(topics.RUN_METADATA, run)
        for name, data in (attachments or {}).items():
            log.add_attachment(name, data, media_type_for(name))
        return log

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Add a metadata record (values that are not strings are JSON-encoded)."""
        record = {str(k): metadata_value(v) for k, v in data.items()}
        self._put_control((sink.METADATA, str(name), record))

    def add_attachment(self, name: str, data: bytes, media_type: str) -> None:
        """Attach a file (configuration, parameters, ...) to the log."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise PayloadError(f"attachment {name!r}: data must be bytes, got {type(data).__name__}")
        now_ns = time.time_ns()
        self._put_control((sink.ATTACHMENT, str(name), str(media_type), bytes(data), now_ns, now_ns))

    # -- bookkeeping ----------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Counters: messages queued/written/dropped, bytes queued and in the file, enqueue cost."""
        try:
            bytes_written = os.path.getsize(self.path)
        except OSError:
            bytes_written = 0
        return {
            "queued": self._queued,
            "written": self._sink.written,
            "dropped": self._dropped + self._sink.dropped,
            "bytes_queued": self._bytes_queued,
            "bytes_written": bytes_written,
            "mean_enqueue_us": self._enqueue_ns / self._calls / 1e3 if self._calls else 0.0,
            "queue_depth": len(self._queue),
            "error": self._sink.error,
        }

    @property
    def error(self) -> str | None:
        """Why writing failed (``"cannot write PATH: REASON"``), or None while the log is fine."""
        reason = self._sink.error
        return None if reason is None else str(LogWriteError(self.path, reason))

    def _reporter(self, on_error: Callable[[str], None]) -> Callable[[str], None]:
        return lambda reason: on_error(str(LogWriteError(self.path, reason)))

    def close(self) -> None:
        """Write what is queued, finish the file (summary, indexes) and close it. Idempotent.

        Raises :class:`LogWriteError` (once) if writing failed at any point.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
        atexit.unregister(self._close_at_exit)
        self._sink.stop()
        self._sink.join(_CLOSE_TIMEOUT_S)
        if self._sink.is_alive():
            raise LogWriteError(self.path, f"the writer thread did not finish within {_CLOSE_TIMEOUT_S} s")
        try:
            self._stream.close()
        except OSError as exc:
            raise LogWriteError(self.path, exc.strerror or str(exc)) from None
        if self._sink.error is not None:
            raise LogWriteError(self.path, self._sink.error)

    def flush(self) -> None:
        """Ask the writer thread to finish the open chunk and flush the file soon (non-blocking)."""
        self._put_control((sink.FLUSH,))

    def write_queued(self, max_items: int = 8) -> int:
        """Write up to ``max_items`` queued records now, on the calling thread; how many.

        For a producer with idle moments (a lockstep loop waiting for the vehicle): writing
        there costs it nothing, where the writer thread would contend for the GIL while the
        producer computes. See :attr:`owner_delay_s`.
        """
        if max_items <= 0:
            return 0
        return self._sink.write_some(int(max_items))

    @property
    def owner_delay_s(self) -> float | None:
        """None (default): the writer thread writes every record at once. A number: it leaves
        records younger than that to the producer's :meth:`write_queued` and writes only those
        that waited longer (at most this plus its poll interval, well under the flush interval).
        A killed process then loses at most the flush interval plus this delay of records."""
        return self._sink.owner_delay_s

    @owner_delay_s.setter
    def owner_delay_s(self, delay_s: float | None) -> None:
        if delay_s is not None and not (math.isfinite(delay_s) and 0.0 <= delay_s <= 1.0):
            raise UsageError(f"owner_delay_s must be None or a number of seconds in [0, 1], got {delay_s!r}")
        self._sink.owner_delay_s = None if delay_s is None else float(delay_s)

    def _close_at_exit(self) -> None:
        """A producer that forgot :meth:`close` still leaves a finished file at interpreter exit."""
        try:
            self.close()
        except LogWriteError as exc:
            print(f"flight_logs: {exc}", file=sys.stderr)

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- internals ------------------------------------------------------------------------------

    def _declare(self, topic: str, encoding: str, schema_name: str | None,
                 schema: Mapping[str, Any] | None, metadata: dict[str, str]) -> None:
        """Queue the channel before its first message; the topic is marked known only after,
        so a concurrent producer of the same topic queues its message behind the channel."""
        schema_bytes = None if schema is None else encode_json(dict(schema))
        with self._lock:
            if topic in self._known_topics:
                return
            self._queue.append((sink.CHANNEL, topic, encoding, schema_name, schema_bytes, metadata))
            self._known_topics.add(topic)
        if self.mirror is not None:
            self.mirror.declare(topic, encoding, schema_name, schema_bytes, metadata)

    def _put(self, topic: str, log_time_ns: int, publish_ns: int, data: bytes) -> None:
        if self.mirror is not None:  # whatever becomes of the file's copy
            self.mirror.put(topic, log_time_ns, publish_ns, data)
        with self._lock:  # uncontended: ~0.1 µs; keeps the bound and counters exact across threads
            if self._closed or len(self._queue) >= self._max_queued:
                self._dropped += 1
                return
            self._queue.append((sink.MESSAGE, topic, log_time_ns, publish_ns, data))
            self._queued += 1
            self._bytes_queued += len(data)

    def _put_control(self, item: tuple[Any, ...]) -> None:
        """Metadata and attachments are never dropped (they are rare and small)."""
        if not self._closed:
            self._queue.append(item)
