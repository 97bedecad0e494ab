"""The offboard loop's motor faults: declared faults as they fall due, rotor-speed reports fed
to the fault detector, and the contracted rotor bounds the controller gets.

A mixin of :class:`~nmpc_offboard.offboard.loop.OffboardLoop` (see :mod:`nmpc_offboard.offboard.link`
for why not a collaborator object): reports arrive through the receiver, the bounds are asked
for by the command of each tick, and a detection goes to the log and the status line. It holds
no state: it reads and writes the loop's ``motor_health``, ``_faults_reported``,
``_detected_reported`` and ``_detected_rad_s``.
"""

from __future__ import annotations

from typing import Any

from nmpc_offboard.estimation.motor_health import RotorDetection
from nmpc_offboard.intervals.rotor_faults import describe_consequences, fault_consequences, faulted_params
from nmpc_offboard.mavlink.streams import applied_rotor_speeds
from nmpc_offboard.offboard.config import Phase
from nmpc_offboard.params import VehicleParams


class MotorFaultMixin:
    """Declared and detected motor faults of one run (no state of its own)."""

    def _rotor_limits_at(self, t_mission_s: float) -> VehicleParams | None:
        """The vehicle parameters with every declared motor fault due by ``t_mission_s`` and
        every detected one (None while there is none: the controller keeps its own). A newly
        active declared fault is reported once, with what has to be given up."""
        due = [f for f in self.config.motor_faults if f.t_s <= t_mission_s]
        if not due and not self._detected_rad_s:
            return None
        params = faulted_params(self.params, due, self._detected_rad_s)
        for fault in due[len(self._faults_reported):]:
            consequences = fault_consequences(params)
            self._faults_reported.append({"t_s": fault.t_s, "rotor": fault.rotor, "fraction": fault.fraction,
                                          "source": "declared", **consequences})
            self.log.log("warning", f"motor fault declared: rotor {fault.rotor} at {fault.fraction:.0%} of "
                         f"Ω_max; {describe_consequences(consequences)}", self._log_ns())
        return params

    def _check_rotors(self, msg: Any) -> None:
        """Feed a rotor-speed report to the fault detector (flying, armed, rotors mode only)."""
        mh = self.motor_health
        if mh is None or self.phase is not Phase.FLYING or not self.vehicle.armed:
            return
        report = applied_rotor_speeds(msg, self.params)
        if report is None:
            return
        # Which command is in force is uncertain by the link latency (none in lockstep): the
        # learned latency plus half a period (jitter, a lost first copy of the setpoint). A
        # command still in force beyond that is no evidence either: the report equals it.
        lookback_s = 0.0 if self.config.lockstep else self._command_latency_s() + 0.5 * self.config.period_s
        for detection in mh.report(*report, lookback_s=lookback_s):
            self._on_rotor_detection(detection)

    def _on_rotor_detection(self, d: RotorDetection) -> None:
        """A rotor was found saturating below its maximum: from the next step on the controller
        gets the contracted bounds; the summary, the log and the status line say so."""
        self._detected_rad_s[d.rotor] = d.ceiling_rad_s
        t0 = self._t_flight_s or 0.0
        due = [f for f in self.config.motor_faults if f.t_s <= self._t_ctrl_s - t0]
        consequences = fault_consequences(faulted_params(self.params, due, self._detected_rad_s))
        entry = {"t_s": d.t_s - t0, "rotor": d.rotor, "fraction": d.fraction, "source": "detected",
                 **d.as_dict(), "first_evidence_t_s": d.first_evidence_t_s - t0,
                 "delay_s": d.t_s - d.first_evidence_t_s, **consequences}
        self._detected_reported.append(entry)
        self.log.log("warning", f"motor fault detected: rotor {d.rotor} keeps {d.fraction:.1%} of Ω_max "
                     f"({d.ceiling_rad_s:.1f} rad/s) at t={entry['t_s']:.2f}s, after "
                     f"{entry['delay_s']:.2f} s of evidence; bounds re-contracted; "
                     f"{describe_consequences(consequences)}", self._log_ns())
        self._status(final=True)
