"""The loop against a vehicle that says it is ArduPilot Copter: GUIDED and its mode numbers, no
setpoint on the wire before the controller owns the flight, the thrust option it refuses to fly
without, the hover throttle it reads, and arming retried while the pre-arm checks fail (fake
vehicle, real time on a fake clock: ArduPilot does not step with us)."""

from __future__ import annotations

import itertools

import pytest

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.errors import VehicleRefusedError
from nmpc_offboard.mavlink.modes import COPTER_GUIDED, COPTER_LAND, COPTER_LOITER, COPTER_STABILIZE
from nmpc_offboard.model import hover_state
from nmpc_offboard.offboard.autopilot import ARDUPILOT, PX4, PX4_STUB, profile_for
from nmpc_offboard.offboard.loop import OffboardConfig, OffboardLoop
from nmpc_offboard.offboard.telemetry import TelemetryEstimator
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import hover_reference
from tests.support.clock import FakeClock
from tests.support.fake_vehicle import FakeController, FakeLink, FakeVehicle, FakeWire, ListRecorder

PARAMS = VehicleParams()
ARDUPILOT_ID = 3
MAV_PARAM_TYPE_INT32 = 6
MAV_RESULT_FAILED = 4
SET_MODE, ARM = 176, 400
RAW_THRUST = {"GUID_OPTIONS": 8, "MOT_THST_HOVER": 0.39}


def ardupilot_loop(params=None, arm=True, vehicle_kw=None, **config_kw):
    clock = FakeClock()
    vkw = {"custom_mode": COPTER_STABILIZE, "x": hover_state((0.0, 0.0, 0.0)), **(vehicle_kw or {})}
    vehicle = FakeVehicle(clock, lockstep=False, autopilot=ARDUPILOT_ID,
                          params=RAW_THRUST if params is None else params,
                          param_types={"GUID_OPTIONS": MAV_PARAM_TYPE_INT32}, **vkw)
    config = OffboardConfig(output=None, arm=arm, lockstep=False, **{"duration_s": 2.0, **config_kw})
    status: list[str] = []
    loop = OffboardLoop(config, FakeLink(vehicle, clock), FakeWire(), TelemetryEstimator(),
                        FakeController(PARAMS, clock), hover_reference((0.0, 0.0, 1.0)), PARAMS,
                        ListRecorder(), clock, on_status=status.append, address="fake ardupilot")
    return loop, vehicle, status


def setpoint_times(vehicle):
    return [t for t, _ in vehicle.sent("SETPOINT")]


def commands(vehicle, command_id):
    return [(t, m) for t, m in vehicle.sent("COMMAND_LONG") if m.command == command_id]


def test_ardupilot_is_flown_in_guided_with_its_own_mode_numbers():
    assert profile_for(ARDUPILOT_ID) is ARDUPILOT
    assert ARDUPILOT.set_mode_params(ARDUPILOT.fly, armed=False) == (1.0, float(COPTER_GUIDED))
    assert ARDUPILOT.set_mode_params(ARDUPILOT.handback["land"], armed=True) == (129.0, float(COPTER_LAND))
    loop, vehicle, _ = ardupilot_loop()
    summary = loop.run()
    assert summary["ok"] and summary["autopilot"] == "ArduPilot" and summary["output"] == "attitude"
    modes = [m.params[1] for _, m in commands(vehicle, SET_MODE)]
    assert modes == [COPTER_GUIDED, COPTER_LOITER]  # fly, then hand back (LOITER by default)
    assert vehicle.custom_mode == COPTER_LOITER
    assert ARDUPILOT.mode_name(loop.vehicle) == "LOITER"
    assert summary["start_frame"] is not None  # the mission is placed where the vehicle stands


def test_only_attitude_and_rates_are_obeyed():
    for mode in (OutputMode.ROTORS, OutputMode.THRUST_TORQUE):
        with pytest.raises(VehicleRefusedError, match="ArduPilot does not obey it"):
            ARDUPILOT.check_output(mode)
    assert ARDUPILOT.output_for(OutputMode.RATES) is OutputMode.RATES


def test_no_setpoint_is_sent_before_guided_and_armed_are_confirmed():
    loop, vehicle, _ = ardupilot_loop()
    summary = loop.run()
    assert summary["ok"]
    arm_acked = [t for t, m in vehicle.sent("COMMAND_LONG") if m.command == ARM]
    assert arm_acked, "the loop armed"
    sent = setpoint_times(vehicle)
    assert sent and [t for t in sent if t <= arm_acked[0]] == []  # zero frames on the wire before
    first = vehicle.sent("SETPOINT")[0][1].command
    assert first.kind != "idle" and first.thrust_n == pytest.approx(PARAMS.hover_thrust_n, rel=0.05)


def test_a_vehicle_hovering_in_loiter_gets_nothing_until_a_pilot_switches_to_guided():
    hovering = hover_state((2.0, 1.0, 5.0))
    loop, vehicle, status = ardupilot_loop(arm=False, vehicle_kw={
        "x": hovering, "armed": True, "custom_mode": COPTER_LOITER, "landed_state": 2,
        "pilot_mode_at": (4.0, COPTER_GUIDED)})
    summary = loop.run()
    assert summary["ok"], summary["message"]
    sent = setpoint_times(vehicle)
    assert sent and min(sent) >= 4.0  # nothing while LOITER flew it
    assert any(line.startswith("waiting for GUIDED+armed:") and "LOITER armed" in line for line in status)
    assert commands(vehicle, SET_MODE)[0][1].params[1] == COPTER_LOITER  # the hand-back only
    first = vehicle.sent("SETPOINT")[0][1].command
    # it holds where it was: hover thrust, never the idle thrust 0
    assert first.kind != "idle" and first.thrust_n == pytest.approx(PARAMS.hover_thrust_n, rel=0.05)
    assert summary["start_frame"]["origin_enu_m"] == pytest.approx([2.0, 1.0, 5.0], abs=1e-6)


def test_a_vehicle_already_hovering_in_guided_is_held_not_dropped():
    loop, vehicle, _ = ardupilot_loop(arm=False, vehicle_kw={
        "x": hover_state((0.0, 0.0, 5.0)), "armed": True, "custom_mode": COPTER_GUIDED, "landed_state": 2})
    summary = loop.run()
    assert summary["ok"], summary["message"]
    thrusts = [m.command.thrust_n for _, m in vehicle.sent("SETPOINT")]
    assert thrusts and min(thrusts) > 0.5 * PARAMS.hover_thrust_n


def test_without_the_raw_thrust_option_it_is_refused_before_the_handshake():
    loop, vehicle, _ = ardupilot_loop(params={"GUID_OPTIONS": 0, "MOT_THST_HOVER": 0.39})
    with pytest.raises(VehicleRefusedError, match=r"GUID_OPTIONS = 0 lacks bit value 8.*GUID_OPTIONS=8"):
        loop.run()
    assert setpoint_times(vehicle) == []
    assert commands(vehicle, SET_MODE) == [] and commands(vehicle, ARM) == []


def test_other_guided_options_are_kept_in_the_suggestion():
    loop, _, _ = ardupilot_loop(params={"GUID_OPTIONS": 3, "MOT_THST_HOVER": 0.39})
    with pytest.raises(VehicleRefusedError, match="set GUID_OPTIONS=11 on the vehicle"):
        loop.run()


def test_an_unanswered_option_is_refused_too():
    loop, vehicle, _ = ardupilot_loop(params={"MOT_THST_HOVER": 0.39})
    with pytest.raises(VehicleRefusedError, match=r"GUID_OPTIONS could not be read \(no answer"):
        loop.run()
    assert setpoint_times(vehicle) == [] and commands(vehicle, ARM) == []


def test_the_option_and_the_hover_throttle_are_read_from_the_vehicle():
    loop, vehicle, _ = ardupilot_loop()
    recorder = loop.log.recorder
    summary = loop.run()
    asked = [m.param_id for _, m in vehicle.sent("PARAM_REQUEST_READ")]
    assert "GUID_OPTIONS" in asked and "MOT_THST_HOVER" in asked
    assert summary["thrust_scale"]["source"].startswith("MOT_THST_HOVER 0.39 read from the vehicle")
    weight = PARAMS.mass_kg * PARAMS.gravity_m_s2
    assert summary["thrust_scale"]["full_thrust_n"] == pytest.approx(weight / 0.39)
    assert any("vehicle options as required: GUID_OPTIONS = 8" in text for _, text in recorder.logs)


def test_arming_is_retried_while_the_pre_arm_checks_fail():
    loop, vehicle, status = ardupilot_loop(vehicle_kw={
        "reject_arm": [MAV_RESULT_FAILED] * 4, "arm_statustext": "PreArm: Need Position Estimate"})
    summary = loop.run()
    assert summary["ok"], summary["message"]
    arms = [t for t, _ in commands(vehicle, ARM)]
    assert len(arms) == 5
    gaps = [b - a for a, b in itertools.pairwise(arms)]
    assert all(g == pytest.approx(1.5, abs=0.15) for g in gaps)
    assert any("PreArm: Need Position Estimate" in line and "retrying" in line for line in status)
    assert any(line.startswith("requesting GUIDED:") for line in status)  # the autopilot's name
    assert [t for t in setpoint_times(vehicle) if t <= arms[-1]] == []


def test_arming_refused_past_the_timeout_fails_the_handshake_quoting_the_vehicle():
    loop, vehicle, _ = ardupilot_loop(arm_timeout_s=5.0, vehicle_kw={
        "reject_arm": [MAV_RESULT_FAILED] * 100, "arm_statustext": "PreArm: Gyros inconsistent"})
    summary = loop.run()
    assert summary["exit_reason"] == "handshake_failed"
    assert summary["message"].startswith("vehicle refused arming for 5 s (")
    assert "PreArm: Gyros inconsistent" in summary["message"]
    assert 3 <= len(commands(vehicle, ARM)) <= 5  # every 1.5 s for 5 s
    assert setpoint_times(vehicle) == []


def test_px4_and_the_stub_keep_streaming_first_and_failing_at_a_refused_arming():
    for profile in (PX4, PX4_STUB):
        assert profile.streams_before_handshake and not profile.retries_arming
        assert profile.required_bits == ()


def test_a_stop_while_arming_is_retried_hands_back_without_a_setpoint():
    loop, vehicle, _ = ardupilot_loop(vehicle_kw={"reject_arm": [MAV_RESULT_FAILED] * 100})
    original = loop.phases.advance

    def advance(t_s, vehicle_status, ready):
        if len(commands(vehicle, ARM)) >= 2:
            loop.request_stop()
        return original(t_s, vehicle_status, ready)

    loop.phases.advance = advance
    summary = loop.run()
    assert summary["exit_reason"] == "interrupted"
    assert [m.params[1] for _, m in commands(vehicle, SET_MODE)] == [COPTER_GUIDED, COPTER_LOITER]
    assert setpoint_times(vehicle) == []  # the flight never began: nothing of ours to fly


def test_a_pilot_leaving_guided_mid_flight_stops_the_setpoints_at_once():
    loop, vehicle, _ = ardupilot_loop(duration_s=20.0, vehicle_kw={"pilot_mode_at": (6.0, COPTER_LOITER)})
    summary = loop.run()
    assert summary["exit_reason"] == "left_offboard"
    assert "vehicle left GUIDED (mode LOITER); stopped commanding" in summary["message"]
    sent = setpoint_times(vehicle)
    assert sent and max(sent) < 6.0 + 0.1 + 1e-9  # nothing after the HEARTBEAT that said LOITER
    assert commands(vehicle, SET_MODE)[-1][1].params[1] == COPTER_GUIDED  # no hand-back asked for
