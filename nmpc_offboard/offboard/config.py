"""The offboard loop's interfaces and settings: what it is given, and how a run can end.

:class:`Link`, :class:`Wire` and :class:`Clock` are the injected I/O (the transport, the codec's
builders, host time); :class:`OffboardConfig` the settings; :class:`Phase` and
:class:`ExitReason` the states of one run of :class:`nmpc_offboard.offboard.loop.OffboardLoop`,
:class:`TickOutcome` what became of one of its flying periods.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Protocol

from nmpc_offboard.control.output import OutputMode, VehicleCommand
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.faults import MotorFault


class Link(Protocol):
    """Datagrams to and from the vehicle (:mod:`nmpc_offboard.mavlink.transport`)."""

    def recv(self, timeout_s: float) -> bytes | None:
        """One datagram, or None when ``timeout_s`` passed without one."""

    def send(self, data: bytes) -> object:
        """Send one datagram (to the vehicle's address, once known); False if it was not sent."""


class Wire(Protocol):
    """The MAVLink codec as the loop uses it (frames ↔ messages, builders)."""

    def decode(self, data: bytes) -> list[Any]:
        """Decoded messages (``.name``, ``.msg``, ``.sysid``, ``.compid``, ``.to_dict()``)."""

    def heartbeat(self) -> tuple[bytes, Any]:
        """Our HEARTBEAT (type ONBOARD_CONTROLLER): (frame, message)."""

    def message(self, msg: Any) -> tuple[bytes, Any]:
        """Any message built elsewhere (a PARAM_REQUEST_READ), framed: (frame, message)."""

    def command_long(self, target_system: int, target_component: int, command: int,
                     params: tuple[float, ...], confirmation: int) -> tuple[bytes, Any]:
        """A COMMAND_LONG: (frame, message)."""

    def setpoint(self, command: VehicleCommand, target_system: int, target_component: int,
                 time_boot_ms: int) -> tuple[bytes, Any]:
        """The setpoint message of the command's output mode: (frame, message)."""


class Clock(Protocol):
    """Host time: monotonic for deadlines, wall clock for log stamps."""

    def monotonic_s(self) -> float: ...

    def wall_ns(self) -> int: ...


class Phase(enum.Enum):
    """The phases of one run, in order (the value is what the status line says)."""
    WAIT_VEHICLE = "waiting for vehicle"
    PREFLIGHT = "streaming"
    REQUEST_OFFBOARD = "requesting OFFBOARD"
    ARMING = "arming"
    WAIT_PILOT = "waiting for OFFBOARD+armed"
    FLYING = "flying"
    HANDBACK = "handing back"
    DONE = "done"

    def label(self, fly_mode: str) -> str:
        """The value with the autopilot's own name for its offboard mode (ArduPilot: GUIDED), so
        the status line and the log name the mode actually requested."""
        return self.value.replace("OFFBOARD", fly_mode)


class TickOutcome(enum.Enum):
    """What became of one flying period, as the safety monitor counts it."""

    OK = "ok"  # the controller's command, computed within the period
    OVERRUN = "overrun"  # the step took longer than the period: the previous plan flew
    SKIPPED = "skipped"  # the loop missed the period entirely
    HOVER = "hover"  # a bad estimate: a hover command flew


class ExitReason(enum.Enum):
    """How a run ended (the value is the summary's ``exit_reason``); :attr:`ok` for a clean end."""
    COMPLETED = "completed"  # the mission (or --duration) ended, control handed back
    INTERRUPTED = "interrupted"  # SIGINT/SIGTERM, control handed back
    LINK_LOST = "link_lost"  # no telemetry for the timeout; stopped commanding
    HANDSHAKE_FAILED = "handshake_failed"  # OFFBOARD or arming refused / not acknowledged
    LEFT_OFFBOARD = "left_offboard"  # the vehicle (failsafe, pilot) took control back
    NO_TELEMETRY = "no_telemetry"  # heartbeats but no usable attitude/position
    ESTIMATOR_UNHEALTHY = "estimator_unhealthy"  # hovered too long on a bad estimate; handed back
    VEHICLE_STALLED = "vehicle_stalled"  # lockstep: heard, but it stopped advancing
    DEADLINE_MISSED = "deadline_missed"  # the step overran too many periods; handed back
    TRACKING_LOST = "tracking_lost"  # the estimate left the reference by too much; handed back

    @property
    def ok(self) -> bool:
        return self in (ExitReason.COMPLETED, ExitReason.INTERRUPTED)


@dataclass(frozen=True)
class OffboardConfig:
    """Settings of the offboard loop (units in the names; times are seconds).

    ``output`` None means the autopilot's default (its profile's best). ``frame`` is where the
    mission is flown: ``"start"`` (the vehicle's start frame, with a take-off), ``"local"`` (the
    autopilot's local frame), None the profile's default. ``rate_hz`` None means 1/Ts.
    ``duration_s`` is mission time after the handshake (None: until stopped; a take-off before
    the mission adds its own). Command timeouts run on the control clock (vehicle time in lockstep); the link
    timeouts on the host's monotonic clock.
    """

    output: OutputMode | None = OutputMode.ROTORS
    frame: str | None = None
    ts_s: float = 0.1
    horizon: int = 10
    rate_hz: float | None = None
    duration_s: float | None = None
    arm: bool = False
    lockstep: bool = False
    target_system: int | None = None
    target_component: int = 1
    heartbeat_timeout_s: float = 10.0
    telemetry_timeout_s: float = 1.0
    preflight_stream_s: float = 1.0
    preflight_timeout_s: float = 10.0
    command_timeout_s: float = 0.5
    command_retries: int = 5
    handback: str = "loiter"
    # Arming refused while the autopilot's pre-arm checks fail (AutopilotProfile.retries_arming):
    # asked again every arm_retry_s until arm_timeout_s after arming began.
    arm_timeout_s: float = 90.0
    arm_retry_s: float = 1.5
    telemetry_rate_hz: float = 50.0
    status_interval_s: float = 0.5
    lockstep_settle_s: float = 0.25
    # Lockstep: no end of step this long after the setpoint → send it again (a lost datagram).
    lockstep_repeat_s: float = 0.3
    unhealthy_handback_s: float = 1.0
    overrun_window: int = 20
    max_overrun_fraction: float = 0.5
    max_tracking_error_m: float = 3.0
    setpoint_copies: int = 3  # real time: each setpoint is sent this many times a period
    # Declared motor faults, applied to the controller's rotor limits from their mission time on.
    motor_faults: tuple[MotorFault, ...] = ()
    # Detect a degraded rotor from the vehicle's rotor-speed reports (nmpc_offboard.estimation.motor_health)
    # and re-contract its bounds as for a declared fault; rotors output mode only (in the other
    # modes the vehicle's own loops set the rotor speeds, so reports and commands differ anyway).
    detect_motor_faults: bool = True

    def __post_init__(self) -> None:
        if self.frame not in (None, "start", "local"):
            raise ValueError(f"frame must be 'start', 'local' or None, got {self.frame!r}")
        if self.handback not in ("loiter", "land"):
            raise ValueError(f"handback must be 'loiter' or 'land', got {self.handback!r}")
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be a finite number > 0, got {self.rate_hz!r}")
        for name in ("arm_timeout_s", "arm_retry_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number of seconds > 0, got {value!r}")
        for fault in self.motor_faults:
            if not isinstance(fault, MotorFault):
                raise ParamsError("motor_faults", fault, "MotorFault(t_s >= 0, rotor 1..4, fraction 0..1)")
        if not isinstance(self.setpoint_copies, int) or not 1 <= self.setpoint_copies <= 10:
            raise ValueError(f"setpoint_copies must be an integer 1..10, got {self.setpoint_copies!r}")

    @property
    def period_s(self) -> float:
        return self.ts_s if self.rate_hz is None else 1.0 / self.rate_hz


# The end-of-step marker of a lockstep vehicle (sitl_stub.clock): SYSTEM_TIME at the new sim time.
LOCKSTEP_MARKERS = ("SYSTEM_TIME",)
