"""Security of the stub's MAVLink endpoint: signing, replay, forged timestamps, other ids, files.

Proved here: with a key on both sides, every unsigned, wrongly signed (other key, tampered
payload) and replayed setpoint and command is rejected and counted, and the vehicle does not
act on any of them; a forged far-future signing timestamp does not lock out the genuine sender
(while pymavlink's own check, for contrast, is locked out by it); commands for other system or
component ids are ignored; strings from the wire (STATUSTEXT, PARAM ids) never become file
names: the only file a logging stub writes is its own log, in its log directory. One test does
the signing part over real UDP against the ``python -m sitl_stub`` process.
"""

from __future__ import annotations

import contextlib
import os
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.setpoints import (
    RatesThrust,
    RotorSpeeds,
    SetpointScales,
    TorquesThrust,
    rates_setpoint_msg,
    rotors_setpoint_msg,
    torques_setpoint_msg,
)
from nmpc_offboard.mavlink.transport import UdpLink
from nmpc_offboard.params import VehicleParams
from sitl_stub.autopilot import Mode
from sitl_stub.config import StubConfig
from sitl_stub.hostile import PATHS, HostileTraffic
from sitl_stub.recording import open_recorder
from sitl_stub.vehicle import Vehicle
from tests.support.clock import FakeClock
from tests.support.processes import free_udp_port, stub
from tests.support.sitl_helpers import GCS_COMPID, GCS_SYSID, UdpClient

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
P = VehicleParams()
SCALES = SetpointScales.from_params(P)
UNIX_NOW_S = 1.75e9  # injected clock of both codecs (deterministic signing timestamps)


def attack_messages() -> list:
    """Commands and setpoints that would change the vehicle's state if obeyed."""
    arm = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                1, 21196, 0, 0, 0, 0, 0)
    mode = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, 4, 6,
                                                 0, 0, 0, 0)
    land = mavlink2.MAVLink_command_int_message(1, 1, 0, mavlink2.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0,
                                                0, 0, 0)
    set_mode = mavlink2.MAVLink_set_mode_message(1, 1, 4 << 16 | 6 << 24)
    rates = rates_setpoint_msg(RatesThrust(np.array([1.0, 0, 0]), 5.0), SCALES)
    torques = torques_setpoint_msg(TorquesThrust(np.array([0.1, 0, 0]), 5.0), SCALES)
    rotors = rotors_setpoint_msg(RotorSpeeds(np.full(4, 300.0)), SCALES)
    return [arm, mode, land, set_mode, rates, torques, rotors]


def signed_vehicle() -> Vehicle:
    v = Vehicle(StubConfig(signing_key=KEY), codec_clock_s=FakeClock(UNIX_NOW_S, tick_s=1e-3))
    v.start()
    return v


def untouched(v: Vehicle) -> bool:
    s = v.stats()
    return (not v.autopilot.armed and v.mode is Mode.HOLD and v.autopilot.setpoint is None
            and s["setpoints_accepted"] == 0 and s["setpoints_rejected"] == 0
            and s.get("commands", 0) == 0)


def retimed(frame: bytes, ticks: int) -> bytes:
    """The frame with its signature timestamp replaced (the MAC unchanged, so it no longer matches)."""
    return frame[:-12] + int(ticks).to_bytes(6, "little") + frame[-6:]


def tampered(frame: bytes) -> bytes:
    """A signed frame with one payload byte changed and a CRC that matches again."""
    b = bytearray(frame)
    b[10] ^= 0x01
    crc = mavlink2.x25crc(bytes(b[1:10 + b[1]]))
    msg_id = b[7] | b[8] << 8 | b[9] << 16
    crc.accumulate(bytes([mavlink2.mavlink_map[msg_id].crc_extra]))
    b[10 + b[1]:12 + b[1]] = crc.crc.to_bytes(2, "little")
    return bytes(b)


# ---- in-process ------------------------------------------------------------------------------------
@pytest.mark.parametrize("attacker", ["unsigned", "other_key", "tampered", "forged_future"])
def test_every_unauthenticated_setpoint_and_command_is_rejected_and_counted(attacker):
    v = signed_vehicle()
    key = {"unsigned": None, "other_key": OTHER_KEY}.get(attacker, KEY)
    codec = MavlinkCodec(GCS_SYSID, GCS_COMPID, signing_key=key, clock_s=FakeClock(UNIX_NOW_S, tick_s=1e-3))
    n = 0
    for _ in range(20):
        for msg in attack_messages():
            frame = codec.encode(msg)
            if attacker == "tampered":
                frame = tampered(frame)
            elif attacker == "forged_future":
                frame = retimed(frame, 2**48 - 1)
            assert v.receive(frame) == []  # no ack, no step, nothing
            n += 1
    s = v.stats()
    counter = "rejected_unsigned" if attacker == "unsigned" else "rejected_bad_signature"
    assert s[counter] == n and s["frames_ok"] == 0
    assert untouched(v)


def test_replayed_genuine_frames_are_rejected_and_counted():
    v = signed_vehicle()
    codec = MavlinkCodec(GCS_SYSID, GCS_COMPID, signing_key=KEY, clock_s=FakeClock(UNIX_NOW_S, tick_s=1e-3))
    frames = [codec.encode(m) for m in attack_messages()]
    for f in frames:
        v.receive(f)  # genuine: obeyed once
    accepted = v.stats()["setpoints_accepted"]
    assert v.autopilot.armed and accepted == 3
    state = (v.autopilot.armed, v.mode, v.autopilot.setpoint)
    for _ in range(10):
        for f in frames:
            assert v.receive(f) == []
    s = v.stats()
    assert s["rejected_replay"] == 10 * len(frames)
    assert s["setpoints_accepted"] == accepted and s["commands"] == 4
    assert (v.autopilot.armed, v.mode, v.autopilot.setpoint) == state


def test_a_forged_far_future_timestamp_does_not_lock_out_the_genuine_sender():
    v = signed_vehicle()
    clock = FakeClock(UNIX_NOW_S, tick_s=1e-3)
    gcs = MavlinkCodec(GCS_SYSID, GCS_COMPID, signing_key=KEY, clock_s=clock)
    naive = mavlink2.MAVLink(None)  # pymavlink's own check, for contrast
    naive.signing.secret_key = KEY
    naive.signing.timestamp = gcs.mav.signing.timestamp
    forged = retimed(gcs.encode(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)), 2**48 - 1)
    v.receive(forged)
    with contextlib.suppress(mavlink2.MAVError):
        naive.decode(bytearray(forged))
    arm = gcs.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
    frame = gcs.encode(arm)
    replies = MavlinkCodec(GCS_SYSID, GCS_COMPID, signing_key=KEY, clock_s=clock).decode(
        b"".join(v.receive(frame)))
    acks = [m.msg for m in replies if m.name == "COMMAND_ACK"]
    assert acks and acks[0].result == mavlink2.MAV_RESULT_ACCEPTED and v.autopilot.armed
    assert v.stats()["rejected_bad_signature"] == 1
    with pytest.raises(mavlink2.MAVError, match="signature"):
        naive.decode(bytearray(frame))
    assert naive.signing.badsig_count == 2  # pymavlink itself now refuses the genuine frame


def test_commands_and_setpoints_for_other_ids_are_ignored_and_broadcast_is_not():
    v = Vehicle(StubConfig())
    v.start()
    gcs = MavlinkCodec(GCS_SYSID, GCS_COMPID)
    for target in [(2, 1), (255, 1), (1, 2), (1, 250)]:
        for cmd in (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_CMD_NAV_LAND):
            assert v.receive(gcs.encode(gcs.command_long(*target, cmd, (1, 21196)))) == []
        sp = rates_setpoint_msg(RatesThrust(np.zeros(3), 5.0), SCALES, *target)
        assert v.receive(gcs.encode(sp)) == []
    assert v.receive(gcs.encode(mavlink2.MAVLink_set_mode_message(7, 129, 6 << 16))) == []
    s = v.stats()
    assert s["ignored_other_target"] == 13 and untouched(v)
    v.receive(gcs.encode(gcs.command_long(0, 0, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1,))))
    assert v.autopilot.armed  # target 0 is broadcast


def _tree(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


def test_strings_from_the_wire_never_become_file_names(tmp_path, monkeypatch):
    work = tmp_path / "cwd"
    log_dir = tmp_path / "logs"
    work.mkdir()
    monkeypatch.chdir(work)
    outside = [Path("/tmp/pwned"), Path("/tmp/x"), Path.home() / ".ssh" / "id"]
    existed = {p: p.exists() for p in outside}
    recorder = open_recorder(log_dir, {"test": "security"}, {})
    v = Vehicle(StubConfig(), recorder=recorder)
    gcs = MavlinkCodec(GCS_SYSID, GCS_COMPID)
    try:
        v.start()
        for text in PATHS:
            raw = text.encode("utf-8", "replace")
            for msg in (mavlink2.MAVLink_statustext_message(2, raw[:50], 0, 0),
                        mavlink2.MAVLink_param_set_message(1, 1, raw[:16], 1.0, 9),
                        mavlink2.MAVLink_param_request_read_message(1, 1, raw[:16], -1),
                        mavlink2.MAVLink_named_value_float_message(0, raw[:10], 1.0),
                        mavlink2.MAVLink_debug_vect_message(raw[:10], 0, 1, 2, 3)):
                v.receive(gcs.encode(msg))
        for h in HostileTraffic(5, "vehicle", kinds=("strings", "random_bytes", "unknown_id")).take(500):
            v.receive(h.data)
        v.advance_by(0.2)
    finally:
        recorder.close()
    files = [p for p in _tree(tmp_path) if p.is_file()]
    assert len(files) == 1 and files[0].parent == log_dir and files[0].suffix == ".mcap"
    assert not any(p.is_file() for p in _tree(work))
    assert {p: p.exists() for p in outside} == existed
    from flight_logs.reader import open_log

    with open_log(files[0]) as log:
        topics = log.topics()
    allowed = ("/mavlink/rx", "/mavlink/tx", "/sim/", "/log")
    assert topics and all(t.startswith(allowed) for t in topics)
    for t in topics:  # message names come from the dialect, never from a payload
        assert not any(c in t.split("/")[-1] for c in ".\\$`~ \x00")
    assert Counter(v.stats())["rx_STATUSTEXT"] >= len(PATHS)


# ---- over UDP, against the stub process ----------------------------------------------------------


@pytest.mark.sitl
def test_signed_stub_process_rejects_unsigned_wrong_replayed_and_forged_traffic_over_udp(tmp_path):
    keyfile = tmp_path / "key"
    keyfile.write_text(KEY.hex())
    port = free_udp_port()
    with UdpLink.listen(("127.0.0.1", port)) as link, \
            stub("--udp", f"127.0.0.1:{port}", "--lockstep", "--signing-key", str(keyfile)) as proc:
        genuine = UdpClient(link, signing_key=KEY)
        genuine.wait_for("HEARTBEAT", 20.0)
        arm = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                    1, 0, 0, 0, 0, 0, 0)
        captured = genuine.codec.encode(mavlink2.MAVLink_command_long_message(
            1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            0, 0, 0, 0, 0, 0))
        link.send(captured)
        genuine.wait_for("AUTOPILOT_VERSION", 5.0)
        attacks = [MavlinkCodec(GCS_SYSID, GCS_COMPID).encode(arm),
                   MavlinkCodec(GCS_SYSID, GCS_COMPID, signing_key=OTHER_KEY).encode(arm),
                   tampered(genuine.codec.encode(arm)),
                   retimed(genuine.codec.encode(arm), 2**48 - 1),
                   captured]  # a replay
        for frame in attacks * 5:
            link.send(frame)
        with pytest.raises(TimeoutError):
            genuine.wait_for("COMMAND_ACK", 0.7)
        assert not genuine.latest["HEARTBEAT"].base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        genuine.send(arm)  # the genuine sender is not locked out by the forged timestamp
        assert genuine.wait_for("COMMAND_ACK", 5.0).result == mavlink2.MAV_RESULT_ACCEPTED
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    stats = err.strip().splitlines()[-1]
    assert '"rejected_unsigned": 5' in stats
    assert '"rejected_bad_signature": 15' in stats
    assert '"rejected_replay": 5' in stats
    assert os.listdir(tmp_path) == ["key"]
