"""The offboard loop's motor faults: declared ones as they fall due, rotor-speed reports fed to
the fault detector, and the contracted rotor bounds the controller gets.

:class:`FaultMonitor` owns the detector (:class:`~nmpc_offboard.estimation.motor_health.MotorHealth`)
and what was declared and detected; it returns the rotor limits and the warnings to log, and
the loop passes both on.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.estimation.motor_health import MotorHealth, RotorDetection
from nmpc_offboard.intervals.rotor_faults import (
    describe_consequences,
    fault_consequences,
    faulted_params,
)
from nmpc_offboard.mavlink.streams import applied_rotor_speeds
from nmpc_offboard.offboard.config import OffboardConfig
from nmpc_offboard.params import VehicleParams


class FaultMonitor:
    """Declared and detected motor faults of one run.

    Detection runs in the rotors output mode only: in the other modes the vehicle's own loops
    set the rotor speeds, so its reports and our commands differ anyway.
    """

    def __init__(self, config: OffboardConfig, params: VehicleParams, rotor_reports: bool = True):
        self.config = config
        self.params = params
        self.rotor_reports = rotor_reports  # ACTUATOR_OUTPUT_STATUS carries rotor speeds
        detect = config.detect_motor_faults and config.output is OutputMode.ROTORS and rotor_reports
        self.health = MotorHealth(params.omega_max) if detect else None
        self._declared: list[dict[str, Any]] = []  # declared faults, once active
        self._detected: list[dict[str, Any]] = []  # faults detected from telemetry
        self._ceilings_rad_s: dict[int, float] = {}  # rotor → the maximum speed it was seen to keep

    def rotor_limits(self, t_mission_s: float) -> tuple[VehicleParams | None, list[str]]:
        """The vehicle parameters with every declared motor fault due by ``t_mission_s`` and
        every detected one (None while there is none: the controller keeps its own), and a
        warning for each declared fault newly active, with what has to be given up."""
        due = [f for f in self.config.motor_faults if f.t_s <= t_mission_s]
        if not due and not self._ceilings_rad_s:
            return None, []
        params = faulted_params(self.params, due, self._ceilings_rad_s)
        warnings = []
        for fault in due[len(self._declared):]:
            consequences = fault_consequences(params)
            self._declared.append({"t_s": fault.t_s, "rotor": fault.rotor, "fraction": fault.fraction,
                                   "source": "declared", **consequences})
            warnings.append(f"motor fault declared: rotor {fault.rotor} at {fault.fraction:.0%} of "
                            f"Ω_max; {describe_consequences(consequences)}")
        return params, warnings

    def commanded(self, t_s: float, omega_rad_s: np.ndarray, flying: bool) -> None:
        """The rotor speeds commanded from vehicle time ``t_s`` on; ``flying``: armed, in flight
        (the detector compares reports with commands only then)."""
        if self.health is None:
            return
        if flying:
            self.health.command(t_s, omega_rad_s)
        else:
            self.health.pause()

    def report(self, msg: Any, flying: bool, lookback_s: float, flight_t_s: float,
               t_s: float) -> Iterator[str]:
        """Feed a rotor-speed report to the detector (``flying``: armed, in flight); a warning
        for each rotor found saturating below its maximum, once its bounds are contracted.

        ``lookback_s``: how long before the report a command may still be in force (the
        link's timing); ``flight_t_s``, ``t_s``: the mission's start and the control time."""
        if self.health is None or not flying:
            return
        speeds = applied_rotor_speeds(msg, self.params)
        if speeds is None:
            return
        for detection in self.health.report(*speeds, lookback_s=lookback_s):
            yield self._detected_fault(detection, flight_t_s, t_s)

    def _detected_fault(self, d: RotorDetection, flight_t_s: float, t_s: float) -> str:
        """From the next step on the controller gets the contracted bounds; the summary and the
        log say so."""
        self._ceilings_rad_s[d.rotor] = d.ceiling_rad_s
        due = [f for f in self.config.motor_faults if f.t_s <= t_s - flight_t_s]
        consequences = fault_consequences(faulted_params(self.params, due, self._ceilings_rad_s))
        entry = {"t_s": d.t_s - flight_t_s, "rotor": d.rotor, "fraction": d.fraction, "source": "detected",
                 **d.as_dict(), "first_evidence_t_s": d.first_evidence_t_s - flight_t_s,
                 "delay_s": d.t_s - d.first_evidence_t_s, **consequences}
        self._detected.append(entry)
        return (f"motor fault detected: rotor {d.rotor} keeps {d.fraction:.1%} of Ω_max "
                f"({d.ceiling_rad_s:.1f} rad/s) at t={entry['t_s']:.2f}s, after "
                f"{entry['delay_s']:.2f} s of evidence; bounds re-contracted; "
                f"{describe_consequences(consequences)}")

    @property
    def faults(self) -> list[dict[str, Any]]:
        """Every active fault, declared or detected, in time order (the summary's entries)."""
        return sorted(self._declared + self._detected, key=lambda f: f["t_s"])

    def flags(self) -> Sequence[str]:
        """The status line's flag of each active fault."""
        return [f"ROTOR{f['rotor']}={f['fraction']:.0%}({f['source']})" for f in self.faults]

    def detection_summary(self) -> dict[str, Any]:
        mh = self.health
        if mh is None:
            mode = self.config.output.value if self.config.output is not None else "?"
            why = ("off (--no-fault-detection)" if not self.config.detect_motor_faults else
                   "off (the vehicle's ACTUATOR_OUTPUT_STATUS carries motor outputs, not rotor speeds)"
                   if not self.rotor_reports else
                   f"off (output {mode}: the vehicle's own loops set the rotor speeds)")
            return {"enabled": False, "status": why}
        return {"enabled": True, "status": "on", "reports": mh.reports,
                "evidence_reports": mh.evidence_reports, "detections": len(mh.detections)}
