"""What the offboard loop reports: the run's summary, the status line, the link counters of
``/link/stats``, the flight log's health; and :func:`quoted` for text from the wire.

:class:`Reporter` reads the loop's parts (it changes none of them) and keeps the two things that
are reporting's own: when the status line was last shown, and why the log stopped writing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

from nmpc_offboard.mavlink.vehicle import VehicleStatus
from nmpc_offboard.offboard.autopilot import AutopilotProfile
from nmpc_offboard.offboard.config import Clock, ExitReason, OffboardConfig, Phase
from nmpc_offboard.offboard.faults import FaultMonitor
from nmpc_offboard.offboard.flightrecord import FlightRecord, TickRecorder
from nmpc_offboard.offboard.safety import SafetyMonitor

# The codec counters of frames refused on the way in (nmpc_offboard.mavlink.codec.CodecStats).
REJECTED_FRAME_COUNTERS = ("bad_crc", "truncated", "unknown_ids", "rejected_unsigned",
                           "rejected_bad_signature", "rejected_replay")


def quoted(text: str, limit: int = 80) -> str:
    """Text from the wire, shown so it cannot pass for our own output: quoted, with control
    characters, backslashes and non-ASCII escaped (``ascii``), and cut to ``limit`` characters."""
    return ascii(str(text)[:limit])


@dataclass(frozen=True)
class RunSummary:
    """How one offboard run went: :meth:`as_dict` is the summary ``fly --json`` prints.

    Attributes
    ----------
    flight : the flight record's fields (:meth:`FlightRecord.summary`: tracking on the
        estimate, solve times, link counters).
    output : the output mode flown.
    exit_reason, ok, message : how the run ended (``ExitReason`` value, whether that is a
        success, the explanation).
    wall_s : host time since the loop was built; ``loop_wall_s`` since the vehicle was first
        heard (None: never), without the wait for a simulator to start.
    sim_s : control time flown since the mission began.
    lockstep, rate_hz : the timing.
    vehicle_mode : the vehicle's mode at the end.
    motor_faults : the active faults, declared and detected, in time order.
    fault_detection : whether the detector ran, and its counts.
    log_error : why the flight log stopped writing (None: it did not).
    autopilot : the autopilot profile flown with (its name).
    thrust_scale : where the thrust normalisation came from, the hover thrust and the full
        thrust it gives (None before it was known).
    start_frame : the start frame in the vehicle's local ENU frame, ``origin_enu_m`` and
        ``heading_rad`` (None: the mission was flown in the local frame).
    takeoff_s : the take-off before the mission proper (mission time; 0: none).
    flight_start_wall_ns : the wall clock when the mission's t = 0 began (None: no flight), to
        line the flight up with outside records such as a simulator's ground truth.
    vehicle_clock_rate : vehicle seconds per host second as measured (1: real time; a simulator's
        speed factor otherwise).
    """

    flight: dict[str, Any]
    output: str
    exit_reason: str | None
    ok: bool
    message: str
    wall_s: float
    loop_wall_s: float | None
    sim_s: float
    lockstep: bool
    rate_hz: float
    vehicle_mode: str
    motor_faults: list[dict[str, Any]]
    fault_detection: dict[str, Any]
    log_error: str | None
    autopilot: str = ""
    thrust_scale: dict[str, Any] | None = None
    start_frame: dict[str, Any] | None = None
    takeoff_s: float = 0.0
    flight_start_wall_ns: int | None = None
    vehicle_clock_rate: float = 1.0

    def as_dict(self) -> dict[str, Any]:
        """The flight record's fields, then the run's (the keys of ``fly --json``)."""
        out = dict(self.flight)
        out.update({f.name: getattr(self, f.name) for f in fields(self) if f.name != "flight"})
        return out


def link_counters(wire: Any, record: FlightRecord, estimator: Any) -> dict[str, int]:
    """What was refused on the way in: the codec's counters (bad CRC, truncated, unknown ids,
    signatures), their total, messages ignored by the loop (other systems, implausible
    timestamps) and telemetry the estimator refused; for the status line and ``/link/stats``."""
    stats = getattr(wire, "stats", None)
    codec = {k: int(v) for k, v in stats.items()} if isinstance(stats, dict) else {}
    rejected = sum(codec.get(k, 0) for k in REJECTED_FRAME_COUNTERS)
    return {**codec, "rejected_frames": rejected, "ignored_messages": record.ignored_messages,
            "estimator_rejected": int(getattr(estimator, "rejected", 0)),
            "frames_rx": record.frames_rx, "frames_tx": record.frames_tx}


class StatusLine:
    """When the status line is shown: at most every ``interval_s`` of host time, and at once
    for a final one (a phase change, a fault, the end)."""

    def __init__(self, interval_s: float, host: Clock):
        self.interval_s = interval_s
        self.host = host
        self._shown_host_s = -math.inf

    def due(self, final: bool) -> bool:
        now = self.host.monotonic_s()
        if not final and now - self._shown_host_s < self.interval_s:
            return False
        self._shown_host_s = now
        return True


def status_text(phase: Phase, mission_s: float, record: FlightRecord, vehicle_mode: str, armed: bool,
                link: dict[str, int], flags: Sequence[str], fly_mode: str = "OFFBOARD") -> str:
    """The status line: phase (its offboard mode named ``fly_mode``, the autopilot's), mission
    time, tracking error, step time, vehicle mode, counters."""
    r = record
    err = f"{r.last_error_m:6.3f} m" if r.steps else "   -   "
    solve = f"{r.last_solve_ms:5.1f} ms" if r.steps else "   -   "
    shown = "".join(f" {flag}" for flag in flags)
    return (f"{phase.label(fly_mode)}: t={mission_s:6.1f}s  err={err}  solve={solve}  "
            f"{vehicle_mode}{' armed' if armed else ''}  "
            f"overruns={r.overruns} fallbacks={r.fallbacks}  "
            f"rejected={link['rejected_frames']} ignored={link['ignored_messages']}{shown}")


class Reporter:
    """The status line, the flight log's health and the summary of one run."""

    def __init__(self, config: OffboardConfig, host: Clock, record: FlightRecord, log: TickRecorder,
                 wire: Any, estimator: Any, vehicle: VehicleStatus, profile: AutopilotProfile,
                 safety: SafetyMonitor, faults: FaultMonitor):
        self.config, self.host, self.record, self.log = config, host, record, log
        self.wire, self.estimator, self.vehicle, self.profile = wire, estimator, vehicle, profile
        self.safety, self.faults = safety, faults
        self.status_line = StatusLine(config.status_interval_s, host)
        self.log_error: str | None = None  # why the flight log stopped writing

    def link_counters(self) -> dict[str, int]:
        return link_counters(self.wire, self.record, self.estimator)

    def status(self, phase: Phase, flown_s: float, final: bool, detail: str = "") -> str | None:
        """The status line, when one is due (``final``: at once); ``detail`` is what the
        handshake waits for (a refused arming's reason), shown at its end."""
        if not self.status_line.due(final):
            return None
        flags = ["EST-UNHEALTHY"] if self.safety.unhealthy else []
        flags += (["LOG-ERROR"] if self.log_error else []) + list(self.faults.flags())
        flags += [detail] if detail else []
        return status_text(phase, flown_s, self.record, self.profile.mode_name(self.vehicle),
                           self.vehicle.armed, self.link_counters(), flags, self.profile.fly.name)

    def check_log(self) -> str | None:
        """The warning, once, when the flight log has stopped writing (disk full, file deleted):
        an error status, not a reason to stop flying. Control goes on; the rest of the log is
        lost."""
        failure = self.log.failure if self.log_error is None else None
        if failure is None:
            return None
        self.log_error = failure
        return f"flight log failed, control continues without it: {failure}"

    def summary(self, controller: str, ended: ExitReason | None, message: str, flown_s: float,
                host_start_s: float, heard_host_s: float | None) -> RunSummary:
        """How the run went so far: ended with ``ended`` (None: not yet), having flown
        ``flown_s`` of mission; host times of the start and of the vehicle first heard."""
        now_s = self.host.monotonic_s()
        return RunSummary(
            flight=self.record.summary(controller), output=self.config.output.value,
            exit_reason=ended.value if ended else None, ok=bool(ended and ended.ok),
            message=message, wall_s=now_s - host_start_s,
            loop_wall_s=None if heard_host_s is None else now_s - heard_host_s,
            sim_s=flown_s, lockstep=self.config.lockstep,
            rate_hz=1.0 / self.config.period_s, vehicle_mode=self.profile.mode_name(self.vehicle),
            motor_faults=self.faults.faults, fault_detection=self.faults.detection_summary(),
            log_error=self.log_error)
