"""Telemetry, commands, lockstep determinism and signing of the stub, driven in-process."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from nmpc_offboard.frames import state_to_ned
from nmpc_offboard.mavlink.codec import MavlinkCodec, odometry_to_ned
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.setpoints import RatesThrust, rates_setpoint_msg
from nmpc_offboard.mavlink.signing import frame_signature, signing_ticks
from nmpc_offboard.params import VehicleParams
from sitl_stub.config import PhysicsConfig, SensorConfig, StubConfig
from sitl_stub.vehicle import Vehicle
from tests.support.sitl_helpers import Client

P = VehicleParams()
KEY = bytes(range(1, 33))
ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED


def counts(msgs) -> Counter:
    return Counter(m.name for m in msgs)


def test_default_stream_rates_and_content_at_rest():
    c = Client(Vehicle(StubConfig()))
    got = counts(c.advance(1.0))
    for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY", "HIGHRES_IMU",
                 "ACTUATOR_OUTPUT_STATUS"):
        assert got[name] == 50, name
    for name in ("HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "SYSTEM_TIME"):
        assert got[name] == 1, name
    imu = c.latest["HIGHRES_IMU"]
    assert imu.zacc == pytest.approx(-9.81) and abs(imu.xacc) < 1e-9
    odo = c.latest["ODOMETRY"]
    assert (odo.frame_id, odo.child_frame_id) == (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD)
    assert c.latest["EXTENDED_SYS_STATE"].landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
    assert c.latest["HEARTBEAT"].system_status == mavlink2.MAV_STATE_STANDBY
    assert c.latest["LOCAL_POSITION_NED"].time_boot_ms == 1000


def test_telemetry_is_the_true_state_in_ned_frd():
    v = Vehicle(StubConfig(physics=PhysicsConfig(initial_position_enu_m=(1.0, 2.0, 3.0),
                                                 initial_yaw_rad=0.3)))
    c = Client(v)
    truth = state_to_ned(v.physics.x)
    lp = c.latest["LOCAL_POSITION_NED"]
    np.testing.assert_allclose([lp.x, lp.y, lp.z], truth.position_ned_m, atol=1e-6)
    assert [lp.x, lp.y, lp.z] == pytest.approx([2.0, 1.0, -3.0])
    q = c.latest["ATTITUDE_QUATERNION"]
    np.testing.assert_allclose([q.q1, q.q2, q.q3, q.q4], truth.q_wxyz, atol=1e-6)
    assert c.latest["ATTITUDE"].yaw == pytest.approx(math.pi / 2 - 0.3, abs=1e-6)
    ned = odometry_to_ned(c.latest["ODOMETRY"])
    np.testing.assert_allclose(ned.position_ned_m, truth.position_ned_m, atol=1e-6)


def test_set_message_interval_changes_and_stops_a_stream():
    c = Client(Vehicle(StubConfig()))
    att = mavlink2.MAVLINK_MSG_ID_ATTITUDE
    assert c.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, att, 100_000) == ACCEPTED
    assert counts(c.advance(1.0))["ATTITUDE"] == 10
    assert c.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1) == ACCEPTED
    assert counts(c.advance(1.0))["ATTITUDE"] == 0
    assert c.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0) == ACCEPTED
    assert counts(c.advance(1.0))["ATTITUDE"] == 50
    assert c.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == mavlink2.MAV_RESULT_UNSUPPORTED


@pytest.mark.parametrize("name", ["AUTOPILOT_VERSION", "HOME_POSITION", "EXTENDED_SYS_STATE"])
def test_request_message_is_acked_and_answered(name):
    c = Client(Vehicle(StubConfig()))
    replies = c.send(c.codec.command_long(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE,
                                          [getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")]))
    assert [m.name for m in replies][:2] == ["COMMAND_ACK", name]
    assert replies[0].msg.result == ACCEPTED and replies[0].msg.target_system == 255
    if name == "AUTOPILOT_VERSION":
        assert replies[1].msg.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def test_timesync_is_answered_with_our_clock_and_their_stamp():
    c = Client(Vehicle(StubConfig()))
    c.advance(0.5)
    [reply] = c.send(mavlink2.MAVLink_timesync_message(0, 123456789))
    assert reply.name == "TIMESYNC" and reply.msg.ts1 == 123456789 and reply.msg.tc1 == 500_000_000
    assert c.send(mavlink2.MAVLink_timesync_message(5, 1)) == []  # a reply is not answered


def test_sensor_noise_has_the_configured_spread():
    v = Vehicle(StubConfig(sensors=SensorConfig(position_noise_m=0.1, rate_noise_rad_s=0.02),
                           physics=PhysicsConfig(initial_position_enu_m=(0, 0, 0))))
    c = Client(v)
    msgs = c.advance(4.0)
    xs = [m.msg.x for m in msgs if m.name == "LOCAL_POSITION_NED"]
    ps = [m.msg.rollspeed for m in msgs if m.name == "ATTITUDE"]
    assert np.std(xs) == pytest.approx(0.1, rel=0.25) and abs(np.mean(xs)) < 0.05
    assert np.std(ps) == pytest.approx(0.02, rel=0.25)


def test_latency_delays_sensor_messages_but_keeps_their_stamps():
    v = Vehicle(StubConfig(sensors=SensorConfig(latency_s=0.1)))
    c = Client(v)
    assert "ATTITUDE" not in c.latest
    c.advance(0.098)
    assert "ATTITUDE" not in c.latest
    c.advance(0.004)
    assert c.latest["ATTITUDE"].time_boot_ms == 0
    c.advance(0.5)
    assert c.latest["ATTITUDE"].time_boot_ms == pytest.approx(500, abs=20)


# ---- lockstep --------------------------------------------------------------------------------------
def lockstep_run(seed: int, steps: int = 25) -> list[bytes]:
    cfg = StubConfig(physics=PhysicsConfig(scenario="noisy", initial_position_enu_m=(0, 0, 0)),
                     sensors=SensorConfig(position_noise_m=0.05, attitude_noise_rad=0.01),
                     seed=seed, lockstep_period_s=0.1)
    v = Vehicle(cfg)
    codec = MavlinkCodec(255, 190)
    frames = v.start()
    frames += v.receive(codec.encode(codec.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1])))
    for k in range(steps):
        sp = RatesThrust(np.array([0.0, 0.0, 0.1]), P.hover_thrust_n * 1.1)
        frames += v.receive(codec.encode(rates_setpoint_msg(sp, v.scales, time_boot_ms=k)))
        if k == 5:
            frames += v.receive(codec.encode(codec.command_long(1, 1, mavlink2.MAV_CMD_DO_SET_MODE,
                                                                [1, 6, 0])))
    return frames


def test_lockstep_runs_with_the_same_seed_are_identical_and_other_seeds_differ():
    a, b, c = lockstep_run(7), lockstep_run(7), lockstep_run(8)
    assert a == b
    assert a != c
    rx = MavlinkCodec(255, 190)
    msgs = [m for f in a for m in rx.decode(f)]
    assert msgs[-1].name == "SYSTEM_TIME"
    assert min(m.msg.z for m in msgs if m.name == "LOCAL_POSITION_NED") < -0.1  # it flew


def test_each_lockstep_setpoint_advances_one_period_and_ends_with_the_marker():
    v = Vehicle(StubConfig(lockstep_period_s=0.1))
    c = Client(v)
    for k in range(1, 4):
        replies = c.rates([0, 0, 0], 0.0)
        assert replies[-1].name == "SYSTEM_TIME" and replies[-1].msg.time_boot_ms == 100 * k
        assert counts(replies)["ODOMETRY"] == 5
        odo = [m.msg for m in replies if m.name == "ODOMETRY"]
        assert odo[-1].time_usec == 100_000 * k
    assert c.arm() == ACCEPTED and v.t_us == 300_000  # commands do not advance time
    assert v.receive(b"garbage") == [] and v.t_us == 300_000


# ---- signing ----------------------------------------------------------------------------------------
def signed_vehicle() -> tuple[Vehicle, Client]:
    v = Vehicle(StubConfig(signing_key=KEY, lockstep_period_s=0.1))
    return v, Client(v, signing_key=KEY)


def test_signed_stub_accepts_signed_traffic_and_signs_its_own():
    v, c = signed_vehicle()
    assert c.received and all(m.signed for m in c.received)
    assert c.arm() == mavlink2.MAV_RESULT_ACCEPTED
    c.rates([0, 0, 0], 0.0)
    assert v.t_us == 100_000 and v.stats()["setpoints_accepted"] == 1


def test_signed_stub_rejects_unsigned_and_wrongly_signed_setpoints_and_commands():
    v, _ = signed_vehicle()
    sp = rates_setpoint_msg(RatesThrust(np.zeros(3), 1.0), v.scales)
    for codec in (MavlinkCodec(255, 190), MavlinkCodec(255, 190, signing_key=bytes(32))):
        assert v.receive(codec.encode(sp)) == []
        assert v.receive(codec.encode(codec.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                                                         [1]))) == []
    s = v.stats()
    assert s["rejected_unsigned"] == 2 and s["rejected_bad_signature"] == 2
    assert v.t_us == 0 and not v.autopilot.armed and s["setpoints_accepted"] == 0


def test_replayed_signed_setpoint_is_rejected():
    v, c = signed_vehicle()
    frame = c.codec.encode(rates_setpoint_msg(RatesThrust(np.zeros(3), 1.0), v.scales))
    assert v.receive(frame)
    assert v.receive(frame) == [] and v.stats()["rejected_replay"] == 1 and v.t_us == 100_000


def test_forged_far_future_packet_does_not_lock_out_the_genuine_client():
    v, c = signed_vehicle()
    c.rates([0, 0, 0], 1.0)
    genuine = c.codec.encode(rates_setpoint_msg(RatesThrust(np.zeros(3), 1.0), v.scales))
    forged = genuine[:-13] + frame_signature(bytes(32), genuine[:-13], genuine[-13], signing_ticks(4e9))
    assert v.receive(forged) == []
    assert v.receive(genuine) and v.t_us == 200_000
    assert c.arm() == mavlink2.MAV_RESULT_ACCEPTED


def test_global_position_is_home_plus_the_local_offset():
    v = Vehicle(StubConfig(physics=PhysicsConfig(initial_position_enu_m=(100.0, 50.0, 10.0))))
    c = Client(v)
    g = c.latest["GLOBAL_POSITION_INT"]
    assert g.relative_alt == 10_000 and g.alt == 488_000 + 10_000 and g.hdg == 9000  # facing east
    assert (g.lat - 473977420) * 1e-7 == pytest.approx(math.degrees(50.0 / 6_371_000.0), rel=1e-3)
    assert g.lon > 85455940 and c.latest["GPS_RAW_INT"].fix_type == mavlink2.GPS_FIX_TYPE_3D_FIX
    assert counts(c.advance(1.0))["GLOBAL_POSITION_INT"] == 5
