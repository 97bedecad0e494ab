"""Reports: the run summary's keys, the status line's pace and text, the link counters."""

from __future__ import annotations

import math

from nmpc_offboard.offboard.config import Phase
from nmpc_offboard.offboard.flightrecord import FlightRecord
from nmpc_offboard.offboard.report import RunSummary, StatusLine, link_counters, status_text
from nmpc_offboard.params import VehicleParams
from tests.support.fake_vehicle import FakeClock

# The keys of ``fly --json`` in their order: the flight record's, then the run's.
SUMMARY_KEYS = [
    "controller", "tracking_source", "steps", "rmse", "rmse_pos", "max_abs_error",
    "rotor_bound_violations", "state_bound_violations", "fallbacks", "solve_ms", "overruns",
    "overrun_fraction", "hover_steps", "skipped_ticks", "estimator_alarms", "frames_rx", "frames_tx",
    "setpoint_resends", "ignored_messages", "send_errors", "flight_start_vehicle_s",
    "output", "exit_reason", "ok", "message", "wall_s", "loop_wall_s", "sim_s", "lockstep", "rate_hz",
    "vehicle_mode", "motor_faults", "fault_detection", "log_error", "autopilot", "thrust_scale",
    "start_frame", "takeoff_s", "flight_start_wall_ns", "vehicle_clock_rate",
]


def test_the_summary_dict_is_the_flight_records_fields_then_the_runs():
    summary = RunSummary(
        flight=FlightRecord(VehicleParams()).summary("nmpc"), output="rotors", exit_reason="completed",
        ok=True, message="mission complete", wall_s=3.0, loop_wall_s=2.5, sim_s=2.0, lockstep=True,
        rate_hz=10.0, vehicle_mode="AUTO.LOITER", motor_faults=[], fault_detection={"enabled": False},
        log_error=None)
    out = summary.as_dict()
    assert list(out) == SUMMARY_KEYS
    assert out["controller"] == "nmpc" and out["steps"] == 0 and out["loop_wall_s"] == 2.5


def test_the_status_line_is_paced_but_a_final_one_shows_at_once():
    host = FakeClock()
    line = StatusLine(0.5, host)
    assert line.due(final=False)
    host.t_s += 0.4
    assert not line.due(final=False) and line.due(final=True)
    host.t_s += 0.4  # counted from the final one
    assert not line.due(final=False)
    host.t_s += 0.1
    assert line.due(final=False)


def test_the_status_text_says_phase_mission_time_mode_counters_and_flags():
    record = FlightRecord(VehicleParams())
    record.overruns, record.ignored_messages = 2, 5
    link = link_counters(type("W", (), {"stats": {"bad_crc": 3, "rejected_replay": 1, "other": 9}})(),
                         record, type("E", (), {"rejected": 4})())
    assert (link["rejected_frames"], link["ignored_messages"], link["estimator_rejected"]) == (4, 5, 4)
    text = status_text(Phase.FLYING, 1.25, record, "OFFBOARD", True, link, ["EST-UNHEALTHY"])
    assert text == ("flying: t=   1.2s  err=   -     solve=   -     OFFBOARD armed  overruns=2 fallbacks=0  "
                    "rejected=4 ignored=5 EST-UNHEALTHY")
    assert link_counters(object(), record, object())["rejected_frames"] == 0
    assert math.isnan(record.last_error_m)
