"""Salvaging a log whose writer was killed: read forward, keep what is complete, rewrite indexed.

A process killed with SIGKILL leaves an MCAP file without summary and footer, and maybe with a
half-written chunk at the end, so the indexed reader refuses it. Reading it as a stream (the
non-seeking way, in file order rather than log-time order) yields every complete record; each
chunk is decompressed and CRC-checked on its own so one damaged chunk costs only its messages.
The first unreadable record ends the scan (the rest of the file is the torn tail).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from flight_logs.errors import LogReadError, LogWriteError, UsageError
from flight_logs.reader import CORRUPTION_ERRORS, check_magic


@dataclass
class RecoveryReport:
    """What :func:`recover` kept and lost."""

    source: Path
    output: Path
    messages: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    chunks: int = 0
    bad_chunks: int = 0
    orphan_messages: int = 0
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    had_footer: bool = False
    tail_error: str | None = None
    counts: dict[str, int] = field(default_factory=dict)


def default_output(source: Path) -> Path:
    """``flight.mcap`` → ``flight-recovered.mcap`` next to it."""
    return source.with_name(f"{source.stem}-recovered.mcap")


class _Rewriter:
    """Re-registers schemas and channels under fresh ids and copies messages into ``writer``."""

    def __init__(self, writer: Writer, report: RecoveryReport) -> None:
        self.writer = writer
        self.report = report
        self.schemas: dict[int, int] = {0: 0}
        self.channels: dict[int, int] = {}
        self.topics: dict[int, str] = {}

    def add(self, record: object) -> None:
        w, r = self.writer, self.report
        if isinstance(record, Schema) and record.id not in self.schemas:
            self.schemas[record.id] = w.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel) and record.id not in self.channels:
            if record.schema_id not in self.schemas:
                return  # its schema was in a lost chunk
            self.channels[record.id] = w.register_channel(
                record.topic, record.message_encoding, self.schemas[record.schema_id], record.metadata)
            self.topics[record.id] = record.topic
            r.channels += 1
        elif isinstance(record, Message):
            self._message(record)
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, record.metadata)
            r.metadata += 1
        elif isinstance(record, Attachment):
            w.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                             record.data)
            r.attachments += 1

    def _message(self, m: Message) -> None:
        r = self.report
        channel_id = self.channels.get(m.channel_id)
        if channel_id is None:
            r.orphan_messages += 1
            return
        self.writer.add_message(channel_id, m.log_time, m.data, m.publish_time, m.sequence)
        r.messages += 1
        topic = self.topics[m.channel_id]
        r.counts[topic] = r.counts.get(topic, 0) + 1
        r.first_log_time_ns = m.log_time if r.first_log_time_ns is None else min(r.first_log_time_ns,
                                                                                 m.log_time)
        r.last_log_time_ns = m.log_time if r.last_log_time_ns is None else max(r.last_log_time_ns,
                                                                               m.log_time)


def _scan(source: Path, rewriter: _Rewriter) -> None:
    report = rewriter.report
    size = source.stat().st_size
    with open(source, "rb") as stream:
        check_magic_only(source, stream, size)
        records = StreamReader(stream, emit_chunks=True, record_size_limit=size).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except CORRUPTION_ERRORS as exc:  # the torn tail of a killed writer
                report.tail_error = f"{type(exc).__name__}: {exc}"[:200]
                return
            if isinstance(record, Chunk):
                report.chunks += 1
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except CORRUPTION_ERRORS:
                    report.bad_chunks += 1
                    continue
                for item in inner:
                    rewriter.add(item)
            else:
                report.had_footer |= isinstance(record, Footer)
                rewriter.add(record)


def check_magic_only(path: Path, stream: IO[bytes], size: int) -> None:
    """Like the reader's check, but an unfinished file is exactly what we are here for."""
    try:
        check_magic(path, stream, size)
    except LogReadError as exc:
        if not exc.recoverable:
            raise
    stream.seek(0)


def recover(source: str | os.PathLike[str], output: str | os.PathLike[str] | None = None) -> RecoveryReport:
    """Rewrite every complete message, channel, metadata record and attachment of ``source``
    into a new, finished and indexed MCAP file ``output`` (default ``<stem>-recovered.mcap``)."""
    src = Path(source)
    out = Path(output) if output is not None else default_output(src)
    if not src.is_file():
        raise LogReadError(src, "no such file")
    if out.exists() and out.resolve() == src.resolve():
        raise UsageError(f"recover: the output {out} must differ from the input")
    report = RecoveryReport(src, out)
    tmp = out.with_name(out.name + ".part")
    try:
        stream = open(tmp, "wb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise LogWriteError(out, exc.strerror or str(exc)) from None
    try:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="flight_logs recover")
        _scan(src, _Rewriter(writer, report))
        writer.finish()
        stream.close()
        os.replace(tmp, out)
    except OSError as exc:
        raise LogWriteError(out, exc.strerror or str(exc)) from None
    finally:
        stream.close()
        if tmp.exists():
            tmp.unlink()
    return report
