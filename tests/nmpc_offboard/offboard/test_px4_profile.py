"""The loop against a vehicle that says it is PX4: the profile it picks, what it refuses before
sending anything, the hover thrust it reads, the motor outputs it does not read, and where the
mission is flown (fake vehicle, lockstep)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.errors import VehicleRefusedError
from nmpc_offboard.mavlink.modes import px4_custom_mode
from nmpc_offboard.model import PSI, X, Y, Z, hover_state
from nmpc_offboard.offboard.loop import OffboardConfig, OffboardLoop
from nmpc_offboard.offboard.telemetry import TelemetryEstimator
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import hover_reference
from tests.support.clock import FakeClock
from tests.support.fake_vehicle import FakeController, FakeLink, FakeMsg, FakeVehicle, FakeWire, ListRecorder

PARAMS = VehicleParams()
PX4_ID = 12


def px4_loop(output=None, frame=None, params=None, start=None, reference=None, estimator=None, **config_kw):
    clock = FakeClock()
    x0 = hover_state((0.0, 0.0, 0.0)) if start is None else start
    vehicle = FakeVehicle(clock, lockstep=True, autopilot=PX4_ID, x=x0,
                          params={"MPC_THR_HOVER": 0.4} if params is None else params)
    config = OffboardConfig(output=output, frame=frame, arm=True, lockstep=True, duration_s=2.0, **config_kw)
    loop = OffboardLoop(config, FakeLink(vehicle, clock), FakeWire(), estimator or TelemetryEstimator(),
                        FakeController(PARAMS, clock), reference or hover_reference((0.0, 0.0, 1.0)),
                        PARAMS, ListRecorder(), clock, address="fake px4")
    return loop, vehicle


def setpoints(vehicle):
    return [m.command for _, m in vehicle.sent("SETPOINT")]


def test_against_px4_the_default_output_is_attitude_and_the_summary_names_the_profile():
    loop, vehicle = px4_loop()
    summary = loop.run()
    assert summary["ok"] and summary["autopilot"] == "PX4" and summary["output"] == "attitude"
    sent = setpoints(vehicle)
    assert sent and all(c.mode is OutputMode.ATTITUDE for c in sent)
    assert any(c.attitude_rad is not None for c in sent)  # flying: attitude targets
    assert sent[0].attitude_rad is None and sent[0].kind == "idle"  # before: rates + thrust only


@pytest.mark.parametrize("output", [OutputMode.ROTORS, OutputMode.THRUST_TORQUE])
def test_an_output_px4_does_not_obey_is_refused_before_any_setpoint(output):
    loop, vehicle = px4_loop(output=output)
    with pytest.raises(VehicleRefusedError, match=f"--output {output.value}: PX4 does not obey it"):
        loop.run()
    assert setpoints(vehicle) == [] and vehicle.sent("COMMAND_LONG") == []


def test_an_autopilot_without_a_profile_is_refused_before_any_setpoint():
    clock = FakeClock()
    vehicle = FakeVehicle(clock, autopilot=4)  # MAV_AUTOPILOT_OPENPILOT: no profile for it
    loop = OffboardLoop(OffboardConfig(arm=True, lockstep=True), FakeLink(vehicle, clock), FakeWire(),
                        TelemetryEstimator(), FakeController(PARAMS, clock), hover_reference(), PARAMS,
                        ListRecorder(), clock)
    with pytest.raises(VehicleRefusedError, match="autopilot type 4 .*is not supported"):
        loop.run()
    assert setpoints(vehicle) == []


def test_the_hover_thrust_is_read_from_the_vehicle_and_scales_the_thrust():
    loop, vehicle = px4_loop()
    summary = loop.run()
    assert [m.param_id for _, m in vehicle.sent("PARAM_REQUEST_READ")][:1] == ["MPC_THR_HOVER"]
    scale = summary["thrust_scale"]
    weight = PARAMS.mass_kg * PARAMS.gravity_m_s2
    assert scale["source"].startswith("MPC_THR_HOVER 0.4 read from the vehicle")
    assert scale["hover_thrust"] == pytest.approx(0.4)
    assert scale["full_thrust_n"] == pytest.approx(weight / 0.4)
    # the handshake waits for the answer: no mode request before the parameter came
    t_param = vehicle.sent("PARAM_REQUEST_READ")[0][0]
    assert all(t > t_param for t, m in vehicle.sent("COMMAND_LONG") if m.command == 176)


def test_a_vehicle_that_does_not_answer_flies_on_the_files_scale_and_says_so():
    loop, vehicle = px4_loop(params={})
    summary = loop.run()
    assert summary["ok"] and len(vehicle.sent("PARAM_REQUEST_READ")) == 4
    scale = summary["thrust_scale"]
    assert "vehicle file's hover thrust" in scale["source"]
    assert "no answer after 4 request(s)" in scale["source"]
    assert scale["full_thrust_n"] == pytest.approx(PARAMS.max_thrust_n)


def test_an_absurd_hover_thrust_is_not_used():
    loop, _ = px4_loop(params={"MPC_THR_HOVER": 1.7})
    summary = loop.run()
    assert "is not a hover thrust in (0, 1)" in summary["thrust_scale"]["source"]
    assert summary["thrust_scale"]["full_thrust_n"] == pytest.approx(PARAMS.max_thrust_n)


def test_px4_motor_outputs_are_not_read_as_rotor_speeds():
    seen: list[str] = []

    class Counting(TelemetryEstimator):
        def on_message(self, msg):
            seen.append(msg.get_type())
            super().on_message(msg)

    loop, vehicle = px4_loop(estimator=Counting())
    vehicle.outbox.append(FakeMsg("ACTUATOR_OUTPUT_STATUS", 1, 1, time_usec=1000, active=4,
                                  actuator=[1500.0] * 4 + [0.0] * 28))
    summary = loop.run()
    assert "ATTITUDE_QUATERNION" in seen and "ACTUATOR_OUTPUT_STATUS" not in seen
    assert summary["fault_detection"]["enabled"] is False
    assert "not rotor speeds" in summary["fault_detection"]["status"]


def test_the_mission_is_flown_in_the_start_frame_after_a_take_off():
    start = hover_state((3.0, -2.0, 0.5))
    start[PSI] = math.pi / 2  # facing north
    loop, _ = px4_loop(start=start, reference=hover_reference((1.0, 0.0, 1.0)))
    summary = loop.run()
    frame = summary["start_frame"]
    assert frame["origin_enu_m"] == pytest.approx([3.0, -2.0, 0.5], abs=1e-6)
    assert frame["heading_rad"] == pytest.approx(math.pi / 2, abs=1e-6)
    assert summary["takeoff_s"] > 0.0
    # mission x (1 m ahead) is local north: (3, -1, 1.5) once the climb is over
    ref = np.asarray(loop.pilot.reference.sample([summary["takeoff_s"] + 1.0])[0])
    assert ref == pytest.approx([3.0, -1.0, 1.5, math.pi / 2], abs=1e-9)
    # the climb starts where the vehicle stands
    assert np.asarray(loop.pilot.reference.sample([0.0])[0])[:3] == pytest.approx([3.0, -2.0, 0.5], abs=1e-9)
    # and the flight lasts the take-off longer than the mission's 2 s (steps of 0.1 s)
    assert summary["steps"] == pytest.approx((2.0 + summary["takeoff_s"]) / 0.1, abs=1.5)


def test_frame_local_keeps_the_autopilots_frame():
    start = hover_state((3.0, -2.0, 0.5))
    loop, _ = px4_loop(start=start, frame="local")
    summary = loop.run()
    assert summary["start_frame"] is None and summary["takeoff_s"] == 0.0
    assert np.asarray(loop.pilot.reference.sample([0.0])[0]) == pytest.approx([0.0, 0.0, 1.0, 0.0])


def test_the_stub_profile_keeps_the_local_frame_and_its_own_thrust_scale():
    clock = FakeClock()
    vehicle = FakeVehicle(clock, x=hover_state((3.0, -2.0, 0.5)))
    loop = OffboardLoop(OffboardConfig(output=None, arm=True, lockstep=True, duration_s=1.0),
                        FakeLink(vehicle, clock), FakeWire(), TelemetryEstimator(),
                        FakeController(PARAMS, clock), hover_reference(), PARAMS, ListRecorder(), clock)
    summary = loop.run()
    assert summary["output"] == "rotors" and summary["start_frame"] is None
    assert summary["thrust_scale"]["source"] == "vehicle file" and vehicle.sent("PARAM_REQUEST_READ") == []
    assert (X, Y, Z) == (8, 10, 6)  # the state order the start frame reads


def test_a_vehicle_already_flying_is_not_taken_over_without_arm_and_is_streamed_a_hold():
    """A PX4 hovering in POSCTL: without --arm the loop waits for the pilot; it streams hover
    thrust with zero rates (PX4 would obey the latest setpoint the moment a pilot switched to
    OFFBOARD: idle thrust would drop it)."""
    clock = FakeClock()
    vehicle = FakeVehicle(clock, lockstep=True, autopilot=PX4_ID, armed=True, landed_state=2,
                          custom_mode=px4_custom_mode(2), x=hover_state((0.0, 0.0, 5.0)),
                          params={"MPC_THR_HOVER": 0.5})
    config = OffboardConfig(output=None, arm=False, lockstep=True, duration_s=2.0)
    loop = OffboardLoop(config, FakeLink(vehicle, clock), FakeWire(), TelemetryEstimator(),
                        FakeController(PARAMS, clock), hover_reference(), PARAMS, ListRecorder(), clock)
    original = loop.tick

    def tick():  # the pilot never switches: stop after 3 s of waiting for them
        original()
        if loop.vclock.t_s > 3.0:
            loop.request_stop()

    loop.tick = tick
    summary = loop.run()
    assert summary["exit_reason"] == "interrupted" and summary["steps"] == 0
    assert [m for _, m in vehicle.sent("COMMAND_LONG") if m.command in (176, 400)] == []
    sent = setpoints(vehicle)
    assert len(sent) > 20 and all(c.kind == "hover" for c in sent[2:])
    assert all(c.thrust_n == pytest.approx(PARAMS.hover_thrust_n) for c in sent[2:])
