"""MAVLink codec: round trips, robust parsing, setpoint scales and signing in the safe order."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.errors import ConfigFileError
from nmpc_offboard.frames import rotation_from_quaternion_wxyz, state_to_ned
from nmpc_offboard.mavlink.codec import MAGIC_V2, MavlinkCodec, odometry_to_ned
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import px4_custom_mode, px4_mode_parts
from nmpc_offboard.mavlink.setpoints import (
    RatesThrust,
    RotorSpeeds,
    SetpointScales,
    TorquesThrust,
    parse_setpoint,
    rates_setpoint_msg,
    rotors_setpoint_msg,
    torques_setpoint_msg,
)
from nmpc_offboard.mavlink.signing import frame_signature, load_signing_key, parse_signing_key, signing_ticks
from nmpc_offboard.model import DX, DY, PSI, X
from nmpc_offboard.params import VehicleParams

KEY = bytes(range(32))
PARAMS = VehicleParams()
SCALES = SetpointScales.from_params(PARAMS)


def heartbeat() -> object:
    return mavlink2.MAVLink_heartbeat_message(2, 12, 1, px4_custom_mode(6), 4, 3)


def test_round_trip_keeps_fields_ids_and_exact_bytes():
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    frame = tx.encode(heartbeat())
    [m] = rx.decode(frame)
    assert (m.name, m.sysid, m.compid, m.msg_id) == ("HEARTBEAT", 1, 1, 0)
    assert m.msg.custom_mode == px4_custom_mode(6) and m.frame == frame and not m.signed
    assert rx.stats.frames_ok == 1 and tx.stats.frames_sent == 1


def test_sequence_numbers_increase_and_several_frames_per_datagram_decode():
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    frames = [tx.encode(heartbeat()) for _ in range(3)]
    msgs = rx.decode(b"".join(frames))
    assert [m.msg.get_seq() for m in msgs] == [0, 1, 2]


def test_garbage_bad_crc_and_truncation_are_counted_and_good_frames_survive():
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    good = tx.encode(heartbeat())
    bad = bytearray(tx.encode(heartbeat()))
    bad[-1] ^= 0xFF  # CRC broken
    data = b"\x00\x11garbage" + bytes(bad) + good + good[:5]
    msgs = rx.decode(data)
    assert len(msgs) == 1 and msgs[0].frame == good
    assert rx.stats.bad_crc >= 1 and rx.stats.garbage_bytes >= 9 and rx.stats.truncated >= 1


def test_a_fake_frame_start_inside_garbage_does_not_swallow_the_next_frame():
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    good = tx.encode(heartbeat())
    data = bytes([MAGIC_V2, 40, 0]) + b"\x01" * 4 + good
    assert [m.frame for m in rx.decode(data)] == [good]


def test_unknown_incompat_flags_are_dropped():
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    frame = bytearray(tx.encode(heartbeat()))
    frame[2] = 0x02
    assert rx.decode(bytes(frame)) == [] and rx.stats.bad_crc == 1


def test_random_bytes_never_raise():
    rng = np.random.default_rng(3)
    rx = MavlinkCodec(255, 190, signing_key=KEY)
    for _ in range(300):
        rx.decode(rng.integers(0, 256, size=int(rng.integers(0, 300)), dtype=np.uint8).tobytes())
    assert rx.stats.frames_ok == 0


def test_unknown_message_id_is_counted():
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    frame = bytearray(tx.encode(heartbeat()))
    frame[7] = 0xEE  # msgid low byte -> an id the dialect does not know (CRC no longer checked)
    frame[8] = 0xEE
    rx.decode(bytes(frame))
    assert rx.stats.unknown_ids == 1 and rx.stats.frames_ok == 0


def test_an_unknown_id_header_does_not_swallow_the_frames_behind_it():
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    good = [tx.encode(heartbeat()) for _ in range(2)]
    # A v2 header claiming 4 payload bytes of unknown id 0xEEEE: its CRC cannot be checked,
    # so its length must not be trusted (it would cover the start of the first real frame).
    fake = bytes([MAGIC_V2, 4, 0, 0, 0, 1, 1, 0xEE, 0xEE, 0x00])
    assert [m.frame for m in rx.decode(fake + b"".join(good))] == good
    assert rx.stats.unknown_ids == 1
    assert [m.frame for m in rx.feed(fake + good[0])] == [good[0]]


def test_stream_feed_reassembles_split_frames():
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(255, 190)
    data = tx.encode(heartbeat()) + tx.encode(heartbeat())
    got = []
    for k in range(0, len(data), 5):
        got += rx.feed(data[k:k + 5])
    assert len(got) == 2


def test_px4_custom_mode_layout():
    assert px4_custom_mode(4, 6) == (4 << 16) | (6 << 24)
    assert px4_mode_parts(px4_custom_mode(4, 3)) == (4, 3)


# ---- setpoints ---------------------------------------------------------------------------------
def test_rates_setpoint_round_trip_and_frd_signs():
    tx, rx = MavlinkCodec(255, 190), MavlinkCodec(1, 1)
    sp = RatesThrust(body_rates_flu_rad_s=np.array([0.3, 0.2, -0.1]), thrust_n=0.5 * SCALES.thrust_max_n)
    [m] = rx.decode(tx.encode(rates_setpoint_msg(sp, SCALES, 1, 1, 1234)))
    assert m.msg.type_mask == 128
    assert m.msg.body_roll_rate == pytest.approx(0.3) and m.msg.body_pitch_rate == pytest.approx(-0.2)
    assert m.msg.body_yaw_rate == pytest.approx(0.1) and m.msg.thrust == pytest.approx(0.5)
    back = parse_setpoint(m.msg, SCALES)
    assert isinstance(back, RatesThrust)
    np.testing.assert_allclose(back.body_rates_flu_rad_s, sp.body_rates_flu_rad_s, rtol=1e-6)
    assert back.thrust_n == pytest.approx(sp.thrust_n, rel=1e-6)


def test_attitude_target_with_attitude_used_is_not_a_rates_setpoint():
    msg = mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1, 0, 0, 0], 0, 0, 0, 0.5)
    assert parse_setpoint(msg, SCALES) is None


def test_torques_setpoint_scales_and_signs():
    u14 = np.array([PARAMS.hover_thrust_n, 0.5, -0.2, 0.01])
    sp = TorquesThrust.from_virtual_inputs(u14, PARAMS)
    msg = torques_setpoint_msg(sp, SCALES)
    c = msg.controls
    w2 = 400.0**2
    ell_b_w2 = PARAMS.arm_length_m * PARAMS.thrust_coeff_n_s2 * w2
    assert c[0] == pytest.approx(PARAMS.arm_length_m * 0.5 / ell_b_w2, rel=1e-6)
    assert c[1] == pytest.approx(+0.2 / (PARAMS.thrust_coeff_n_s2 * w2), rel=1e-5)  # FLU -> FRD flips y
    assert c[2] == pytest.approx(-0.01 / (2 * PARAMS.drag_coeff_nm_s2 * w2), rel=1e-5)
    assert c[3] == pytest.approx(PARAMS.hover_thrust_n / (4 * PARAMS.thrust_coeff_n_s2 * w2), rel=1e-6)
    back = parse_setpoint(MavlinkCodec(1, 1).decode(MavlinkCodec(2, 2).encode(msg))[0].msg, SCALES)
    np.testing.assert_allclose(back.virtual_inputs(PARAMS), u14, rtol=1e-5)


def test_rotor_setpoint_round_trip():
    sp = RotorSpeeds(omega_rad_s=np.array([100.0, 200.0, 300.0, 400.0]))
    msg = rotors_setpoint_msg(sp, SCALES)
    assert list(msg.controls[:4]) == pytest.approx([0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(parse_setpoint(msg, SCALES).omega_rad_s, sp.omega_rad_s)


def test_odometry_body_velocity_rotates_back_to_ned():
    x = np.zeros(12)
    x[PSI], x[DX], x[DY], x[X] = math.pi / 2, 1.0, 0.0, 2.0  # facing north (ENU yaw 90°), moving east
    t = state_to_ned(x)
    R_body = rotation_from_quaternion_wxyz(t.q_wxyz)
    v_frd = R_body.T @ t.velocity_ned_m_s
    msg = mavlink2.MAVLink_odometry_message(0, 1, 12, *t.position_ned_m, list(t.q_wxyz), *v_frd,
                                            *t.body_rates_frd_rad_s, [math.nan] * 21, [math.nan] * 21,
                                            0, 0, 100)
    back = odometry_to_ned(msg)
    np.testing.assert_allclose(back.velocity_ned_m_s, [0.0, 1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(v_frd, [0.0, 1.0, 0.0], atol=1e-9)  # east is to the right


# ---- signing -----------------------------------------------------------------------------------
def test_signed_round_trip_and_unsigned_rejected():
    tx, rx = MavlinkCodec(255, 190, signing_key=KEY), MavlinkCodec(1, 1, signing_key=KEY)
    [m] = rx.decode(tx.encode(heartbeat()))
    assert m.signed
    assert rx.decode(MavlinkCodec(255, 190).encode(heartbeat())) == []
    assert rx.stats.rejected_unsigned == 1


def test_wrong_key_and_replay_rejected():
    rx = MavlinkCodec(1, 1, signing_key=KEY)
    wrong = MavlinkCodec(255, 190, signing_key=bytes(32))
    assert rx.decode(wrong.encode(heartbeat())) == []
    assert rx.stats.rejected_bad_signature == 1
    tx = MavlinkCodec(255, 190, signing_key=KEY)
    frame = tx.encode(heartbeat())
    assert len(rx.decode(frame)) == 1
    assert rx.decode(frame) == [] and rx.stats.rejected_replay == 1


def test_forged_far_future_timestamp_does_not_lock_out_genuine_sender():
    rx = MavlinkCodec(1, 1, signing_key=KEY)
    tx = MavlinkCodec(255, 190, signing_key=KEY)
    assert len(rx.decode(tx.encode(heartbeat()))) == 1
    genuine = bytearray(tx.encode(heartbeat()))
    far = signing_ticks(4.0e9)  # year 2096
    forged = genuine[:-13] + frame_signature(bytes(32), bytes(genuine[:-13]), genuine[-13], far)
    assert rx.decode(bytes(forged)) == []
    assert len(rx.decode(bytes(genuine))) == 1  # pymavlink's own order would reject this one
    assert len(rx.decode(tx.encode(heartbeat()))) == 1


def test_pymavlink_own_check_has_the_lockout_we_avoid():
    """Documents why the codec checks signatures itself (DESIGN.md §6)."""
    mav = mavlink2.MAVLink(None)
    mav.signing.secret_key = KEY
    tx = MavlinkCodec(255, 190, signing_key=KEY)
    genuine = bytearray(tx.encode(heartbeat()))
    far = signing_ticks(4.0e9)
    forged = genuine[:-13] + frame_signature(bytes(32), bytes(genuine[:-13]), genuine[-13], far)
    with pytest.raises(mavlink2.MAVError):
        mav.decode(bytearray(forged))
    with pytest.raises(mavlink2.MAVError):
        mav.decode(bytearray(genuine))


def test_outgoing_signature_verifies_with_the_reference_formula():
    tx = MavlinkCodec(255, 190, signing_key=KEY, link_id=7)
    frame = tx.encode(heartbeat())
    assert frame[2] & 1 and frame[-13] == 7
    ticks = int.from_bytes(frame[-12:-6], "little")
    assert frame[-13:] == frame_signature(KEY, frame[:-13], 7, ticks)


def test_signing_key_file_hex_and_raw(tmp_path):
    (tmp_path / "k.hex").write_text(KEY.hex() + "\n")
    (tmp_path / "k.bin").write_bytes(KEY)
    (tmp_path / "bad").write_text("1234")
    assert load_signing_key(tmp_path / "k.hex") == KEY == load_signing_key(tmp_path / "k.bin")
    with pytest.raises(ConfigFileError):
        load_signing_key(tmp_path / "bad")
    with pytest.raises(ConfigFileError):
        load_signing_key(tmp_path / "missing")
    with pytest.raises(ConfigFileError):
        parse_signing_key(b"zz" * 32)
