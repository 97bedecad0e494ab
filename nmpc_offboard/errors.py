"""The exception hierarchy of nmpc_offboard.

Every error the package raises on purpose derives from :class:`NmpcError`, so the CLI can turn
any of them into one line on stderr and exit code 2. Subclasses also derive from the matching
built-in (``ValueError``...) so callers that do not know our types still catch them sensibly.
"""

from __future__ import annotations


class NmpcError(Exception):
    """Root of every deliberate error of nmpc_offboard."""


class ParamsError(NmpcError, ValueError):
    """A parameter (vehicle, controller, scenario) is missing, unknown or out of range."""

    def __init__(self, field: str, value: object, allowed: str, source: str | None = None):
        self.field = field
        self.value = value
        self.allowed = allowed
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}parameter {field!r} = {value!r} is invalid: {allowed}")


class ConfigFileError(NmpcError, ValueError):
    """A configuration or data file cannot be read or parsed."""

    def __init__(self, path: str, reason: str, line: int | None = None):
        self.path = path
        self.reason = reason
        self.line = line
        at = f":{line}" if line is not None else ""
        super().__init__(f"{path}{at}: {reason}")


class InfeasibleError(NmpcError, ValueError):
    """A constraint set is empty (e.g. rotor limits that admit no hover)."""


class LinkError(NmpcError, ConnectionError):
    """The MAVLink link cannot be opened, or the vehicle is not heard."""


class VehicleRefusedError(NmpcError):
    """The vehicle cannot be flown as asked: an autopilot this controller has no profile for, or
    an output mode whose setpoints it would not obey. Raised before any setpoint is sent."""
