"""Autopilot profiles: the stub's PX4 modes, and a new autopilot as a new profile object."""

from __future__ import annotations

import pytest

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.mavlink.modes import px4_custom_mode
from nmpc_offboard.mavlink.vehicle import VehicleStatus
from nmpc_offboard.offboard.autopilot import PX4_STUB, AutopilotProfile, ModeRequest
from nmpc_offboard.offboard.loop import OffboardConfig, OffboardLoop
from nmpc_offboard.offboard.telemetry import TelemetryEstimator
from nmpc_offboard.params import VehicleParams
from tests.support import fake_vehicle as fake

# An ArduPilot-like profile (DESIGN.md §6a): GUIDED is custom mode 4, the mode number itself.
GUIDED_ONLY = AutopilotProfile(
    name="a GUIDED-mode autopilot", fly=ModeRequest("GUIDED", (4.0,)),
    handback={"loiter": ModeRequest("LOITER", (5.0,)), "land": ModeRequest("LAND", (9.0,))},
    outputs=frozenset({OutputMode.RATES}),
    describe_mode=lambda m: {4: "GUIDED", 5: "LOITER"}.get(m, f"MODE({m})"), flies_in=lambda m: m == 4)


def test_the_stub_profile_reads_px4_custom_modes():
    offboard = VehicleStatus(heartbeats=1, custom_mode=px4_custom_mode(6))
    loiter = VehicleStatus(heartbeats=1, custom_mode=px4_custom_mode(4, 3))
    assert PX4_STUB.in_fly_mode(offboard) and not PX4_STUB.in_fly_mode(loiter)
    assert PX4_STUB.mode_name(loiter) == "AUTO.LOITER"
    assert PX4_STUB.mode_name(VehicleStatus()) == "UNKNOWN" and not PX4_STUB.in_fly_mode(VehicleStatus())
    assert PX4_STUB.handback["land"].name == "AUTO.LAND"


def test_set_mode_keeps_the_armed_flag_and_carries_the_profiles_numbers():
    assert PX4_STUB.set_mode_params(PX4_STUB.fly, armed=False) == (1.0, 6.0, 0.0)
    assert PX4_STUB.set_mode_params(PX4_STUB.handback["loiter"], armed=True) == (129.0, 4.0, 3.0)
    assert GUIDED_ONLY.set_mode_params(GUIDED_ONLY.fly, armed=True) == (129.0, 4.0)


def test_the_stub_obeys_every_output_mode_and_another_profile_may_not():
    for mode in OutputMode:
        PX4_STUB.check_output(mode)
    GUIDED_ONLY.check_output(OutputMode.RATES)
    with pytest.raises(ValueError, match="output.*rates"):
        GUIDED_ONLY.check_output(OutputMode.ROTORS)


def test_the_loop_refuses_an_output_mode_its_autopilot_would_not_obey():
    clock = fake.FakeClock()
    params = VehicleParams()
    with pytest.raises(ValueError, match="GUIDED-mode autopilot"):
        OffboardLoop(OffboardConfig(output=OutputMode.ROTORS), fake.FakeLink(fake.FakeVehicle(clock), clock),
                     fake.FakeWire(), TelemetryEstimator(), fake.FakeController(params), fake.HoldReference(),
                     params, None, clock, profile=GUIDED_ONLY)
