"""Parameter reading over MAVLink: PARAM_REQUEST_READ frames, PARAM_VALUE decoding (bytewise and
C-cast integers, NUL-padded names) and the tick-driven reader with timeout and retries."""

from __future__ import annotations

import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator import mavcrc

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.mavlink.parameters import (
    ParamEncoding,
    ParamReader,
    ReadStatus,
    decode_param_value,
    encoding_for,
    param_request_read,
)

BYTEWISE, C_CAST = ParamEncoding.BYTEWISE, ParamEncoding.C_CAST


def vehicle_frame(name: bytes, value_bytes: bytes, param_type: int, sysid: int = 1,
                  v1: bool = False) -> bytes:
    """A PARAM_VALUE frame as an autopilot sends it, with exactly these 16 name bytes (padded
    with NULs) and these 4 value bytes (pymavlink's own packing goes through a float, which can
    change a signalling-NaN pattern, so the bytes are patched in and the CRC recomputed)."""
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if v1:
        mav.WIRE_PROTOCOL_VERSION = "1.0"
    msg = mavlink2.MAVLink_param_value_message(b"X", 0.0, param_type, 1200, 42)
    frame = bytearray(msg.pack(mav, force_mavlink1=v1))
    header = 6 if v1 else 10
    payload = bytearray(frame[header:header + frame[1]])
    payload += b"\x00" * (25 - len(payload))  # undo MAVLink 2 truncation
    payload[0:4] = value_bytes
    payload[8:24] = name.ljust(16, b"\x00")[:16]
    if not v1:
        while payload and payload[-1] == 0:
            payload.pop()
    frame = frame[:header] + payload + b"\x00\x00"
    frame[1] = len(payload)
    crc = mavcrc.x25crc(bytes(frame[1:-2]))
    crc.accumulate(bytes([mavlink2.MAVLink_param_value_message.crc_extra]))
    frame[-2:] = struct.pack("<H", crc.crc)
    return bytes(frame)


def parse(frame: bytes):
    msgs = mavlink2.MAVLink(None).parse_buffer(frame)
    assert msgs and len(msgs) == 1, "the frame must be valid MAVLink (CRC included)"
    return msgs[0]


def test_request_read_frame_carries_the_name_and_index_minus_one():
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    frame = param_request_read("MPC_THR_HOVER", 1, 1).pack(mav)
    msg = parse(frame)
    assert msg.get_type() == "PARAM_REQUEST_READ"
    assert (msg.target_system, msg.target_component, msg.param_index) == (1, 1, -1)
    assert msg.param_id == "MPC_THR_HOVER"
    sixteen = parse(param_request_read("ABCDEFGHIJKLMNOP", 1, 1).pack(mav))  # no NUL left
    assert sixteen.param_id == "ABCDEFGHIJKLMNOP"


@pytest.mark.parametrize("name", ["", "ABCDEFGHIJKLMNOPQ", "MPC THR", "SCHUB_ÜBER", 5])
def test_bad_names_are_refused(name):
    with pytest.raises(ParamsError, match="param_id"):
        param_request_read(name, 1, 1)


def test_float_parameter():
    msg = parse(vehicle_frame(b"MPC_THR_HOVER", struct.pack("<f", 0.5),
                              mavlink2.MAV_PARAM_TYPE_REAL32))
    value = decode_param_value(msg, BYTEWISE)
    assert (value.name, value.value, value.index, value.count) == ("MPC_THR_HOVER", 0.5, 42, 1200)
    assert decode_param_value(msg, C_CAST).value == 0.5  # floats are the same either way


@pytest.mark.parametrize("number", [5, 0, -1, 10040, -5_000_000, 2_139_095_041, 2**31 - 1])
def test_bytewise_int32_including_nan_bit_patterns(number):
    """-5e6 and 2139095041 are signalling-NaN patterns as floats: read from the frame's bytes."""
    msg = parse(vehicle_frame(b"SYS_AUTOSTART", struct.pack("<i", number),
                              mavlink2.MAV_PARAM_TYPE_INT32))
    value = decode_param_value(msg, BYTEWISE).value
    assert value == number and isinstance(value, int)


@pytest.mark.parametrize(("param_type", "raw", "expected"), [
    (mavlink2.MAV_PARAM_TYPE_UINT8, b"\xc8\x00\x00\x00", 200),
    (mavlink2.MAV_PARAM_TYPE_INT8, b"\xfe\x00\x00\x00", -2),
    (mavlink2.MAV_PARAM_TYPE_UINT16, b"\x34\x12\x00\x00", 0x1234),
    (mavlink2.MAV_PARAM_TYPE_INT16, b"\x00\x80\x00\x00", -32768),
    (mavlink2.MAV_PARAM_TYPE_UINT32, b"\xff\xff\xff\xff", 2**32 - 1),
])
def test_bytewise_small_integers_use_the_low_bytes(param_type, raw, expected):
    msg = parse(vehicle_frame(b"P", raw, param_type))
    assert decode_param_value(msg, BYTEWISE).value == expected


def test_c_cast_integer_is_the_float_value():
    msg = parse(vehicle_frame(b"FRAME_CLASS", struct.pack("<f", 1.0), mavlink2.MAV_PARAM_TYPE_INT8))
    assert decode_param_value(msg, C_CAST).value == 1
    msg = parse(vehicle_frame(b"SYSID_THISMAV", struct.pack("<f", 255.0),
                              mavlink2.MAV_PARAM_TYPE_INT32))
    assert decode_param_value(msg, C_CAST).value == 255
    assert decode_param_value(msg, BYTEWISE).value == struct.unpack("<i", struct.pack("<f", 255.0))[0]


def test_names_of_16_characters_and_garbage_after_the_nul():
    msg = parse(vehicle_frame(b"ABCDEFGHIJKLMNOP", struct.pack("<f", 1.0),
                              mavlink2.MAV_PARAM_TYPE_REAL32))
    assert decode_param_value(msg, BYTEWISE).name == "ABCDEFGHIJKLMNOP"
    msg = parse(vehicle_frame(b"THR_MDL_FAC\x00zz", struct.pack("<f", 0.0),
                              mavlink2.MAV_PARAM_TYPE_REAL32))
    assert decode_param_value(msg, BYTEWISE).name == "THR_MDL_FAC"


def test_mavlink1_frames_decode_the_same():
    msg = parse(vehicle_frame(b"CA_ROTOR_COUNT", struct.pack("<i", 4), mavlink2.MAV_PARAM_TYPE_INT32,
                              v1=True))
    assert decode_param_value(msg, BYTEWISE).value == 4


def test_encoding_from_capabilities_or_autopilot():
    assert encoding_for(mavlink2.MAV_AUTOPILOT_PX4) is BYTEWISE
    assert encoding_for(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA) is C_CAST
    cap = mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert encoding_for(mavlink2.MAV_AUTOPILOT_PX4, cap) is C_CAST
    assert encoding_for(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                        mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE) is BYTEWISE


def answer(name: bytes, value: float, sysid: int = 1):
    return parse(vehicle_frame(name, struct.pack("<f", value), mavlink2.MAV_PARAM_TYPE_REAL32, sysid))


def test_reader_asks_waits_and_reads_the_answer():
    r = ParamReader("MPC_THR_HOVER", timeout_s=0.5, requests=3)
    first = r.poll(10.0)
    assert first is not None and first.param_id == "MPC_THR_HOVER"
    assert r.poll(10.2) is None  # within the timeout: no second request
    assert not r.feed(answer(b"THR_MDL_FAC", 0.0), 10.3)  # another parameter
    assert not r.feed(answer(b"MPC_THR_HOVER", 0.7, sysid=2), 10.3)  # another vehicle
    assert r.result.status is ReadStatus.PENDING
    assert r.feed(answer(b"MPC_THR_HOVER", 0.5), 10.35)
    assert r.done and r.result.status is ReadStatus.OK
    assert r.result.value == 0.5 and r.result.requests == 1
    assert r.result.waited_s == pytest.approx(0.35)
    assert r.poll(20.0) is None  # done: nothing more to send


def test_reader_retries_then_says_no_answer():
    r = ParamReader("MPC_THR_HOVER", timeout_s=0.5, requests=3)
    sent = [t for t in (0.0, 0.1, 0.49, 0.5, 0.9, 1.0, 1.2, 1.49) if r.poll(t) is not None]
    assert sent == [0.0, 0.5, 1.0]
    assert r.result.status is ReadStatus.PENDING
    assert r.poll(1.5) is None
    assert r.done and r.result.status is ReadStatus.NO_ANSWER and r.result.value is None
    assert r.result.requests == 3 and r.result.waited_s == pytest.approx(1.5)
    assert not r.feed(answer(b"MPC_THR_HOVER", 0.5), 1.6)  # too late: the verdict stands


def test_reader_reports_a_value_it_cannot_decode():
    r = ParamReader("BIG", timeout_s=0.5)
    r.poll(0.0)
    msg = parse(vehicle_frame(b"BIG", b"\x01\x00\x00\x00", mavlink2.MAV_PARAM_TYPE_INT64))
    assert r.feed(msg, 0.1)
    assert r.result.status is ReadStatus.BAD_VALUE and r.result.value is None


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"timeout_s": 0.0}, "timeout_s"), ({"timeout_s": float("inf")}, "timeout_s"),
    ({"requests": 0}, "requests"), ({"requests": 1.5}, "requests"),
])
def test_reader_settings_are_checked(kwargs, field):
    with pytest.raises(ParamsError, match=field):
        ParamReader("MPC_THR_HOVER", **kwargs)
