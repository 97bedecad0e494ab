"""Reading flight logs: channels, metadata, attachments and messages with decoded JSON.

Every way a file can be unreadable (empty, not MCAP, truncated, corrupt chunk) becomes one
:class:`~flight_logs.errors.LogReadError`, with a ``recover`` hint when the file is an MCAP file
that ``flight-log recover`` may salvage.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import zstandard
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import MAGIC_SIZE
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC

from flight_logs.errors import LogReadError

# What the mcap library raises on damaged bytes (it has no single root for them).
CORRUPTION_ERRORS = (McapError, ValueError, struct.error, EOFError, KeyError, IndexError,
                     zstandard.ZstdError, MemoryError, OverflowError)


@dataclass(frozen=True)
class ChannelInfo:
    """One channel: topic, encodings, schema (parsed JSON Schema or None) and message count."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str | None
    schema: dict[str, Any] | None
    message_count: int


@dataclass(frozen=True)
class LogMessage:
    """One message; ``payload`` is the decoded JSON, or None for raw (``mavlink``) channels."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    payload: Any


@dataclass(frozen=True)
class AttachmentInfo:
    """An attachment of a log: its name, media type, log time and bytes."""
    name: str
    media_type: str
    log_time_ns: int
    data: bytes


def check_magic(path: Path, stream: IO[bytes], size: int) -> None:
    """Tell an empty file, a non-MCAP file and an unfinished MCAP file apart."""
    if size == 0:
        raise LogReadError(path, "empty file, not an MCAP flight log")
    head = stream.read(MAGIC_SIZE)
    if head != MCAP0_MAGIC[: len(head)] or len(head) < MAGIC_SIZE:
        raise LogReadError(path, "not an MCAP file (wrong magic bytes)")
    stream.seek(-MAGIC_SIZE, os.SEEK_END)
    if size < 2 * MAGIC_SIZE or stream.read(MAGIC_SIZE) != MCAP0_MAGIC:
        raise LogReadError(path, "truncated or unfinished MCAP file (no footer: the writer did not "
                           "close it)", recoverable=True)
    stream.seek(0)


class FlightLog:
    """An open, finished flight log. Use :func:`open_log` (a context manager)."""

    def __init__(self, path: Path, stream: IO[bytes]) -> None:
        self.path = path
        self._stream = stream
        size = os.fstat(stream.fileno()).st_size
        check_magic(path, stream, size)
        self._reader = SeekingReader(stream, validate_crcs=True, record_size_limit=size)
        try:
            summary = self._reader.get_summary()
        except CORRUPTION_ERRORS as exc:
            raise self._corrupt(exc) from None
        if summary is None:
            raise LogReadError(path, "MCAP file without a summary section (no index)", recoverable=True)
        self._summary: Summary = summary

    # -- summary --------------------------------------------------------------------------------

    @property
    def start_ns(self) -> int:
        stats = self._summary.statistics
        return stats.message_start_time if stats and stats.message_count else 0

    @property
    def end_ns(self) -> int:
        stats = self._summary.statistics
        return stats.message_end_time if stats and stats.message_count else 0

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def message_count(self) -> int:
        stats = self._summary.statistics
        return stats.message_count if stats else 0

    def channels(self) -> list[ChannelInfo]:
        """All channels in id order, with their message counts from the statistics record."""
        counts = self._summary.statistics.channel_message_counts if self._summary.statistics else {}
        return [self._channel_info(ch, counts.get(ch.id, 0)) for ch in
                sorted(self._summary.channels.values(), key=lambda c: c.id)]

    def topics(self) -> list[str]:
        return [c.topic for c in self.channels()]

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (a later record of the same name wins)."""
        try:
            return {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        except CORRUPTION_ERRORS as exc:
            raise self._corrupt(exc) from None

    def attachments(self) -> list[AttachmentInfo]:
        try:
            return [AttachmentInfo(a.name, a.media_type, a.log_time, a.data)
                    for a in self._reader.iter_attachments()]
        except CORRUPTION_ERRORS as exc:
            raise self._corrupt(exc) from None

    # -- messages -------------------------------------------------------------------------------

    def messages(self, topics: str | Iterable[str] | None = None,
                 log_time_order: bool = True) -> Iterator[LogMessage]:
        """Messages of ``topics`` (all if None), JSON payloads decoded, in log-time order."""
        wanted = [topics] if isinstance(topics, str) else (None if topics is None else list(topics))
        iterator = self._reader.iter_messages(topics=wanted, log_time_order=log_time_order)
        while True:
            try:
                schema, channel, message = next(iterator)
                yield self._message(schema, channel, message)
            except StopIteration:
                return
            except CORRUPTION_ERRORS as exc:
                raise self._corrupt(exc) from None

    def payloads(self, topic: str) -> list[tuple[int, Any]]:
        """``[(log_time_ns, payload), ...]`` of one JSON topic (empty if absent)."""
        if topic not in self.topics():
            return []
        return [(m.log_time_ns, m.payload) for m in self.messages(topic)]

    def verify(self) -> int:
        """Decompress and CRC-check every chunk, decode every JSON message; return the count."""
        return sum(1 for _ in self.messages(log_time_order=False))

    # -- plumbing -------------------------------------------------------------------------------

    def _message(self, schema: Schema | None, channel: Channel, message: Message) -> LogMessage:
        payload = None
        if channel.message_encoding == "json":
            try:
                payload = json.loads(message.data)
            except ValueError as exc:
                raise LogReadError(self.path, f"message on {channel.topic} at {message.log_time} ns "
                                   f"is not valid JSON ({exc})") from None
        return LogMessage(channel.topic, message.log_time, message.publish_time, message.sequence,
                          message.data, payload)

    def _channel_info(self, channel: Channel, count: int) -> ChannelInfo:
        schema = self._summary.schemas.get(channel.schema_id)
        parsed = None
        if schema is not None and schema.encoding == "jsonschema":
            try:
                parsed = json.loads(schema.data)
            except ValueError:
                parsed = None
        return ChannelInfo(channel.id, channel.topic, channel.message_encoding,
                           schema.name if schema else None, parsed, count)

    def _corrupt(self, exc: BaseException) -> LogReadError:
        detail = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        return LogReadError(self.path, f"corrupt MCAP file ({detail})", recoverable=True)

    def close(self) -> None:
        self._stream.close()

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def open_log(path: str | os.PathLike[str]) -> FlightLog:
    """Open a finished flight log for reading; :class:`LogReadError` if it is not one."""
    p = Path(path)
    try:
        stream = open(p, "rb")  # noqa: SIM115 - owned by the FlightLog
    except OSError as exc:
        raise LogReadError(p, exc.strerror or str(exc)) from None
    try:
        return FlightLog(p, stream)
    except BaseException:
        stream.close()
        raise
