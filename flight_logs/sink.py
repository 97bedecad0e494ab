"""The writer thread: drains the producers' queue into the ``mcap.writer.Writer`` of a log.

``mcap``'s writer is not thread-safe and closing a zstd chunk takes milliseconds, so producers
only append tuples to a deque and this thread drains it, registers schemas and channels on first
use, writes, and flushes (finishing the open chunk) at least every ``flush_interval_s`` so a
killed process loses at most that much.

A producer with idle moments of its own (the lockstep loop waiting for the vehicle's next
sample) can write the queue itself (:meth:`LogSink.write_some`) instead: a second thread
drawing on the same GIL delays the control thread whenever both want it (~8 % of the
lockstep demo's step, measured). With ``owner_delay_s`` set, this thread leaves the records younger than
that to the owner and writes only what waited longer (a busy owner), so nothing waits long.
Either way one lock keeps a single writer at a time and the queue's order.
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
import time
from collections.abc import Callable
from typing import IO, Any

from mcap.writer import CompressionType, Writer

# Queue item kinds (first tuple element).
CHANNEL = "channel"      # (CHANNEL, topic, message_encoding, schema_name, schema_bytes | None, metadata)
MESSAGE = "message"      # (MESSAGE, topic, log_time_ns, publish_time_ns, data)
METADATA = "metadata"    # (METADATA, name, dict[str, str])
ATTACHMENT = "attachment"  # (ATTACHMENT, name, media_type, data, log_time_ns, create_time_ns)
FLUSH = "flush"          # (FLUSH,): finish the open chunk and flush the file now

_POLL_S = 0.02
# Items written between voluntary GIL releases: the control thread waiting for the GIL then
# waits for one batch (well under a millisecond), not for the interpreter's 5 ms switch interval.
_BATCH = 16


class LogSink(threading.Thread):
    """Drains ``queue`` into an MCAP ``Writer`` on ``stream`` until :meth:`stop` is called."""

    def __init__(self, stream: IO[bytes], queue: collections.deque[tuple[Any, ...]], chunk_size: int,
                 flush_interval_s: float, library: str,
                 on_error: Callable[[str], None] | None = None) -> None:
        super().__init__(name="flight-log-writer", daemon=True)
        self._stream = stream
        self._write_lock = threading.Lock()  # one writer at a time: this thread or the owner
        self.owner_delay_s: float | None = None  # set by FlightLogWriter.owner_delay_s
        self._on_error = on_error
        self._queue = queue
        self._flush_interval_s = flush_interval_s
        self._stop_requested = threading.Event()
        self._writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=library)
        self._schema_ids: dict[tuple[str, bytes], int] = {}
        self._channel_ids: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._unflushed = 0
        self.written = 0
        self.dropped = 0
        self.error: str | None = None

    def stop(self) -> None:
        """Ask the thread to write what is queued, finish the file and end."""
        self._stop_requested.set()

    def run(self) -> None:
        last_flush_s = time.monotonic()
        while True:
            stopping = self._stop_requested.is_set()
            self._drain()
            now_s = time.monotonic()
            if now_s - last_flush_s >= self._flush_interval_s:
                with self._write_lock:
                    if self._unflushed:
                        self._guarded(self._writer.flush)
                        self._unflushed = 0
                    self._check_file()
                last_flush_s = now_s
            if stopping and not self._queue:
                break
            self._stop_requested.wait(_POLL_S)
        with self._write_lock:
            self._guarded(self._writer.finish)

    def write_some(self, max_items: int) -> int:
        """Write up to ``max_items`` queued records now, on the calling thread; how many. 0
        while this thread holds the writer (a flush compresses a chunk for milliseconds): the
        caller has better to do than wait for it."""
        done = 0
        while done < max_items and self._write_next(None, wait=False):
            done += 1
        return done

    def _drain(self) -> None:
        delay = self.owner_delay_s
        done = 0
        while True:
            # Everything when stopping; else what the owner left for longer than its delay.
            due_ns = None if delay is None or self._stop_requested.is_set() else \
                time.time_ns() - int(delay * 1e9)
            if not self._write_next(due_ns):
                return
            done += 1
            if done % _BATCH == 0:
                time.sleep(0)  # let the producers run

    def _write_next(self, due_before_ns: int | None, wait: bool = True) -> bool:
        """Write the oldest queued item (if it is a message, only if queued before
        ``due_before_ns``, when given); False when there was none to write, or, with ``wait``
        false, when the writer is in use."""
        if not self._write_lock.acquire(blocking=wait):
            return False
        try:
            queue = self._queue
            if not queue:
                return False
            item = queue[0]
            if due_before_ns is not None and item[0] == MESSAGE and item[3] > due_before_ns:
                return False
            queue.popleft()
            if self.error is not None:
                self.dropped += item[0] == MESSAGE
                return True
            self._guarded(self._write_item, item)
            return True
        finally:
            self._write_lock.release()

    def _guarded(self, fn: Any, *args: Any) -> None:
        """Run ``fn``; a failure (disk full, closed stream) is kept, later messages are dropped."""
        if self.error is not None:
            return
        try:
            fn(*args)
        except Exception as exc:  # the thread must never die silently: record and report at close
            self._fail(exc.strerror if isinstance(exc, OSError) and exc.strerror else
                       f"{type(exc).__name__}: {exc}")

    def _fail(self, reason: str) -> None:
        """Keep the first failure, drop what follows, and tell the owner once (``on_error``)."""
        if self.error is not None:
            return
        self.error = reason
        if self._on_error is not None:
            with contextlib.suppress(Exception):  # a broken callback must not kill the thread
                self._on_error(reason)

    def _check_file(self) -> None:
        """A log file deleted under us (its directory removed) takes every write without an error
        and keeps none of it: a link count of 0 is reported as a failure like a full disk."""
        if self.error is not None:
            return
        try:
            links = os.fstat(self._stream.fileno()).st_nlink
        except (AttributeError, OSError, ValueError):  # not a file (tests), or already closed
            return
        if links == 0:
            self._fail("the log file was deleted (its directory removed?)")

    def _write_item(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        self._unflushed += 1
        if kind == MESSAGE:
            _, topic, log_time_ns, publish_time_ns, data = item
            channel_id = self._channel_ids.get(topic)
            if channel_id is None:  # cannot happen through FlightLogWriter; never fatal
                self.dropped += 1
                return
            seq = self._sequence[channel_id] = (self._sequence[channel_id] + 1) & 0xFFFFFFFF
            self._writer.add_message(channel_id, log_time=log_time_ns, data=data,
                                     publish_time=publish_time_ns, sequence=seq)
            self.written += 1
        elif kind == CHANNEL:
            self._register_channel(*item[1:])
        elif kind == METADATA:
            self._writer.add_metadata(item[1], item[2])
        elif kind == FLUSH:
            self._writer.flush()
        elif kind == ATTACHMENT:
            _, name, media_type, data, log_time_ns, create_time_ns = item
            self._writer.add_attachment(create_time=create_time_ns, log_time=log_time_ns, name=name,
                                        media_type=media_type, data=data)

    def _register_channel(self, topic: str, message_encoding: str, schema_name: str | None,
                          schema_bytes: bytes | None, metadata: dict[str, str]) -> None:
        if topic in self._channel_ids:
            return
        schema_id = 0
        if schema_name is not None and schema_bytes is not None:
            key = (schema_name, schema_bytes)
            if key not in self._schema_ids:
                self._schema_ids[key] = self._writer.register_schema(
                    name=schema_name, encoding="jsonschema", data=schema_bytes)
            schema_id = self._schema_ids[key]
        channel_id = self._writer.register_channel(topic=topic, message_encoding=message_encoding,
                                                   schema_id=schema_id, metadata=metadata)
        self._channel_ids[topic] = channel_id
        self._sequence[channel_id] = 0
