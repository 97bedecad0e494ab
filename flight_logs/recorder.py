"""The recorder interface the controller and the stub code against, and its no-op twin.

Producers take a :class:`Recorder`; they get a :class:`~flight_logs.writer.FlightLogWriter` when
``--log DIR`` is given and a :class:`NullRecorder` otherwise, so no call site tests for logging.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Recorder(Protocol):
    """What a producer may call. All times are integer nanoseconds of the producer's clock."""

    def write_mavlink(self, direction: str, data: bytes, log_time_ns: int,
                      decoded: Mapping[str, Any] | None = None, msg_name: str | None = None) -> None:
        ...

    def write_json(self, topic: str, payload: Mapping[str, Any], log_time_ns: int,
                   schema_name: str | None = None, schema: Mapping[str, Any] | None = None) -> None:
        ...

    def write_pose(self, topic: str, position_m: Sequence[float], q_wxyz: Sequence[float],
                   frame_id: str, log_time_ns: int) -> None:
        ...

    def write_poses(self, topic: str, positions: Any, quaternions: Any, frame_id: str,
                    log_time_ns: int) -> None:
        ...

    def write_log(self, level: str, message: str, name: str, log_time_ns: int) -> None:
        ...

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        ...

    def add_attachment(self, name: str, data: bytes, media_type: str) -> None:
        ...

    def stats(self) -> dict[str, Any]:
        ...

    def flush(self) -> None:
        ...

    def close(self) -> None:
        ...


class NullRecorder:
    """A :class:`Recorder` that records nothing (logging disabled)."""

    path = None

    def write_mavlink(self, direction: str, data: bytes, log_time_ns: int,
                      decoded: Mapping[str, Any] | None = None, msg_name: str | None = None) -> None:
        """Do nothing."""

    def write_json(self, topic: str, payload: Mapping[str, Any], log_time_ns: int,
                   schema_name: str | None = None, schema: Mapping[str, Any] | None = None) -> None:
        """Do nothing."""

    def write_pose(self, topic: str, position_m: Sequence[float], q_wxyz: Sequence[float],
                   frame_id: str, log_time_ns: int) -> None:
        """Do nothing."""

    def write_poses(self, topic: str, positions: Any, quaternions: Any, frame_id: str,
                    log_time_ns: int) -> None:
        """Do nothing."""

    def write_log(self, level: str, message: str, name: str, log_time_ns: int) -> None:
        """Do nothing."""

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Do nothing."""

    def add_attachment(self, name: str, data: bytes, media_type: str) -> None:
        """Do nothing."""

    def stats(self) -> dict[str, Any]:
        """Nothing queued, nothing written."""
        return {"queued": 0, "written": 0, "dropped": 0, "bytes_queued": 0, "bytes_written": 0,
                "mean_enqueue_us": 0.0, "error": None}

    def flush(self) -> None:
        """Do nothing."""

    def close(self) -> None:
        """Do nothing."""

    def __enter__(self) -> NullRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
