"""VehicleClock: host ↔ vehicle time from the telemetry, the end-of-step markers, plausibility."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.offboard.clock import MAX_VEHICLE_TIME_LEAD_S, VehicleClock


def test_before_any_timestamp_the_vehicle_clock_is_host_time_since_the_start():
    clock = VehicleClock(host_start_s=100.0)
    assert clock.offset_s is None and clock.now_s(102.5) == pytest.approx(2.5)


def test_the_offset_is_the_least_delayed_frame_and_only_the_first_timestamp_says_so():
    clock = VehicleClock(host_start_s=100.0)
    assert clock.observe("ATTITUDE_QUATERNION", 10.0, 105.0) is True
    assert clock.offset_s == pytest.approx(95.0)
    assert clock.observe("ATTITUDE_QUATERNION", 10.5, 105.7) is False  # delayed more: kept
    assert clock.offset_s == pytest.approx(95.0)
    clock.observe("LOCAL_POSITION_NED", 11.0, 105.9)  # delayed less: the better estimate
    assert clock.offset_s == pytest.approx(94.9)
    assert clock.now_s(106.0) == pytest.approx(11.1)


def test_step_markers_advance_only_forwards_and_note_when_the_vehicle_stepped():
    clock = VehicleClock(host_start_s=0.0)
    assert clock.step_end_s == -math.inf and clock.newest_s == 0.0
    clock.observe("SYSTEM_TIME", 0.1, 1.0)
    assert clock.step_end_s == pytest.approx(0.1) and clock.stepped_host_s == 1.0
    clock.observe("SYSTEM_TIME", 0.05, 2.0)  # an older marker (reordered): no step
    assert clock.step_end_s == pytest.approx(0.1) and clock.stepped_host_s == 1.0
    clock.observe("ATTITUDE_QUATERNION", 0.3, 3.0)  # not a marker
    assert clock.step_end_s == pytest.approx(0.1)
    clock.t_s = 0.2
    assert clock.newest_s == pytest.approx(0.2)


def test_a_timestamp_too_far_ahead_of_the_known_time_is_not_believed():
    assert VehicleClock.plausible(1e9, None)  # nothing known yet
    assert VehicleClock.plausible(10.0 + MAX_VEHICLE_TIME_LEAD_S, 10.0)
    assert not VehicleClock.plausible(10.0 + MAX_VEHICLE_TIME_LEAD_S + 1e-3, 10.0)


def test_a_vehicle_faster_than_real_time_is_followed_at_its_rate():
    """PX4 SITL at PX4_SIM_SPEED_FACTOR=2: its clock runs twice as fast as the host's."""
    clock = VehicleClock(host_start_s=100.0)
    for k in range(400):  # 50 Hz of host time for 8 s, 3 ms of link delay
        host = 100.0 + 0.02 * k
        clock.observe("ATTITUDE_QUATERNION", 10.0 + 2.0 * (host - 100.0), host + 0.003)
    assert clock.rate == pytest.approx(2.0, rel=1e-3)
    host = 100.0 + 0.02 * 399 + 0.003
    assert clock.now_s(host) == pytest.approx(10.0 + 2.0 * 0.02 * 399, abs=2e-3)
    assert clock.host_at(clock.now_s(host + 1.0)) == pytest.approx(host + 1.0)


def test_a_vehicle_in_real_time_keeps_rate_one_exactly_despite_jitter():
    clock = VehicleClock(host_start_s=0.0)
    rng = np.random.default_rng(3)
    for k in range(300):
        host = 0.02 * k
        clock.observe("ATTITUDE_QUATERNION", 5.0 + host, host + 0.002 + 0.01 * rng.random())
    assert clock.rate == 1.0
    assert clock.now_s(6.0) == pytest.approx(11.0, abs=0.003)


def test_a_lockstep_vehicle_has_no_clock_rate_to_follow():
    """The lockstep stub steps as fast as it is told: its time runs ahead of the host's."""
    clock = VehicleClock(host_start_s=0.0, fit_rate=False)
    for k in range(300):
        clock.observe("SYSTEM_TIME", 0.1 * k, 0.01 * k)  # ten times faster than real time
    assert clock.rate == 1.0


def test_a_loop_that_stalls_does_not_make_the_vehicle_look_faster():
    """Real time, 50 Hz telemetry; twice the loop is descheduled for 0.6 s and then reads the
    queued frames in a burst: late frames must not tilt the rate (the control clock would run
    ahead of the vehicle and call its telemetry stale)."""
    clock = VehicleClock(host_start_s=0.0)
    host = 0.0
    for k in range(500):  # 10 s of vehicle time
        vehicle = 20.0 + 0.02 * k
        sent_host = 0.02 * k
        if 3.0 <= sent_host < 3.6:
            host = max(host, 3.6)  # read at the end of the stall
        elif 8.0 <= sent_host < 8.6:
            host = max(host, 8.6)
        else:
            host = max(host, sent_host + 0.002)
        clock.observe("ATTITUDE_QUATERNION", vehicle, host)
    assert clock.rate == 1.0
    assert clock.now_s(10.0) == pytest.approx(30.0 - 0.002, abs=0.003)


def test_a_stalling_loop_still_finds_a_faster_vehicle():
    clock = VehicleClock(host_start_s=0.0)
    host = 0.0
    for k in range(800):  # speed factor 2: 16 s of vehicle time in 8 s
        sent_host = 0.01 * k
        host = max(host, 4.5 if 4.0 <= sent_host < 4.5 else sent_host + 0.003)
        clock.observe("ATTITUDE_QUATERNION", 2.0 * sent_host, host)
    assert clock.rate == pytest.approx(2.0, rel=2e-3)
