"""``FlightLogWriter``: one MCAP file per process run, written by a background thread.

The calling thread (the control loop) only converts a payload to JSON bytes and appends it to a
deque: it never waits on disk. A bounded queue counts drops instead of blocking when the disk
falls behind. See :mod:`flight_logs.topics` for the channel layout.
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
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER

from flight_logs import schemas, sink, topics
from flight_logs.encoding import (
    check_time_ns,
    encode_json,
    encode_payload,
    metadata_value,
    stamp_from_ns,
    to_json_value,
)
from flight_logs.errors import LogWriteError, PayloadError, UsageError
from flight_logs.runinfo import media_type_for, run_metadata

_ROLE = re.compile(r"^[A-Za-z0-9_]+$")
_MSG_NAME = re.compile(r"^[A-Z0-9_]+$")
_CLOSE_TIMEOUT_S = 30.0
DEFAULT_MAX_QUEUED = 100_000
_TIME_LIMIT_NS = 2**64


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


class FlightLogWriter:
    """Records one process run into an MCAP file; satisfies :class:`flight_logs.Recorder`.

    Create it with :meth:`create`. All ``log_time_ns`` are the caller's clock (the vehicle's in
    lockstep simulation, wall clock otherwise); publish times are the wall clock at enqueue.
    """

    def __init__(self, path: Path, stream: IO[bytes], chunk_size: int, flush_interval_s: float,
                 max_queued: int, on_error: Callable[[str], None] | None = None) -> None:
        self.path = path
        self._stream = stream
        self._queue: collections.deque[tuple[Any, ...]] = collections.deque()
        self._max_queued = max_queued
        self._known_topics: set[str] = set()
        # Per (direction, message name): the raw and decoded topics, validated once.
        self._routes: dict[tuple[str, Any, bool], tuple[str, str | None]] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._queued = 0
        self._dropped = 0
        self._bytes_queued = 0
        self._enqueue_ns = 0
        self._calls = 0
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

    # -- producers' API -------------------------------------------------------------------------

    def write_mavlink(self, direction: str, data: bytes, log_time_ns: int,
                      decoded: Mapping[str, Any] | None = None, msg_name: str | None = None) -> None:
        """Record one datagram's exact bytes on ``/mavlink/<direction>``, and its decoded fields.

        ``decoded`` (pymavlink's ``msg.to_dict()``) goes to ``/mavlink/<direction>/<msg_name>`` as
        JSON; ``msg_name`` defaults to ``decoded["mavpackettype"]``.
        """
        t0 = time.perf_counter_ns()
        if not isinstance(data, bytes | bytearray | memoryview):
            raise PayloadError(f"data must be bytes, got {type(data).__name__}")
        if log_time_ns.__class__ is not int or not 0 <= log_time_ns < _TIME_LIMIT_NS:
            log_time_ns = check_time_ns(log_time_ns)
        name = None
        if decoded is not None:
            name = msg_name if msg_name is not None else decoded.get("mavpackettype")
        route = self._routes.get((direction, name, decoded is not None))
        if route is None:  # validate everything before queueing anything
            route = self._route(direction, name, decoded is not None)
        raw_topic, topic = route
        if decoded is not None:
            payload = _with_stamp(decoded, log_time_ns)
            data_json = encode_payload(payload)
        publish_ns = time.time_ns()
        if raw_topic not in self._known_topics:
            self._declare(raw_topic, topics.MAVLINK_ENCODING, None, None,
                          {"mavlink_version": "2", "dialect": "common"})
        self._put(raw_topic, log_time_ns, publish_ns, bytes(data))
        if decoded is not None:
            if topic not in self._known_topics:
                schema_name = f"mavlink.{name}"
                self._declare(topic, schemas.MESSAGE_ENCODING, schema_name,
                              schemas.derive_schema(to_json_value(payload), schema_name), {})
            self._put(topic, log_time_ns, publish_ns, data_json)
        self._account(t0)

    def _route(self, direction: str, name: Any, with_decoded: bool) -> tuple[str, str | None]:
        """The topics of a (direction, message name) seen for the first time, validated."""
        if direction not in topics.DIRECTIONS:
            raise PayloadError(f"direction must be one of {topics.DIRECTIONS}, got {direction!r}")
        topic = None
        if with_decoded:
            if not isinstance(name, str) or not _MSG_NAME.match(name):
                raise PayloadError(f"msg_name must be a MAVLink message name like 'HEARTBEAT', "
                                   f"got {name!r}")
            topic = topics.mavlink_decoded_topic(direction, name)
        route = (topics.mavlink_topic(direction), topic)
        self._routes[(direction, name, with_decoded)] = route
        return route

    def write_json(self, topic: str, payload: Mapping[str, Any], log_time_ns: int,
                   schema_name: str | None = None, schema: Mapping[str, Any] | None = None) -> None:
        """Record ``payload`` as JSON on ``topic``; ``stamp`` is added from the log time if absent.

        The channel's schema is ``schema`` if given, else the documented schema of a known topic
        (:data:`flight_logs.schemas.TOPIC_SCHEMAS`), else one derived from this first payload.
        """
        t0 = time.perf_counter_ns()
        if not isinstance(topic, str) or not topic:
            raise PayloadError(f"topic must be a non-empty string, got {topic!r}")
        log_time_ns = check_time_ns(log_time_ns)
        body = _with_stamp(payload, log_time_ns)
        data = encode_payload(body)
        if topic not in self._known_topics:
            self._declare_json(topic, to_json_value(body), schema_name, schema)
        self._put(topic, log_time_ns, time.time_ns(), data)
        self._account(t0)

    def write_pose(self, topic: str, position_m: Sequence[float], q_wxyz: Sequence[float],
                   frame_id: str, log_time_ns: int) -> None:
        """Record a ``foxglove.PoseInFrame`` (position in m, quaternion w, x, y, z)."""
        t0 = time.perf_counter_ns()
        log_time_ns = check_time_ns(log_time_ns)
        body = {"timestamp": stamp_from_ns(log_time_ns), "frame_id": str(frame_id),
                "pose": _pose(position_m, q_wxyz)}
        self._write_foxglove(topic, schemas.POSE_IN_FRAME, body, log_time_ns)
        self._account(t0)

    def write_poses(self, topic: str, positions: Any, quaternions: Any, frame_id: str,
                    log_time_ns: int) -> None:
        """Record a ``foxglove.PosesInFrame``: N positions (N×3, m) and N quaternions (N×4, wxyz)
        or one quaternion (4,) shared by all poses — e.g. the NMPC's predicted path."""
        t0 = time.perf_counter_ns()
        log_time_ns = check_time_ns(log_time_ns)
        try:
            p = np.asarray(positions, dtype=float).reshape(-1, 3)
            q = np.asarray(quaternions, dtype=float)
            q = np.broadcast_to(q, (len(p), 4)) if q.shape == (4,) else q.reshape(-1, 4)
        except (TypeError, ValueError) as exc:
            raise PayloadError(f"write_poses: positions must be N×3, quaternions N×4 or 4 ({exc})") from None
        if len(q) != len(p):
            raise PayloadError(f"write_poses: {len(p)} positions but {len(q)} quaternions")
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            raise PayloadError("write_poses: positions and quaternions must be finite")
        body = {"timestamp": stamp_from_ns(log_time_ns), "frame_id": str(frame_id),
                "poses": [{"position": {"x": x, "y": y, "z": z},
                           "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}
                          for (x, y, z), (qw, qx, qy, qz) in zip(p.tolist(), q.tolist(), strict=True)]}
        self._write_foxglove(topic, schemas.POSES_IN_FRAME, body, log_time_ns)
        self._account(t0)

    def write_log(self, level: str, message: str, name: str, log_time_ns: int) -> None:
        """Record a ``foxglove.Log`` line on ``/log``; ``level`` is debug/info/warning/error/fatal."""
        t0 = time.perf_counter_ns()
        log_time_ns = check_time_ns(log_time_ns)
        level_id = schemas.LOG_LEVELS.get(str(level).lower())
        if level_id is None:
            raise PayloadError(f"log level must be one of debug, info, warning, error, fatal; "
                               f"got {level!r}")
        body = {"timestamp": stamp_from_ns(log_time_ns), "level": level_id, "message": str(message),
                "name": str(name), "file": "", "line": 0}
        self._write_foxglove(topics.LOG, schemas.LOG, body, log_time_ns)
        self._account(t0)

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

    def _write_foxglove(self, topic: str, schema_name: str, body: dict[str, Any], log_time_ns: int) -> None:
        if topic not in self._known_topics:
            self._declare(topic, schemas.MESSAGE_ENCODING, schema_name,
                          schemas.FOXGLOVE_SCHEMAS[schema_name], {})
        self._put(topic, log_time_ns, time.time_ns(), encode_payload(body))

    def _declare_json(self, topic: str, body: dict[str, Any], schema_name: str | None,
                      schema: Mapping[str, Any] | None) -> None:
        if schema is None and topic in schemas.TOPIC_SCHEMAS:
            known_name, known = schemas.TOPIC_SCHEMAS[topic]
            schema_name, schema = schema_name or known_name, known
        name = schema_name or schemas.schema_title(topic)
        if schema is None:
            schema = schemas.derive_schema(body, name)
        self._declare(topic, schemas.MESSAGE_ENCODING, name, schema, {})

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

    def _put(self, topic: str, log_time_ns: int, publish_ns: int, data: bytes) -> None:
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

    def _account(self, t0_ns: int) -> None:
        self._enqueue_ns += time.perf_counter_ns() - t0_ns
        self._calls += 1


def _with_stamp(payload: Mapping[str, Any], log_time_ns: int) -> Mapping[str, Any]:
    """The payload with ``stamp`` = its log time unless the producer set one (shallow copy)."""
    if not isinstance(payload, Mapping):
        raise PayloadError(f"payload must be a dict, got {type(payload).__name__}")
    return payload if "stamp" in payload else {**payload, "stamp": stamp_from_ns(log_time_ns)}


def _pose(position_m: Sequence[float], q_wxyz: Sequence[float]) -> dict[str, Any]:
    try:
        x, y, z = (float(v) for v in position_m)
        qw, qx, qy, qz = (float(v) for v in q_wxyz)
    except (TypeError, ValueError) as exc:
        raise PayloadError(f"a pose needs 3 position and 4 quaternion (w, x, y, z) numbers ({exc})") from None
    # Foxglove's pose fields are plain numbers: a NaN pose is refused rather than logged.
    if not all(math.isfinite(v) for v in (x, y, z, qw, qx, qy, qz)):
        raise PayloadError(f"position and quaternion must be finite, got {(x, y, z)}, {(qw, qx, qy, qz)}")
    return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}
