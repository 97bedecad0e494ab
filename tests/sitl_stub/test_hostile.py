"""Hostile datagrams against the codec and the stub's vehicle (in-process, injected time).

What is proved: no exception escapes either; every datagram that yields no message moves a
rejection counter of the codec; no hostile setpoint or command is ever accepted by the vehicle
(each is counted as rejected, refused or ignored); a vehicle hovering in OFFBOARD on a genuine
setpoint stream interleaved with hostile traffic keeps its altitude; non-finite setpoints are
never obeyed and do not keep an OFFBOARD stream alive.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import PX4_MAIN_OFFBOARD
from nmpc_offboard.mavlink.setpoints import RatesThrust
from nmpc_offboard.params import VehicleParams
from sitl_stub.autopilot import Mode
from sitl_stub.config import AutopilotConfig, PhysicsConfig, StubConfig
from sitl_stub.hostile import KINDS_CONTROLLER, KINDS_VEHICLE, Hostile, HostileTraffic
from sitl_stub.vehicle import Vehicle
from tests.support.sitl_helpers import Client

P = VehicleParams()
PERIOD_S = 0.02
REJECTION_KEYS = ("garbage_bytes", "bad_crc", "truncated", "unknown_ids", "rejected_unsigned",
                  "rejected_bad_signature", "rejected_replay")
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def rejections(codec: MavlinkCodec) -> int:
    s = codec.stats.as_dict()
    return sum(s[k] for k in REJECTION_KEYS)


def check_codec_accounting(codec: MavlinkCodec, items: list[Hostile]) -> None:
    """Per datagram: messages out, or a rejection counted; undecodable ones yield nothing."""
    for h in items:
        before = rejections(codec)
        msgs = codec.decode(h.data)
        if not h.decodable:
            assert msgs == [], h
        if h.data and not msgs:
            assert rejections(codec) > before, h


# ---- the generator ---------------------------------------------------------------------------------
def test_generator_is_seeded_and_covers_every_kind():
    for role, kinds in (("vehicle", KINDS_VEHICLE), ("controller", KINDS_CONTROLLER)):
        a = HostileTraffic(11, role).take(600)
        assert a == HostileTraffic(11, role).take(600)
        assert a != HostileTraffic(12, role).take(600)
        assert {h.kind for h in a} == set(kinds)


# ---- the codec ---------------------------------------------------------------------------------------
def test_codec_counts_every_rejected_datagram_of_a_seeded_run():
    for role in ("vehicle", "controller"):
        codec = MavlinkCodec(1, 1)
        check_codec_accounting(codec, HostileTraffic(2024, role).take(2500))
        assert codec.stats.bad_crc > 100 and codec.stats.truncated > 100 and codec.stats.unknown_ids > 100


@FAST
@given(st.binary(max_size=400))
def test_codec_survives_arbitrary_bytes_and_counts_them(data):
    codec = MavlinkCodec(1, 1)
    before = rejections(codec)
    msgs = codec.decode(data)
    if data and not msgs:
        assert rejections(codec) > before
    codec.feed(data)  # the stream path too


@FAST
@given(st.integers(0, 2**32 - 1), st.lists(st.tuples(st.integers(0, 400), st.integers(0, 7)), max_size=4),
       st.integers(0, 400))
def test_codec_rejects_any_corruption_of_a_valid_frame(seed, flips, cut):
    frame = bytearray(HostileTraffic(seed, "vehicle")._valid_frame())
    original = bytes(frame)
    for pos, bit in flips:
        frame[pos % len(frame)] ^= 1 << bit
    frame = frame[:max(1, min(cut, len(frame)))] if cut < len(frame) else frame
    codec = MavlinkCodec(1, 1)
    before = rejections(codec)
    msgs = codec.decode(bytes(frame))
    if bytes(frame) != original:
        # A corrupted frame never decodes to a different message than the one sent...
        assert all(m.frame == original for m in msgs) or msgs == []
        assert msgs or rejections(codec) > before


def test_a_valid_frame_behind_garbage_is_still_found():
    good = MavlinkCodec(255, 190).encode(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
    rng = np.random.default_rng(0)
    for _ in range(200):
        junk = bytes(b for b in rng.bytes(int(rng.integers(0, 80))) if b not in (0xFD, 0xFE))
        broken = bytearray(good)
        broken[-1] ^= 0xFF
        codec = MavlinkCodec(1, 1)
        msgs = codec.decode(junk + bytes(broken) + junk + good)
        assert [m.name for m in msgs] == ["HEARTBEAT"]
        assert codec.stats.garbage_bytes >= 2 * len(junk)


# ---- the vehicle -------------------------------------------------------------------------------------
def hovering_client(z_m: float = 3.0, **autopilot: object) -> Client:
    cfg = StubConfig(physics=PhysicsConfig(initial_position_enu_m=(0.0, 0.0, z_m)),
                     autopilot=AutopilotConfig(**autopilot))
    c = Client(Vehicle(cfg))
    assert c.arm(force=True) == mavlink2.MAV_RESULT_ACCEPTED
    for _ in range(5):
        genuine_setpoint(c, z_m)
    assert c.set_mode(PX4_MAIN_OFFBOARD) == mavlink2.MAV_RESULT_ACCEPTED
    return c


def genuine_setpoint(c: Client, z_target_m: float) -> None:
    """A client-side altitude loop on telemetry: rates 0, thrust from the height error."""
    lp = c.latest["LOCAL_POSITION_NED"]
    c.rates([0.0, 0.0, 0.0], P.hover_thrust_n * (1.0 + 0.6 * (z_target_m + lp.z) + 0.6 * lp.vz))
    c.advance(PERIOD_S)


def test_hostile_traffic_alone_changes_nothing_on_a_vehicle_on_the_ground():
    v = Vehicle(StubConfig())
    v.start()
    for h in HostileTraffic(7, "vehicle").take(3000):
        v.receive(h.data)
        v.advance_by(0.001)
    s = v.stats()
    assert s["setpoints_accepted"] == 0 and s["setpoints_rejected"] > 200
    assert s["commands"] > 200 and s["commands_refused"] == s["commands"]
    assert s["ignored_other_target"] > 100
    assert not v.autopilot.armed and v.mode is Mode.HOLD and v.physics.on_ground


def test_vehicle_keeps_hovering_in_offboard_through_interleaved_hostile_traffic():
    c = hovering_client(3.0)
    v = c.vehicle
    gen = HostileTraffic(99, "vehicle")
    before = Counter(v.stats())
    heights, genuine = [], 0
    for _ in range(round(5.0 / PERIOD_S)):
        genuine_setpoint(c, 3.0)
        genuine += 1
        for h in gen.take(4):
            c.take(v.receive(h.data))
        heights.append(-c.z_ned)
    s = Counter(v.stats())
    assert v.mode is Mode.OFFBOARD and v.autopilot.armed and not v.autopilot.failsafe
    assert max(abs(z - 3.0) for z in heights) < 0.05
    assert s["setpoints_accepted"] - before["setpoints_accepted"] == genuine  # no hostile one
    assert s["setpoints_rejected"] - before["setpoints_rejected"] > 50
    assert s["commands_refused"] - before["commands_refused"] == s["commands"] - before["commands"]
    assert np.all(np.isfinite(v.physics.x))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=300), min_size=1, max_size=20), st.integers(0, 2**32 - 1))
def test_vehicle_survives_any_bytes_between_genuine_setpoints(blobs, seed):
    c = hovering_client(2.0)
    gen = HostileTraffic(seed, "vehicle")
    for blob in blobs:
        c.vehicle.receive(blob)
        c.vehicle.receive(gen.next().data)
        genuine_setpoint(c, 2.0)
    assert c.vehicle.mode is Mode.OFFBOARD and abs(-c.z_ned - 2.0) < 0.05


def test_non_finite_setpoints_are_never_obeyed_and_do_not_keep_offboard_alive():
    c = hovering_client(3.0, offboard_timeout_s=0.5)
    v = c.vehicle
    held = v.autopilot.setpoint
    accepted = v.stats()["setpoints_accepted"]
    bad_values = [math.nan, math.inf, -math.inf]
    t_fail = None
    for i in range(round(1.0 / PERIOD_S)):
        b = bad_values[i % 3]
        c.rates([b, 0.0, 0.0], P.hover_thrust_n)
        c.rates([0.0, 0.0, 0.0], b)
        c.torques([0.0, b, 0.0], P.hover_thrust_n)
        c.rotors([P.hover_omega_rad_s, b, P.hover_omega_rad_s, P.hover_omega_rad_s])
        assert v.autopilot.setpoint is held  # the last genuine one, untouched
        assert np.all(np.isfinite(v.physics.omega_rad_s))
        c.advance(PERIOD_S)
        if t_fail is None and v.autopilot.failsafe:
            t_fail = v.t_s
    assert v.stats()["setpoints_accepted"] == accepted
    assert v.stats()["setpoints_rejected"] >= 4 * round(1.0 / PERIOD_S)
    assert t_fail is not None and v.mode in (Mode.HOLD, Mode.LAND)  # the stream was dead
    assert np.all(np.isfinite(v.physics.x))


def test_huge_finite_setpoints_are_clamped_and_counted():
    c = hovering_client(3.0)
    v = c.vehicle
    clamped = v.stats()["setpoints_clamped"]
    c.rates([1e30, -1e30, 1e30], 1e30)
    sp = v.autopilot.setpoint
    assert isinstance(sp, RatesThrust)
    assert sp.thrust_n <= v.scales.thrust_max_n + 1e-9
    assert np.all(np.abs(sp.body_rates_flu_rad_s) <= v.config.autopilot.max_body_rate_rad_s + 1e-9)
    assert v.stats()["setpoints_clamped"] == clamped + 1
