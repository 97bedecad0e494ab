"""Exceptions of :mod:`flight_logs`: one root, subclasses that build their message from fields.

The ``flight-log`` CLI turns every :class:`FlightLogError` into one line on stderr and exit code 2.
"""

from __future__ import annotations

from pathlib import Path


class FlightLogError(Exception):
    """Root of every deliberate error raised by :mod:`flight_logs`."""


class UsageError(FlightLogError, ValueError):
    """A command-line argument or an API argument is wrong."""


class PayloadError(FlightLogError, ValueError):
    """A message handed to the recorder cannot be encoded (wrong type, bad timestamp, ...)."""


class LogWriteError(FlightLogError, OSError):
    """A log file cannot be created or written (unwritable directory, disk full, ...)."""

    def __init__(self, path: Path | str, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot write {self.path}: {reason}")


class LogReadError(FlightLogError, ValueError):
    """A file is not a readable flight log: empty, not MCAP, truncated or corrupt.

    ``recoverable`` says whether ``flight-log recover`` may salvage it (an MCAP file whose end or
    indexes are missing or damaged); the message then ends with that hint.
    """

    def __init__(self, path: Path | str, reason: str, recoverable: bool = False) -> None:
        self.path = Path(path)
        self.reason = reason
        self.recoverable = recoverable
        hint = f" (try: flight-log recover {self.path})" if recoverable else ""
        super().__init__(f"{self.path}: {reason}{hint}")
