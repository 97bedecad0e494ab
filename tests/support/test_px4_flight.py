"""The truth-scoring of PX4 flights (tests/support/px4_flight.py) and the baseline's setpoints
(tests/support/px4_position.py) on synthetic data: no PX4 needed."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from nmpc_offboard.frames import (
    quaternion_wxyz_from_rotation,
    rotation_enu_flu_to_ned_frd,
    rotation_from_euler_zyx,
)
from nmpc_offboard.model import NX, PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.placement import StartFrame, with_takeoff
from nmpc_offboard.reference import circle_reference, reference_from_name, step_reference
from tests.support.px4_flight import (
    FlightMarks,
    FlightScoreError,
    TruthRecorder,
    TruthTrace,
    estimator_error,
    last_json_line,
    mission_reference,
    nmpc_offboard_command,
    score_flight,
    tracking_errors,
    trajectory_of,
    truth_start_frame,
)
from tests.support.px4_position import position_target_msg, target_at, yaw_ned_rad
from tests.support.px4_sitl import GeodeticOrigin

START_NS = 1_800_000_000_000_000_000
RATE_HZ = 25.0
# the vehicle's true start: off the truth frame's origin, facing north-west-ish
TRUE_START = StartFrame((3.0, -2.0, 0.1), 2.2)


def flown_truth(mission, start: StartFrame = TRUE_START, offset=(0.0, 0.0, 0.0, 0.0), lead_s: float = 1.0,
                phase_s: float = 0.013, tilt_rad: float = 0.0, speed_factor: float = 1.0) -> TruthTrace:
    """A truth that flies ``mission`` (placed in ``start``) exactly, plus a constant ``offset``
    (mission frame) from t = 1 s on (the vehicle stands where the flight began at t = 0), sampled
    at 25 Hz, off the start by ``phase_s``, from ``lead_s`` before the start to the end."""
    t = np.arange(-lead_s, mission.duration_s + 0.5, 1.0 / RATE_HZ) + phase_s
    rows = mission.sample(np.maximum(t, 0.0)) + np.where(t[:, None] >= 1.0, np.asarray(offset), 0.0)
    local = start.to_local(rows)
    states = np.zeros((t.size, NX))
    states[:, [X, Y, Z, PSI]] = local
    states[:, PHI] = tilt_rad
    wall = START_NS + np.round(t / speed_factor * 1e9).astype(np.int64)
    return TruthTrace(wall, states)


# what a flight reports: its estimator's frame, nothing like the truth's origin
REPORTED_START = StartFrame((10.0, 20.0, 0.4), 2.2)


def marks(takeoff_s: float, reported: StartFrame = REPORTED_START, reference: str = "x") -> FlightMarks:
    return FlightMarks(START_NS, takeoff_s, reported, reference)


def test_the_start_frame_is_taken_from_the_truth_where_the_flight_began():
    mission = with_takeoff(reference_from_name("hover"))
    truth = flown_truth(mission)
    start = truth_start_frame(truth, START_NS)
    assert start.origin_enu_m == pytest.approx(TRUE_START.origin_enu_m, abs=1e-4)
    assert start.heading_rad == pytest.approx(TRUE_START.heading_rad)


def test_a_truth_that_flies_the_mission_scores_zero_whatever_frame_the_flight_reported():
    mission = with_takeoff(circle_reference())
    e = tracking_errors(flown_truth(mission), mission, marks(2.0))
    for stats in (e.after_takeoff, e.total):
        assert stats.rmse_pos_m < 1e-4 and stats.rmse_psi_rad < 1e-4
    assert e.after_takeoff.samples == pytest.approx((mission.duration_s - 2.0) * RATE_HZ, abs=2)
    assert e.truth_start.heading_rad == pytest.approx(TRUE_START.heading_rad)
    assert e.heading_offset_rad == pytest.approx(0.0, abs=1e-6)


def test_an_offset_along_the_initial_heading_shows_on_the_mission_x_axis_only():
    mission = with_takeoff(step_reference())
    e = tracking_errors(flown_truth(mission, offset=(0.1, 0.0, -0.05, 0.0)), mission, marks(2.0))
    a = e.after_takeoff
    assert a.rmse_x_m == pytest.approx(0.1, abs=1e-4) and a.rmse_z_m == pytest.approx(0.05, abs=1e-4)
    assert a.rmse_y_m < 1e-4
    assert a.rmse_pos_m == pytest.approx(math.hypot(0.1, 0.05), abs=1e-4)
    assert a.max_error_m == pytest.approx(math.hypot(0.1, 0.05), abs=1e-4)


def test_an_error_during_the_climb_counts_in_total_but_not_after_takeoff():
    mission = with_takeoff(reference_from_name("hover"))  # 2 s climb, 10 s hover
    truth = flown_truth(mission)
    late = truth.states.copy()
    t = (truth.wall_ns - START_NS) / 1e9
    climbing = (t > 0.2) & (t < 2.0)
    late[climbing, Z] -= 0.3  # the climb lags
    e = tracking_errors(TruthTrace(truth.wall_ns, late), mission, marks(2.0))
    assert e.after_takeoff.rmse_pos_m < 1e-4
    assert e.total.rmse_z_m == pytest.approx(0.3 * math.sqrt(1.8 / 12.0), rel=0.05)
    assert e.between(0.3, 1.9).rmse_z_m == pytest.approx(0.3, abs=1e-4)


def test_heading_error_is_taken_modulo_two_pi():
    mission = with_takeoff(reference_from_name("hover"))
    e = tracking_errors(flown_truth(mission, offset=(0.0, 0.0, 0.0, 2 * math.pi + 0.02)), mission, marks(2.0))
    assert e.after_takeoff.rmse_psi_rad == pytest.approx(0.02)
    assert e.after_takeoff.rmse_pos_m < 1e-4


def test_max_tilt_is_the_largest_roll_or_pitch():
    mission = with_takeoff(reference_from_name("hover"))
    truth = flown_truth(mission, tilt_rad=0.1)
    truth.states[40, THETA] = -0.35
    e = tracking_errors(truth, mission, marks(2.0))
    assert e.total.max_tilt_rad == pytest.approx(0.35) and e.after_takeoff.max_tilt_rad >= 0.1


def test_a_wrongly_turned_mission_shows_as_error_and_as_heading_offset():
    """An estimator a quarter turn off: the vehicle truly faces 2.2 rad, but flies the mission
    (and reports its start) turned by π/2 more; the 1 m step goes sideways."""
    mission = with_takeoff(step_reference())  # 2 s climb, then the 1 m step along x at t = 3 s
    turned = StartFrame(TRUE_START.origin_enu_m, TRUE_START.heading_rad + math.pi / 2)
    truth = flown_truth(mission, start=turned)
    truth.states[:, PSI] -= math.pi / 2  # it truly faces the true start heading
    e = tracking_errors(truth, mission, marks(2.0, reported=turned))
    assert e.heading_offset_rad == pytest.approx(math.pi / 2)
    assert e.truth_start.heading_rad == pytest.approx(TRUE_START.heading_rad)
    assert e.between(4.0).rmse_pos_m == pytest.approx(math.sqrt(2.0), abs=1e-3)
    assert e.between(2.0, 2.9).rmse_pos_m < 1e-3  # hovering above the start: no sign of it


def test_speed_factor_maps_wall_time_to_mission_time():
    mission = with_takeoff(circle_reference())
    truth = flown_truth(mission, speed_factor=4.0)
    assert tracking_errors(truth, mission, marks(2.0), speed_factor=4.0).after_takeoff.rmse_pos_m < 1e-4
    assert tracking_errors(truth, mission, marks(2.0), speed_factor=1.0).after_takeoff.rmse_pos_m > 0.1


def test_the_windows_end_at_the_time_flown():
    mission = with_takeoff(reference_from_name("hover"))
    e = tracking_errors(flown_truth(mission), mission, marks(2.0), end_s=5.0)
    assert e.total.duration_s <= 5.0 and e.after_takeoff.samples == pytest.approx(3.0 * RATE_HZ, abs=2)


def test_a_truth_that_misses_the_start_cannot_be_scored():
    mission = with_takeoff(reference_from_name("hover"))
    truth = flown_truth(mission, lead_s=-1.0)  # first sample 1 s after the start
    with pytest.raises(FlightScoreError, match="not in it"):
        tracking_errors(truth, mission, marks(2.0))
    with pytest.raises(FlightScoreError, match="no ground truth"):
        truth_start_frame(TruthTrace(np.zeros(0, dtype=np.int64), np.zeros((0, NX))), START_NS)


def test_the_estimator_error_ignores_the_estimate_frame_and_counts_its_drift():
    mission = with_takeoff(circle_reference())
    truth = flown_truth(mission)
    estimate = flown_truth(mission, start=REPORTED_START, offset=(0.0, 0.0, -0.3, 0.0), phase_s=0.021)
    e = estimator_error(truth, estimate, marks(2.0), t_from_s=2.0, t_to_s=mission.duration_s)
    assert e.rmse_z_m == pytest.approx(0.3, abs=1e-3) and e.rmse_x_m < 1e-3 and e.rmse_y_m < 1e-3
    assert e.samples == pytest.approx((mission.duration_s - 2.0) * RATE_HZ, abs=2)


def test_marks_round_trip_through_a_summary():
    m = marks(2.0, reference="hover+takeoff")
    assert FlightMarks.from_summary({**m.as_summary(), "ok": True}) == m


def test_a_summary_without_the_marks_is_refused_naming_them():
    with pytest.raises(FlightScoreError, match="lacks flight_start_wall_ns, takeoff_s, start_frame"):
        FlightMarks.from_summary({"ok": False, "reference": "hover", "exit_reason": "link_lost"})
    with pytest.raises(FlightScoreError, match="no flight summary"):
        FlightMarks.from_summary(None)
    bad = {**marks(2.0).as_summary(), "start_frame": {"origin_enu_m": [0, 0]}}
    with pytest.raises(FlightScoreError, match="malformed"):
        FlightMarks.from_summary(bad)
    with pytest.raises(FlightScoreError, match="takeoff_s"):
        FlightMarks.from_summary({**marks(2.0).as_summary(), "takeoff_s": -1.0})


def test_mission_reference_rebuilds_the_climb_of_the_reported_length():
    default = mission_reference("hover", 2.0)
    assert default.duration_s == pytest.approx(12.0)
    flown = with_takeoff(reference_from_name("hover"))
    assert default.sample([1.0])[0] == pytest.approx(flown.sample([1.0])[0])
    slow = mission_reference("hover", 4.0)
    assert slow.duration_s == pytest.approx(14.0)
    assert slow.sample([2.0])[0][2] == pytest.approx(0.5)  # minimum jerk: half way at half time
    assert mission_reference("paper", 0.0).duration_s == pytest.approx(20.0)
    with pytest.raises(FlightScoreError, match="starts on the ground"):
        mission_reference("paper", 2.0)


def test_score_flight_ends_the_windows_at_the_time_flown_and_finds_the_mission_by_name():
    mission = with_takeoff(reference_from_name("hover"))
    truth = flown_truth(mission, offset=(0.0, 0.2, 0.0, 0.0))
    summary = {**marks(2.0, reference="hover+takeoff").as_summary(), "sim_s": 6.0}
    e = score_flight(summary, truth, "hover")
    assert e.end_s == 6.0 and e.after_takeoff.rmse_y_m == pytest.approx(0.2)


def test_the_recorder_stamps_each_truth_message_on_arrival():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    origin = GeodeticOrigin(47.397742, 8.545594, 488.0)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    q = quaternion_wxyz_from_rotation(rotation_enu_flu_to_ned_frd(rotation_from_euler_zyx(0, 0, math.pi / 2)))
    with TruthRecorder(port, origin) as rec, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        before = time.time_ns()
        for k in range(5):
            msg = mavlink2.MAVLink_hil_state_quaternion_message(
                0, q, 0, 0, 0, 474_000_000 + 0, 85_455_940, 489_000 + 100 * k, 0, 0, 0, 0, 0, 0, 0, 0)
            tx.sendto(msg.pack(mav), ("127.0.0.1", port))
            tx.sendto(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(mav), ("127.0.0.1", port))
            time.sleep(0.02)
        deadline = time.monotonic() + 2.0
        while len(rec.trace()) < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        trace = rec.stop()
    assert len(trace) == 5  # the heartbeats are not truth
    assert np.all(np.diff(trace.wall_ns) > 10_000_000) and trace.wall_ns[0] >= before
    assert trace.states[:, Z] - trace.states[0, Z] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert trace.states[:, PSI] == pytest.approx(math.pi / 2)


# ---- the baseline's setpoints -------------------------------------------------------------------

def test_yaw_in_ned_is_measured_from_north_clockwise():
    assert yaw_ned_rad(math.pi / 2) == pytest.approx(0.0, abs=1e-6)  # facing north
    assert yaw_ned_rad(0.0) == pytest.approx(math.pi / 2)  # facing east
    assert yaw_ned_rad(math.pi) == pytest.approx(-math.pi / 2)  # facing west


def test_feedforward_is_the_reference_derivative_and_zero_across_a_jump():
    circle = circle_reference(radius_m=1.0, period_s=8.0)
    w = 2 * math.pi / 8.0
    target = target_at(circle, 1.0)
    assert target.velocity_enu_m_s == pytest.approx([w * math.cos(w), w * math.sin(w), 0.0], abs=1e-3)
    assert target.accel_enu_m_s2 == pytest.approx([-w * w * math.sin(w), w * w * math.cos(w), 0.0], abs=1e-3)
    step = step_reference(t_step_s=1.0)
    at_jump = target_at(step, 1.0)
    assert at_jump.velocity_enu_m_s == pytest.approx([0, 0, 0])
    assert at_jump.accel_enu_m_s2 == pytest.approx([0, 0, 0])
    assert at_jump.position_enu_m[0] == pytest.approx(1.0)


def test_the_position_target_goes_out_in_ned():
    placed = TRUE_START.place(circle_reference())
    target = target_at(placed, 1.0)
    msg = position_target_msg(target, 1234, 7)
    assert (msg.target_system, msg.coordinate_frame) == (7, mavlink2.MAV_FRAME_LOCAL_NED)
    assert [msg.x, msg.y, msg.z] == pytest.approx(
        [target.position_enu_m[1], target.position_enu_m[0], -target.position_enu_m[2]], abs=1e-5)
    assert [msg.vx, msg.vy, msg.vz] == pytest.approx(
        [target.velocity_enu_m_s[1], target.velocity_enu_m_s[0], -target.velocity_enu_m_s[2]], abs=1e-5)
    assert msg.yaw == pytest.approx(yaw_ned_rad(TRUE_START.heading_rad), abs=1e-6)
    assert msg.type_mask == mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


# ---- the controller's command line --------------------------------------------------------------

def test_the_controller_is_run_from_this_checkout_with_a_json_summary():
    cmd = nmpc_offboard_command(14541, ["--arm", "--trajectory", "step", "--quiet"])
    assert cmd[1:3] == ["-m", "nmpc_offboard"] and cmd[3:5] == ["--udp", "127.0.0.1:14541"]
    assert cmd.count("--json") == 1 and cmd.count("--quiet") == 1
    assert trajectory_of(cmd) == "step" and trajectory_of(["--trajectory=circle"]) == "circle"
    assert trajectory_of(["--arm"]) == "paper"


def test_a_csv_reference_is_the_mission_of_its_flight(tmp_path):
    path = tmp_path / "line.csv"
    path.write_text("t,x,y,z,psi\n0,0,0,0,0\n4,2,0,1,0\n")
    mission = trajectory_of(["--reference", str(path)])
    assert mission_reference(mission, 0.0).sample([2.0])[0] == pytest.approx([1.0, 0.0, 0.5, 0.0])


def test_the_summary_is_the_last_json_line():
    assert last_json_line('warning\n{"ok": true}\n\n') == {"ok": True}
    assert last_json_line("Traceback ...\nValueError: x\n") is None
    assert last_json_line("") is None
