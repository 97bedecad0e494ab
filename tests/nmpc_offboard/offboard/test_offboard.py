"""The offboard loop against a fake vehicle: handshake, failsafes, deadlines, filtering, logging."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.errors import LinkError
from nmpc_offboard.faults import MotorFault
from nmpc_offboard.mavlink.modes import px4_custom_mode
from nmpc_offboard.offboard.loop import ExitReason, OffboardConfig, OffboardLoop, Phase
from nmpc_offboard.offboard.telemetry import TelemetryEstimator
from nmpc_offboard.params import VehicleParams
from tests.support.fake_vehicle import (
    FakeClock,
    FakeController,
    FakeLink,
    FakeMsg,
    FakeVehicle,
    FakeWire,
    HoldReference,
    ListRecorder,
)

PARAMS = VehicleParams()


def make_loop(vehicle_kw=None, config_kw=None, controller_kw=None, extra=None, estimator=None):
    clock = FakeClock()
    vkw = {"lockstep": True, **(vehicle_kw or {})}
    vehicle = FakeVehicle(clock, **vkw)
    ckw = {"arm": True, "lockstep": vkw["lockstep"], "duration_s": 2.0, **(config_kw or {})}
    config = OffboardConfig(**ckw)
    controller = FakeController(PARAMS, clock, **(controller_kw or {}))
    recorder = ListRecorder()
    statuses: list[str] = []
    loop = OffboardLoop(config, FakeLink(vehicle, clock, extra), FakeWire(),
                        estimator or TelemetryEstimator(), controller, HoldReference(), PARAMS,
                        recorder, clock, on_status=statuses.append,
                        address=FakeLink.description)
    return loop, vehicle, controller, recorder, statuses


def commands(vehicle, command_id):
    return [(t, m) for t, m in vehicle.sent("COMMAND_LONG") if m.command == command_id]


def test_handshake_streams_first_then_offboard_then_arm_and_hands_back():
    loop, vehicle, controller, _, _ = make_loop()
    summary = loop.run()
    assert summary["exit_reason"] == "completed" and summary["ok"]
    setpoints = vehicle.sent("SETPOINT")
    t_mode = commands(vehicle, 176)[0][0]
    t_arm = commands(vehicle, 400)[0][0]
    streamed_before = [t for t, _ in setpoints if t < t_mode]
    assert len(streamed_before) >= 10  # >= 1 s of setpoints at 10 Hz before OFFBOARD
    assert t_mode < t_arm
    # telemetry requested with SET_MESSAGE_INTERVAL before anything else
    intervals = commands(vehicle, 511)
    assert {int(m.params[0]) for _, m in intervals} >= {31, 32}
    # flew 2 s of mission (20 steps at Ts = 0.1 s) and then asked for AUTO.LOITER
    assert summary["steps"] == pytest.approx(20, abs=1)
    last_mode = commands(vehicle, 176)[-1][1]
    assert (int(last_mode.params[1]), int(last_mode.params[2])) == (4, 3)
    assert vehicle.custom_mode == px4_custom_mode(4, 3)
    assert controller.resets == 1
    # idle before the flight, controller commands during it
    kinds = [m.command.kind for _, m in setpoints]
    assert kinds[0] == "idle" and "control" in kinds
    assert summary["frames_tx"] > summary["steps"] and summary["frames_rx"] > 0


def test_own_heartbeat_is_sent_once_per_second():
    loop, vehicle, _, _, _ = make_loop(config_kw={"duration_s": 3.0})
    loop.run()
    beats = [t for t, m in vehicle.received if m.get_type() == "HEARTBEAT"]
    assert len(beats) >= 4
    gaps = np.diff(beats)
    assert np.all(gaps > 0.85) and np.all(gaps < 1.25)
    assert all(m.type == 18 for _, m in vehicle.received if m.get_type() == "HEARTBEAT")


def test_no_heartbeat_raises_link_error_naming_the_address():
    loop, *_ = make_loop(vehicle_kw={"heartbeat_at_start": False, "send_telemetry": False,
                                     "silent_after_s": -1.0},
                         config_kw={"heartbeat_timeout_s": 2.0})
    with pytest.raises(LinkError, match=r"no HEARTBEAT .* udp:127\.0\.0\.1:14550"):
        loop.run()


def test_link_loss_stops_commanding_and_reports():
    loop, vehicle, *_ = make_loop(vehicle_kw={"silent_after_s": 2.5}, config_kw={"duration_s": 10.0})
    summary = loop.run()
    assert summary["exit_reason"] == "link_lost" and not summary["ok"]
    assert "link lost" in summary["message"] and "udp:127.0.0.1:14550" in summary["message"]
    # nothing is sent once the vehicle is silent (the last setpoint is the one it did not answer)
    late = [t for t, m in vehicle.received if t > 2.5 + 0.11]
    assert late == []


def test_temporarily_rejected_offboard_is_retried():
    loop, vehicle, *_ = make_loop(vehicle_kw={"reject_mode": [1, 1]})
    summary = loop.run()
    assert summary["ok"]
    assert len(commands(vehicle, 176)) >= 3 + 1  # two refusals, the acceptance, the hand-back


def test_denied_arming_fails_the_handshake_clearly():
    loop, vehicle, *_ = make_loop(vehicle_kw={"reject_arm": [2]})
    summary = loop.run()
    assert summary["exit_reason"] == "handshake_failed"
    assert "arm" in summary["message"] and "DENIED" in summary["message"]
    assert summary["steps"] == 0


def test_unanswered_commands_time_out_after_the_retries():
    loop, vehicle, *_ = make_loop(vehicle_kw={"ignore_commands": True},
                                  config_kw={"command_retries": 2})
    summary = loop.run()
    assert summary["exit_reason"] == "handshake_failed"
    assert "no answer" in summary["message"]
    assert len(commands(vehicle, 176)) == 3


def test_without_arm_waits_for_the_pilot_and_does_not_command_the_mode():
    loop, vehicle, *_ = make_loop(config_kw={"arm": False, "duration_s": 1.0})
    loop.request_stop()  # the stop is honoured while waiting: no hand-back needed
    summary = loop.run()
    assert commands(vehicle, 176) == [] and commands(vehicle, 400) == []
    assert summary["exit_reason"] == "interrupted" and summary["steps"] == 0


def test_stop_request_hands_back_with_loiter():
    loop, vehicle, controller, _, _ = make_loop(config_kw={"duration_s": None})
    original = controller.step

    def step(*args, **kwargs):
        if len(controller.calls) == 15:
            loop.request_stop()
        return original(*args, **kwargs)

    controller.step = step
    summary = loop.run()
    assert summary["exit_reason"] == "interrupted" and summary["ok"]
    assert "AUTO.LOITER" in summary["message"]
    assert vehicle.custom_mode == px4_custom_mode(4, 3)


def test_land_hand_back_requests_auto_land():
    loop, vehicle, *_ = make_loop(config_kw={"handback": "land"})
    loop.run()
    assert vehicle.custom_mode == px4_custom_mode(4, 6)


def test_vehicle_leaving_offboard_ends_the_flight():
    loop, vehicle, *_ = make_loop(vehicle_kw={"leave_offboard_at_s": 3.0},
                                  config_kw={"duration_s": 10.0})
    summary = loop.run()
    assert summary["exit_reason"] == "left_offboard"
    assert "AUTO.LOITER" in summary["message"]


class UnhealthyAfter(TelemetryEstimator):
    def __init__(self, t_bad_s: float):
        super().__init__()
        self.t_bad_s = t_bad_s

    def estimate(self, t_s):
        e = super().estimate(t_s)
        if e is not None and t_s >= self.t_bad_s:
            return type(e)(e.t_s, e.state, e.covariance_diagonal, False, "innovation check failed")
        return e


def test_unhealthy_estimator_gives_hover_setpoints_and_a_report():
    loop, vehicle, controller, recorder, _ = make_loop(estimator=UnhealthyAfter(2.0),
                                                       config_kw={"duration_s": 2.0,
                                                                  "unhealthy_handback_s": 5.0})
    summary = loop.run()
    assert summary["hover_steps"] > 5 and summary["estimator_alarms"] == 1
    hover = [m.command for _, m in vehicle.sent("SETPOINT") if m.command.kind == "hover"]
    assert hover and np.allclose(hover[0].omega_rad_s, PARAMS.hover_omega_rad_s)
    assert any("estimator unhealthy" in text for _, text in recorder.logs)


def test_other_systems_are_ignored():
    intruder = [FakeMsg("HEARTBEAT", 7, 1, type=2, autopilot=12, base_mode=129,
                        custom_mode=px4_custom_mode(6))] * 3
    loop, vehicle, *_ = make_loop(extra=intruder, config_kw={"target_system": 1})
    summary = loop.run()
    assert summary["ignored_messages"] == 3 and summary["ok"]
    assert loop.target_system == 1


def test_only_the_vehicles_own_datagrams_may_move_a_listening_links_peer():
    intruder = [FakeMsg("HEARTBEAT", 7, 1, type=2, autopilot=12, base_mode=129,
                        custom_mode=px4_custom_mode(6)), b"\x00garbage"]
    loop, *_ = make_loop(extra=intruder, config_kw={"target_system": 1})
    vouched: list[object] = []

    def confirm_sender() -> None:
        vouched.append(loop.link.last)

    original_recv = loop.link.recv

    def recv(timeout_s):
        loop.link.last = data = original_recv(timeout_s)
        return data

    loop.link.recv, loop.link.confirm_sender = recv, confirm_sender
    assert loop.run()["ok"]
    assert vouched, "the vehicle's datagrams confirm the sender"
    assert all(d not in intruder for d in vouched), "an intruder's datagram never does"


def test_garbage_datagrams_are_survived():
    loop, *_ = make_loop(extra=[b"\x00garbage", b""])
    assert loop.run()["ok"]


def test_overruns_are_counted_and_use_the_previous_plan_in_real_time():
    loop, vehicle, controller, _, _ = make_loop(
        vehicle_kw={"lockstep": False}, config_kw={"lockstep": False, "duration_s": 2.0,
                                                   "max_overrun_fraction": 1.0},
        controller_kw={"cost_s": 0.15, "rate_dpsi": 0.3})
    summary = loop.run()
    assert summary["overruns"] >= 1 and summary["overruns"] == summary["steps"]
    kinds = [m.command.kind for _, m in vehicle.sent("SETPOINT")]
    assert "shifted" in kinds and "control" not in kinds


def test_a_loop_that_keeps_missing_its_deadline_hands_back():
    loop, vehicle, *_ = make_loop(vehicle_kw={"lockstep": False},
                                  config_kw={"lockstep": False, "duration_s": 10.0},
                                  controller_kw={"cost_s": 0.15})
    summary = loop.run()
    assert summary["exit_reason"] == "deadline_missed" and not summary["ok"]
    assert "were late" in summary["message"] and "AUTO.LOITER" in summary["message"]
    # more than half of a 20-tick window late: overrun steps plus the periods skipped meanwhile
    assert summary["overruns"] + summary["skipped_ticks"] == 13 and summary["steps"] <= 11
    assert vehicle.custom_mode == px4_custom_mode(4, 3)


def test_a_vehicle_far_from_its_reference_is_handed_back():
    loop, vehicle, controller, _, _ = make_loop(config_kw={"duration_s": 10.0})
    loop.reference.point = np.array([5.0, 0.0, 1.0, 0.0])  # the fake vehicle does not move
    summary = loop.run()
    assert summary["exit_reason"] == "tracking_lost" and "exceeds 3 m" in summary["message"]
    assert summary["steps"] == 1


def test_real_time_loop_without_overruns_holds_its_rate():
    loop, vehicle, *_ = make_loop(vehicle_kw={"lockstep": False},
                                  config_kw={"lockstep": False, "duration_s": 2.0, "rate_hz": 20.0},
                                  controller_kw={"cost_s": 0.002})
    summary = loop.run()
    assert summary["ok"] and summary["overruns"] == 0
    assert summary["steps"] == pytest.approx(40, abs=2)


def test_rates_output_uses_the_predicted_body_rates():
    loop, vehicle, *_ = make_loop(config_kw={"output": OutputMode.RATES},
                                  controller_kw={"rate_dpsi": 0.4})
    loop.run()
    flying = [m.command for _, m in vehicle.sent("SETPOINT") if m.command.kind == "control"]
    assert flying and flying[0].body_rates_flu_rad_s[2] == pytest.approx(0.4)


def test_every_exchange_and_the_numerics_are_recorded():
    loop, vehicle, _, recorder, statuses = make_loop()
    summary = loop.run()
    rx = [r for r in recorder.mavlink if r[0] == "rx"]
    tx = [r for r in recorder.mavlink if r[0] == "tx"]
    assert len(rx) == summary["frames_rx"] and len(tx) == summary["frames_tx"]
    assert {"/estimator/state", "/nmpc/reference", "/nmpc/prediction",
            "/nmpc/solver_stats"} <= recorder.topics()
    state = next(p for t, p, _ in recorder.json if t == "/estimator/state")
    assert len(state["x"]) == 12 and len(state["P_diag"]) == 12
    assert statuses and "t=" in statuses[-1]
    assert loop.phase is Phase.DONE


def test_lockstep_log_time_is_vehicle_time():
    loop, vehicle, _, recorder, _ = make_loop()
    loop.run()
    stamps = [ns for t, _, ns in recorder.json if t == "/nmpc/solver_stats"]
    assert stamps == sorted(stamps)
    assert stamps[-1] / 1e9 == pytest.approx(vehicle.t_s, abs=0.25)


def test_exit_reason_ok_flags():
    assert ExitReason.COMPLETED.ok and ExitReason.INTERRUPTED.ok
    assert not ExitReason.LINK_LOST.ok


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="handback"):
        OffboardConfig(handback="fly-away")
    with pytest.raises(ValueError, match="rate_hz"):
        OffboardConfig(rate_hz=0.0)


def test_real_time_preflight_streams_a_second_on_a_vehicle_that_booted_long_ago():
    loop, vehicle, *_ = make_loop(vehicle_kw={"lockstep": False, "t_s": 50.0},
                                  config_kw={"lockstep": False, "duration_s": 1.0})
    summary = loop.run()
    assert summary["ok"]
    t_mode = commands(vehicle, 176)[0][0]
    assert len([t for t, _ in vehicle.sent("SETPOINT") if t < t_mode]) >= 9


def test_a_lasting_bad_estimate_hands_the_vehicle_back():
    loop, vehicle, *_ = make_loop(estimator=UnhealthyAfter(2.0), config_kw={"duration_s": 10.0})
    summary = loop.run()
    assert summary["exit_reason"] == "estimator_unhealthy" and not summary["ok"]
    assert "AUTO.LOITER" in summary["message"] and "innovation check failed" in summary["message"]
    assert vehicle.custom_mode == px4_custom_mode(4, 3)
    assert 9 <= summary["hover_steps"] <= 13  # about unhealthy_handback_s = 1 s of hover


def test_a_lockstep_vehicle_that_stops_stepping_is_reported_not_waited_for_forever():
    loop, vehicle, *_ = make_loop(vehicle_kw={"stall_after_s": 2.0},
                                  config_kw={"duration_s": 10.0, "telemetry_timeout_s": 1.5})
    summary = loop.run()
    assert summary["exit_reason"] == "vehicle_stalled" and not summary["ok"]
    assert "stopped advancing" in summary["message"] and "--signing-key" in summary["message"]


class FlakyEstimator(TelemetryEstimator):
    """Unhealthy every other call: never 1 s in a row, but half of the flight is blind."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def estimate(self, t_s):
        e = super().estimate(t_s)
        self.calls += 1
        if e is not None and self.calls % 3 != 0:
            return type(e)(e.t_s, e.state, e.covariance_diagonal, False, "flaky")
        return e


def test_an_intermittently_bad_estimate_also_hands_back():
    loop, vehicle, *_ = make_loop(estimator=FlakyEstimator(), config_kw={"duration_s": 10.0})
    summary = loop.run()
    assert summary["exit_reason"] == "estimator_unhealthy"
    assert "flew on a bad estimate" in summary["message"]


class _ParamsRecordingController(FakeController):
    """Records the rotor limits the loop hands over at each step."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.limits: list[tuple[float, tuple[float, ...] | None]] = []

    def step(self, t_s, x_hat, reference, params=None):
        self.limits.append((t_s, None if params is None else params.omega_max_rad_s))
        return super().step(t_s, x_hat, reference, params)


def test_a_declared_motor_fault_reaches_the_controller_and_is_reported():
    clock = FakeClock()
    vehicle = FakeVehicle(clock, lockstep=True)
    config = OffboardConfig(arm=True, lockstep=True, duration_s=2.0, motor_faults=(MotorFault(1.0, 3, 0.0),))
    controller = _ParamsRecordingController(PARAMS, clock)
    recorder = ListRecorder()
    loop = OffboardLoop(config, FakeLink(vehicle, clock), FakeWire(), TelemetryEstimator(),
                        controller, HoldReference(), PARAMS, recorder, clock,
                        address=FakeLink.description)
    summary = loop.run()
    assert summary["ok"]
    # (the step at t = 1.0 itself may fall either side: mission time is a float difference)
    before = [lim for t, lim in controller.limits if t < 0.95]
    after = [lim for t, lim in controller.limits if t > 1.05]
    assert before and all(lim is None for lim in before)
    assert after and all(lim == (400.0, 400.0, 0.0, 400.0) for lim in after)
    # a failed rotor makes zero yaw torque at hover impossible: the report says yaw is given up
    # (and the climb authority left: none holding yaw, 1.57 × the weight without)
    assert summary["motor_faults"] == [{"t_s": 1.0, "rotor": 3, "fraction": 0.0, "source": "declared",
                                        "given_up": ["yaw"], "thrust_to_weight": 0.0,
                                        "thrust_to_weight_yaw_free": 1.571}]


def test_a_bad_motor_fault_declaration_is_rejected():
    with pytest.raises(ValueError, match="rotor"):
        OffboardConfig(motor_faults=(MotorFault(1.0, 5, 0.5),))


class _DeschededController(FakeController):
    """One step during which the process was not scheduled for ``stall_s`` (a loaded machine)."""

    def __init__(self, params, clock, at_call: int, stall_s: float):
        super().__init__(params, clock)
        self.at_call, self.stall_s = at_call, stall_s

    def step(self, t_s, x_hat, reference, params=None):
        if len(self.calls) == self.at_call:
            self.clock.t_s += self.stall_s
        return super().step(t_s, x_hat, reference, params)


def test_a_loop_descheduled_past_the_link_timeout_reads_the_waiting_telemetry_before_calling_the_link_lost():
    loop, vehicle, *_ = make_loop(vehicle_kw={"lockstep": False},
                                  config_kw={"duration_s": 4.0, "overrun_window": 40})
    loop.controller = _DeschededController(PARAMS, loop.clock, at_call=10, stall_s=1.1)
    summary = loop.run()
    assert summary["exit_reason"] == "completed", summary["message"]
    assert summary["overruns"] == 1 and summary["skipped_ticks"] >= 10


def test_a_vehicle_that_really_went_silent_is_still_a_lost_link_in_real_time():
    loop, *_ = make_loop(vehicle_kw={"lockstep": False, "silent_after_s": 2.5},
                         config_kw={"duration_s": 10.0})
    summary = loop.run()
    assert summary["exit_reason"] == "link_lost"


def test_loop_wall_time_starts_when_the_vehicle_is_heard():
    """``loop_wall_s`` leaves out the wait for a vehicle that is still starting (a simulator
    started beside the controller); ``wall_s`` counts from the loop's creation."""
    loop, _, _, _, _ = make_loop()
    loop.clock.t_s += 5.0  # the loop was built 5 s before it runs
    summary = loop.run()
    assert summary["exit_reason"] == "completed"
    assert summary["wall_s"] == pytest.approx(summary["loop_wall_s"] + 5.0)
    assert summary["loop_wall_s"] >= 0.0
