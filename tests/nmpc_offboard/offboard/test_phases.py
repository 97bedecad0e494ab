"""PhaseMachine: preflight, the handshake with its retries, flying, leaving, the hand-back."""

from __future__ import annotations

from types import SimpleNamespace

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.mavlink.commands import MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE, CommandTracker
from nmpc_offboard.mavlink.modes import px4_custom_mode
from nmpc_offboard.mavlink.vehicle import VehicleStatus
from nmpc_offboard.offboard.autopilot import PX4_STUB
from nmpc_offboard.offboard.config import ExitReason, OffboardConfig, Phase
from nmpc_offboard.offboard.phases import PhaseMachine
from tests.nmpc_offboard.offboard.test_autopilot import GUIDED_ONLY

OFFBOARD, LOITER = px4_custom_mode(6), px4_custom_mode(4, 3)


def machine(profile=PX4_STUB, **config):
    m = PhaseMachine(OffboardConfig(**{"arm": True, "duration_s": 2.0, **config}), profile,
                     CommandTracker(timeout_s=0.5, retries=1))
    vehicle = VehicleStatus(system_id=1, heartbeats=1, custom_mode=LOITER)
    m.enter(Phase.PREFLIGHT, 0.0, vehicle)
    return m, vehicle


def ack(m: PhaseMachine, command: int, result: int, t_s: float) -> None:
    m.commands.on_ack(SimpleNamespace(command=command, result=result), t_s)


def fly(m: PhaseMachine, vehicle: VehicleStatus) -> None:
    """Through the handshake: stream a second, OFFBOARD accepted, armed."""
    assert m.advance(0.5, vehicle, True) is None  # streams first
    assert m.advance(1.0, vehicle, True) is Phase.REQUEST_OFFBOARD
    assert [c.params[:3] for c in m.commands.due(1.0)] == [(1.0, 6.0, 0.0)]
    vehicle.custom_mode = OFFBOARD
    assert m.advance(1.1, vehicle, True) is Phase.ARMING
    [arm] = m.commands.due(1.1)
    assert arm.command == MAV_CMD_COMPONENT_ARM_DISARM
    vehicle.armed = True
    assert m.advance(1.2, vehicle, True) is Phase.FLYING and m.flight_t_s == 1.2


def test_the_handshake_streams_then_asks_for_the_mode_then_arms_then_flies_the_mission():
    m, vehicle = machine()
    fly(m, vehicle)
    assert m.advance(3.0, vehicle, False) is None and m.flown_s(3.0) == 1.8
    assert m.advance(3.2, vehicle, False) is Phase.HANDBACK  # 2 s of mission
    assert m.exit is ExitReason.COMPLETED and m.message == "mission complete; requested AUTO.LOITER"
    [handback] = m.commands.due(3.2)
    assert handback.params[:3] == (129.0, 4.0, 3.0)  # armed: the flag is kept
    ack(m, MAV_CMD_DO_SET_MODE, 0, 3.3)
    assert m.advance(3.3, vehicle, False) is Phase.DONE


def test_no_estimate_within_the_preflight_timeout_ends_the_run():
    m, vehicle = machine(preflight_timeout_s=2.0)
    assert m.advance(1.9, vehicle, False) is None
    assert m.advance(2.0, vehicle, False) is None and m.phase is Phase.DONE
    assert m.exit is ExitReason.NO_TELEMETRY and "from system 1 within 2 s" in m.message


def test_a_mode_denied_fails_the_handshake_naming_the_answer():
    m, vehicle = machine()
    m.advance(1.0, vehicle, True)
    m.commands.due(1.0)
    ack(m, MAV_CMD_DO_SET_MODE, 2, 1.05)
    assert m.advance(1.1, vehicle, True) is None and m.exit is ExitReason.HANDSHAKE_FAILED
    assert m.message == "vehicle did not accept set mode OFFBOARD: DENIED after 1 attempt(s)"


def test_a_refused_arm_quotes_what_the_vehicle_said():
    m, vehicle = machine()
    m.advance(1.0, vehicle, True)
    m.commands.due(1.0)
    ack(m, MAV_CMD_DO_SET_MODE, 0, 1.05)
    vehicle.custom_mode = OFFBOARD
    assert m.advance(1.1, vehicle, True) is Phase.ARMING
    m.commands.due(1.1)
    vehicle.last_statustext = "Arming denied: Resolve system health failures first"
    ack(m, MAV_CMD_COMPONENT_ARM_DISARM, 2, 1.15)
    assert m.advance(1.2, vehicle, True) is None and m.exit is ExitReason.HANDSHAKE_FAILED
    assert m.message == ("vehicle did not accept arm: DENIED after 1 attempt(s); vehicle says: "
                         "'Arming denied: Resolve system health failures first'")


def test_without_arm_a_pilot_switches_and_arms():
    m, vehicle = machine(arm=False)
    assert m.advance(1.0, vehicle, True) is Phase.WAIT_PILOT and m.commands.due(1.0) == []
    vehicle.custom_mode, vehicle.armed = OFFBOARD, True
    assert m.advance(1.5, vehicle, True) is Phase.FLYING


def test_leaving_the_mode_while_flying_ends_the_run_with_the_vehicles_words_quoted():
    m, vehicle = machine()
    fly(m, vehicle)
    m.on_heartbeat(vehicle)
    vehicle.custom_mode, vehicle.last_statustext = LOITER, "Failsafe\x1b[2J"
    m.on_heartbeat(vehicle)
    assert m.phase is Phase.DONE and m.exit is ExitReason.LEFT_OFFBOARD
    assert m.message == ("vehicle left OFFBOARD (mode AUTO.LOITER); stopped commanding; "
                         "vehicle says: 'Failsafe\\x1b[2J'")


def test_a_stop_before_taking_control_ends_quietly_and_is_honoured_once():
    m, vehicle = machine(arm=False)
    m.request_stop(ExitReason.INTERRUPTED)
    m.request_stop(ExitReason.COMPLETED)  # the first reason stands
    assert m.honour_stop(0.1, vehicle) is None and m.phase is Phase.DONE
    assert m.exit is ExitReason.INTERRUPTED and m.honour_stop(0.2, vehicle) is None


def test_an_unacknowledged_hand_back_says_the_vehicle_is_still_in_our_mode():
    m, vehicle = machine(handback="land")
    fly(m, vehicle)
    assert m.begin_handback(ExitReason.TRACKING_LOST, "off track", 1.5, vehicle) is Phase.HANDBACK
    for t in (1.5, 2.0, 2.5):
        m.commands.due(t)
    m.commands.due(3.0)  # out of retries
    assert m.advance(3.0, vehicle, False) is Phase.DONE
    assert m.message == ("off track; requested AUTO.LAND (hand-back not acknowledged: no answer; "
                         "vehicle still in OFFBOARD)")


def test_another_autopilot_is_another_profile():
    m, vehicle = machine(GUIDED_ONLY, output=OutputMode.RATES)
    assert m.advance(1.0, vehicle, True) is Phase.REQUEST_OFFBOARD
    assert [c.params[:2] for c in m.commands.due(1.0)] == [(1.0, 4.0)]
    vehicle.custom_mode = 4  # GUIDED
    assert m.advance(1.1, vehicle, True) is Phase.ARMING
    vehicle.armed = True
    assert m.advance(1.2, vehicle, True) is Phase.FLYING
    vehicle.custom_mode = 5
    m.on_heartbeat(vehicle)
    assert m.message == "vehicle left GUIDED (mode LOITER); stopped commanding"
