"""FaultMonitor: declared faults as they fall due, detections from rotor reports, the limits."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.faults import MotorFault
from nmpc_offboard.offboard.config import OffboardConfig
from nmpc_offboard.offboard.faults import FaultMonitor
from nmpc_offboard.params import VehicleParams
from tests.support.fake_vehicle import FakeMsg

P = VehicleParams()


def report(t_s: float, omega_rad_s: list[float]) -> FakeMsg:
    return FakeMsg("ACTUATOR_OUTPUT_STATUS", 1, 1, time_usec=round(t_s * 1e6), active=15,
                   actuator=[*omega_rad_s, *[0.0] * 12])


def saturate_rotor_1(monitor: FaultMonitor, flying: bool = True) -> list[str]:
    """Rotor 1 commanded 300 rad/s, reported flat at 240 rad/s for 0.14 s."""
    monitor.commanded(10.0, np.full(4, 300.0), flying)
    warnings: list[str] = []
    for k in range(8):
        t_s = 10.02 + 0.02 * k
        warnings += monitor.report(report(t_s, [240.0, 300.0, 300.0, 300.0]), flying, 0.0, 5.0, t_s)
    return warnings


def test_a_declared_fault_contracts_the_limits_from_its_time_on_and_is_said_once():
    monitor = FaultMonitor(OffboardConfig(motor_faults=(MotorFault(1.0, 3, 0.5),)), P)
    assert monitor.rotor_limits(0.9) == (None, [])
    limits, warnings = monitor.rotor_limits(1.0)
    assert limits.omega_max_rad_s == (400.0, 400.0, 200.0, 400.0)
    assert len(warnings) == 1 and warnings[0].startswith("motor fault declared: rotor 3 at 50% of Ω_max")
    again, said = monitor.rotor_limits(1.1)
    assert again == limits and said == []
    [entry] = monitor.faults
    assert {k: entry[k] for k in ("t_s", "rotor", "fraction", "source")} == {
        "t_s": 1.0, "rotor": 3, "fraction": 0.5, "source": "declared"}
    assert monitor.flags() == ["ROTOR3=50%(declared)"]


def test_a_rotor_stuck_below_its_command_is_detected_and_its_bound_contracted():
    monitor = FaultMonitor(OffboardConfig(), P)
    [warning] = saturate_rotor_1(monitor)
    assert "motor fault detected: rotor 1 keeps 60.0% of Ω_max (240.0 rad/s) at t=5.08s" in warning
    limits, warnings = monitor.rotor_limits(6.0)
    assert limits.omega_max_rad_s == (240.0, 400.0, 400.0, 400.0) and warnings == []
    [entry] = monitor.faults
    assert entry["source"] == "detected" and entry["delay_s"] == pytest.approx(0.06)
    assert monitor.detection_summary() == {"enabled": True, "status": "on", "reports": 8,
                                           "evidence_reports": 8, "detections": 1}


def test_reports_are_no_evidence_unless_flying():
    monitor = FaultMonitor(OffboardConfig(), P)
    assert saturate_rotor_1(monitor, flying=False) == [] and monitor.faults == []


@pytest.mark.parametrize(("config", "status"), [
    (OffboardConfig(detect_motor_faults=False), "off (--no-fault-detection)"),
    (OffboardConfig(output=OutputMode.RATES),
     "off (output rates: the vehicle's own loops set the rotor speeds)"),
])
def test_detection_is_off_when_asked_or_outside_the_rotors_mode(config, status):
    monitor = FaultMonitor(config, P)
    assert saturate_rotor_1(monitor) == []
    assert monitor.detection_summary() == {"enabled": False, "status": status}
