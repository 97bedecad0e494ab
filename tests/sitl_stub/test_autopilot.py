"""Autopilot behaviour of the stub, driven in-process: arming, OFFBOARD, failsafe, setpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
)
from nmpc_offboard.params import VehicleParams
from sitl_stub.config import AutopilotConfig, PhysicsConfig, StubConfig
from sitl_stub.vehicle import Vehicle
from tests.support.sitl_helpers import Client

P = VehicleParams()
HOVER_N = P.hover_thrust_n
HOVER_W = P.hover_omega_rad_s
ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
PERIOD = 0.02


def client(lockstep: bool = True, z0: float = 0.0, yaw_enu: float = 0.0, **ap) -> Client:
    cfg = StubConfig(physics=PhysicsConfig(initial_position_enu_m=(0.0, 0.0, z0), initial_yaw_rad=yaw_enu),
                     autopilot=AutopilotConfig(**ap), lockstep_period_s=PERIOD if lockstep else None)
    return Client(Vehicle(cfg))


def altitude_thrust(c: Client, z_target_m: float) -> float:
    """A client-side altitude loop on the telemetry (z up = −z_NED)."""
    lp = c.latest["LOCAL_POSITION_NED"]
    return HOVER_N * (1.0 + 0.6 * (z_target_m + lp.z) + 0.6 * lp.vz)


def fly_altitude(c: Client, z_target_m: float, seconds: float, lockstep: bool = True) -> list[float]:
    heights = []
    for _ in range(round(seconds / PERIOD)):
        c.rates([0.0, 0.0, 0.0], altitude_thrust(c, z_target_m))
        if not lockstep:
            c.advance(PERIOD)
        heights.append(-c.z_ned)
    return heights


def enter_offboard(c: Client, lockstep: bool = True) -> None:
    for _ in range(5):
        c.rates([0.0, 0.0, 0.0], altitude_thrust(c, -c.z_ned))
        if not lockstep:
            c.advance(PERIOD)
    assert c.set_mode(PX4_MAIN_OFFBOARD) == ACCEPTED
    assert c.is_mode(PX4_MAIN_OFFBOARD)


def airborne(yaw_enu: float = 0.0) -> Client:
    """A vehicle hovering at 3 m in OFFBOARD, force-armed in the air."""
    c = client(z0=3.0, yaw_enu=yaw_enu)
    assert c.arm(force=True) == ACCEPTED
    enter_offboard(c)
    fly_altitude(c, 3.0, 0.2)
    return c


# ---- arming and modes --------------------------------------------------------------------------
def test_arm_stream_offboard_and_hold_altitude():
    c = client()
    assert c.latest["HEARTBEAT"].type == mavlink2.MAV_TYPE_QUADROTOR
    assert c.latest["HEARTBEAT"].autopilot == mavlink2.MAV_AUTOPILOT_GENERIC  # PX4's modes, not PX4
    assert c.arm() == ACCEPTED
    assert c.latest["HEARTBEAT"].base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    enter_offboard(c)
    heights = fly_altitude(c, 1.0, 6.0)
    assert max(abs(h - 1.0) for h in heights[-100:]) < 0.05
    assert c.is_mode(PX4_MAIN_OFFBOARD) and not c.vehicle.autopilot.failsafe
    ext = c.latest["EXTENDED_SYS_STATE"]
    assert ext.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR


def test_offboard_without_a_stream_is_refused():
    c = client()
    assert c.arm() == ACCEPTED
    assert c.set_mode(PX4_MAIN_OFFBOARD) == REJECTED
    c.rates([0, 0, 0], 0.0)  # two setpoints are not a stream yet (> 2 Hz over the last second)
    c.rates([0, 0, 0], 0.0)
    assert c.set_mode(PX4_MAIN_OFFBOARD) == REJECTED
    assert c.is_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)


def test_a_stale_stream_no_longer_allows_offboard():
    c = client(lockstep=False)
    for _ in range(10):
        c.rates([0, 0, 0], 0.0)
        c.advance(PERIOD)
    c.advance(0.6)
    assert c.set_mode(PX4_MAIN_OFFBOARD) == REJECTED


def test_arming_in_the_air_and_disarming_in_the_air_are_refused_unless_forced():
    c = client(z0=3.0)
    assert c.arm() == REJECTED
    assert c.arm(force=True) == ACCEPTED
    assert c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0) == REJECTED
    assert c.vehicle.autopilot.armed


def test_unknown_command_and_mode_are_unsupported():
    c = client()
    assert c.command(mavlink2.MAV_CMD_DO_SET_HOME, 1) == mavlink2.MAV_RESULT_UNSUPPORTED
    assert c.set_mode(9, 0) == mavlink2.MAV_RESULT_UNSUPPORTED
    assert c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, math.nan) == mavlink2.MAV_RESULT_DENIED


def test_commands_for_another_system_or_component_are_ignored_broadcast_accepted():
    c = client()
    assert c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(2, 1)) is None
    assert c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 5)) is None
    assert not c.vehicle.autopilot.armed
    assert c.vehicle.stats()["ignored_other_target"] == 2
    assert c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(0, 0)) == ACCEPTED


def test_posctl_and_land_modes_are_flown_by_the_stub():
    c = client(z0=1.5)
    c.arm(force=True)
    assert c.set_mode(PX4_MAIN_POSCTL) == ACCEPTED
    c.vehicle.advance_by(1.0)
    assert c.vehicle.physics.x[6] == pytest.approx(1.5, abs=0.05)
    assert c.command(mavlink2.MAV_CMD_NAV_LAND) == ACCEPTED
    c.take(c.vehicle.advance_by(5.0))
    assert c.vehicle.physics.on_ground and not c.vehicle.autopilot.armed


# ---- failsafe ------------------------------------------------------------------------------------
def test_stream_loss_triggers_hold_then_a_soft_landing_and_disarm():
    c = client(lockstep=False, failsafe_hold_s=1.0)
    assert c.arm() == ACCEPTED
    enter_offboard(c, lockstep=False)
    fly_altitude(c, 1.5, 3.0, lockstep=False)
    c.advance(0.9)  # no setpoints: still within the 1.0 s timeout
    assert c.is_mode(PX4_MAIN_OFFBOARD)
    c.advance(0.3)
    assert c.is_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
    assert c.latest["HEARTBEAT"].system_status == mavlink2.MAV_STATE_CRITICAL
    texts = [m.msg.text for m in c.received if m.name == "STATUSTEXT"]
    assert any("Failsafe" in t for t in texts)
    z_hold = -c.z_ned
    assert z_hold == pytest.approx(1.5, abs=0.15)
    c.advance(0.5)
    assert c.is_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)  # holding
    assert abs(-c.z_ned - z_hold) < 0.1
    c.advance(0.6)
    assert c.is_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)
    c.advance(4.5)
    ph = c.vehicle.physics
    assert ph.on_ground and ph.touchdown_speed_m_s is not None and ph.touchdown_speed_m_s < 0.8
    assert not c.vehicle.autopilot.armed
    assert c.latest["EXTENDED_SYS_STATE"].landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND


# ---- the three setpoint modes: signs and frames ----------------------------------------------------
@pytest.mark.parametrize("axis", ["roll", "pitch", "yaw"])
def test_rates_mode_steps_turn_the_vehicle_the_frd_way(axis):
    c = airborne(yaw_enu=math.pi / 2)  # facing north: NED yaw 0
    att0 = c.latest["ATTITUDE"]
    assert att0.yaw == pytest.approx(0.0, abs=1e-6)
    rate = {"roll": [0.5, 0, 0], "pitch": [0, 0.5, 0], "yaw": [0, 0, 0.5]}[axis]  # FRD
    rate_flu = [rate[0], -rate[1], -rate[2]]
    for _ in range(15):  # 0.3 s
        c.rates(rate_flu, HOVER_N * 1.02)
    att = c.latest["ATTITUDE"]
    angle = {"roll": att.roll, "pitch": att.pitch, "yaw": att.yaw}[axis]
    speed = {"roll": att.rollspeed, "pitch": att.pitchspeed, "yaw": att.yawspeed}[axis]
    assert speed == pytest.approx(0.5, abs=0.05)
    assert 0.05 < angle < 0.2
    lp0 = c.latest["LOCAL_POSITION_NED"]
    for _ in range(25):
        c.rates([0, 0, 0], HOVER_N * 1.05)
    lp = c.latest["LOCAL_POSITION_NED"]
    if axis == "roll":  # right wing down, facing north: drifts east (+y NED)
        assert lp.vy > 0.1 and lp.y > lp0.y
    if axis == "pitch":  # nose up: drifts backwards, south (−x NED)
        assert lp.vx < -0.1 and lp.x < lp0.x


def test_rates_mode_more_thrust_climbs():
    c = airborne()
    z0 = c.z_ned
    for _ in range(25):
        c.rates([0, 0, 0], HOVER_N * 1.3)
    assert c.z_ned < z0 - 0.1 and c.latest["LOCAL_POSITION_NED"].vz < -0.5


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_torque_mode_positive_frd_torque_gives_positive_frd_rate(axis):
    c = airborne()
    tau_frd = np.zeros(3)
    tau_frd[axis] = 0.02
    tau_flu = [tau_frd[0], -tau_frd[1], -tau_frd[2]]
    for _ in range(5):
        c.torques(tau_flu, HOVER_N)
    att = c.latest["ATTITUDE"]
    rates = np.array([att.rollspeed, att.pitchspeed, att.yawspeed])
    assert rates[axis] > 0.05
    assert np.all(np.abs(np.delete(rates, axis)) < 0.2 * rates[axis])


def test_torque_mode_more_thrust_climbs():
    c = airborne()
    z0 = c.z_ned
    for _ in range(25):
        c.torques([0, 0, 0], HOVER_N * 1.3)
    assert c.z_ned < z0 - 0.1


def test_rotor_mode_directions_follow_the_rotor_layout_of_3():
    w = HOVER_W
    cases = {
        "climb": ([w * 1.1] * 4, lambda att, lp, z0: lp.z < z0 - 0.02 and lp.vz < -0.3),
        "left rotor up -> roll right": ([w, w * 1.02, w, w * 0.98], lambda att, lp, z0: att.rollspeed > 0.1),
        "rear rotor up -> nose down": ([w * 0.98, w, w * 1.02, w], lambda att, lp, z0: att.pitchspeed < -0.1),
        "CW rotors 2,4 up -> yaw left": ([w * 0.98, w * 1.02, w * 0.98, w * 1.02],
                                         lambda att, lp, z0: att.yawspeed < -0.05),
    }
    for name, (omega, check) in cases.items():
        c = airborne()
        z0 = c.z_ned
        for _ in range(10):
            c.rotors(omega)
        assert check(c.latest["ATTITUDE"], c.latest["LOCAL_POSITION_NED"], z0), name
        np.testing.assert_allclose(c.latest["ACTUATOR_OUTPUT_STATUS"].actuator[:4], omega, rtol=1e-5)


# ---- bad setpoints -------------------------------------------------------------------------------
def test_out_of_range_setpoints_are_clamped_and_counted():
    c = airborne()
    before = c.vehicle.stats()["setpoints_clamped"]
    c.rotors([HOVER_W * 2.0] * 4)  # 2 × hover ≈ 451 rad/s > Ω_max = 400
    assert c.vehicle.stats()["setpoints_clamped"] == before + 1
    assert max(c.latest["ACTUATOR_OUTPUT_STATUS"].actuator[:4]) <= 400.0 + 1e-3
    c.rates([50.0, 0, 0], HOVER_N)
    assert c.vehicle.autopilot.setpoint.body_rates_flu_rad_s[0] == 6.0
    assert c.vehicle.stats()["setpoints_clamped"] == before + 2


def test_non_finite_setpoints_are_rejected_counted_and_the_last_valid_one_held():
    c = airborne()
    c.rates([0, 0, 0], HOVER_N)
    held = c.vehicle.autopilot.setpoint
    c.rates([math.nan, 0, 0], HOVER_N)
    c.torques([0, math.inf, 0], HOVER_N)
    assert c.vehicle.stats()["setpoints_rejected"] == 2
    assert c.vehicle.autopilot.setpoint is held
    assert np.all(np.isfinite(c.vehicle.physics.x))


def test_only_non_finite_setpoints_are_not_a_stream():
    c = client()
    c.arm()
    for _ in range(10):
        c.rates([math.nan, 0, 0], HOVER_N)
    assert c.set_mode(PX4_MAIN_OFFBOARD) == REJECTED


def test_attitude_target_that_uses_the_attitude_is_rejected():
    c = client()
    msg = mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5)
    c.send(msg)
    assert c.vehicle.stats()["setpoints_rejected"] == 1


def test_takeoff_climbs_to_the_requested_altitude_then_holds():
    c = client()
    assert c.command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 488.0 + 1.5) == REJECTED  # disarmed
    assert c.arm() == ACCEPTED
    assert c.command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 488.0 + 1.5) == ACCEPTED
    assert c.latest["EXTENDED_SYS_STATE"].landed_state in (mavlink2.MAV_LANDED_STATE_ON_GROUND,
                                                           mavlink2.MAV_LANDED_STATE_TAKEOFF)
    c.advance(4.0)
    assert c.is_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
    assert -c.z_ned == pytest.approx(1.5, abs=0.15)


def test_random_messages_never_crash_the_vehicle_or_corrupt_its_state():
    """Fuzz: setpoints and commands with arbitrary (also non-finite) field values."""
    rng = np.random.default_rng(11)
    c = airborne()
    specials = [math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, 1.0, -1.0]

    def value() -> float:
        return float(rng.choice(specials)) if rng.random() < 0.4 else float(rng.normal(0, 100))

    commands = [400, 176, 21, 22, 511, 510, 512, 520, 31000]
    for _ in range(150):
        kind = rng.integers(4)
        if kind == 0:
            c.send(mavlink2.MAVLink_set_attitude_target_message(
                0, 1, 1, int(rng.integers(256)), [value() for _ in range(4)], value(), value(), value(),
                value()))
        elif kind == 1:
            c.send(mavlink2.MAVLink_set_actuator_control_target_message(
                0, int(rng.integers(3)), 1, 1, [value() for _ in range(8)]))
        elif kind == 2:
            c.send(mavlink2.MAVLink_hil_actuator_controls_message(0, [value() for _ in range(16)], 0, 0))
        else:
            cmd = int(rng.choice(commands))
            c.send(c.codec.command_long(1, 1, cmd, [value() for _ in range(7)]))
    assert np.all(np.isfinite(c.vehicle.physics.x))
    assert np.all(np.isfinite(c.vehicle.physics.omega_rad_s))
    assert c.vehicle.stats()["setpoints_rejected"] > 0


# ---- the held-output fast path (rotor mode: physics in chunks) against step-by-step --------------
def _twin_vehicles(lockstep: bool) -> list[Client]:
    from nmpc_offboard.faults import MotorFault
    from sitl_stub.config import SensorConfig

    cfg = StubConfig(
        physics=PhysicsConfig(scenario="noisy", initial_position_enu_m=(0.0, 0.0, 3.0),
                              motor_time_constant_s=0.02, gust_sigma_m_s=0.5,
                              motor_faults=(MotorFault(1.23, 3, 0.7),)),
        sensors=SensorConfig(position_noise_m=0.01, attitude_noise_rad=0.002, latency_s=0.004),
        lockstep_period_s=PERIOD * 5 if lockstep else None, seed=3)
    fast, ref = Client(Vehicle(cfg)), Client(Vehicle(cfg))
    ref.vehicle.physics.fast = False  # step by step: autopilot, telemetry and NumPy physics
    return [fast, ref]


def _same_traffic(a: list, b: list) -> None:
    assert [m.name for m in a] == [m.name for m in b]
    for ma, mb in zip(a, b, strict=True):
        da, db = ma.msg.to_dict(), mb.msg.to_dict()
        for key, va in da.items():
            vb = db[key]
            if isinstance(va, float):
                assert va == pytest.approx(vb, rel=1e-6, abs=1e-6, nan_ok=True), (ma.name, key)
            elif isinstance(va, list) and va and isinstance(va[0], float):
                np.testing.assert_allclose(va, vb, rtol=1e-6, atol=1e-6, err_msg=f"{ma.name}.{key}")
            else:
                assert va == vb, (ma.name, key)


@pytest.mark.parametrize("lockstep", [True, False])
def test_rotor_mode_chunks_give_the_same_flight_and_telemetry_as_step_by_step(lockstep):
    from sitl_stub import physics

    twins = _twin_vehicles(lockstep)
    rng = np.random.default_rng(5)
    chunks_before = physics.CHUNK_CALLS[0]
    for c in twins:
        assert c.arm(force=True) == ACCEPTED
        for _ in range(5):
            c.rotors([HOVER_W] * 4)
            if not lockstep:
                c.advance(PERIOD)
        assert c.set_mode(PX4_MAIN_OFFBOARD) == ACCEPTED
    for _ in range(25):
        omega = HOVER_W * (1.0 + 0.03 * rng.uniform(-1, 1, 4))
        for c in twins:
            c.rotors(omega)
            if not lockstep:
                c.advance(0.0731)
    if not lockstep:  # the stream stops: the offboard-loss failsafe fires at the same instant
        for c in twins:
            c.advance(1.5)
        assert all(c.is_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER) for c in twins)
    fast, ref = twins
    assert physics.CHUNK_CALLS[0] - chunks_before >= 50  # the fast twin flew in chunks
    _same_traffic(fast.received, ref.received)
    np.testing.assert_allclose(fast.vehicle.physics.x, ref.vehicle.physics.x, rtol=1e-9, atol=1e-9)
    assert fast.vehicle.t_us == ref.vehicle.t_us
    assert fast.vehicle.physics.params == ref.vehicle.physics.params  # the fault struck in both
    assert fast.vehicle.physics.params != P
