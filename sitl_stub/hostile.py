"""Hostile MAVLink datagrams for fuzzing either end of the link (tests and ``bench/fuzz.py``).

:class:`HostileTraffic` yields :class:`Hostile` datagrams, seeded and reproducible: random
bytes; valid frames truncated, bit-flipped, spliced into garbage or given a bad header; valid
frames carrying NaN, infinity or huge values; frames for other system/component ids; unknown
message ids; timestamps jumping backwards and far forwards; floods (many frames in one
datagram). Two audiences:

* ``role="vehicle"``: what a vehicle (the stub) could receive — setpoints, commands, SET_MODE,
  TIMESYNC, parameters, STATUSTEXT with path separators — sent from a ground-station id;
* ``role="controller"``: what an offboard controller could receive — telemetry, acks,
  heartbeats — partly impersonating the vehicle's system id (``vehicle_sysid``).

None of them is a *plausible* command: every decodable frame is non-finite, implausible,
addressed elsewhere, unknown or of a kind the receiver must not act on, so a receiver fed this
traffic interleaved with its normal traffic must keep doing its job. (A well-formed in-range
setpoint from an unauthenticated sender is indistinguishable from a genuine one; that is what
signing is for, see ``tests/sitl_stub/test_security.py``.)

Each datagram says what a receiver should make of it (:attr:`Hostile.decodable`): False when no
frame in it may decode (the codec must count it as garbage, bad CRC, truncated or unknown).
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import px4_custom_mode

KINDS_VEHICLE = ("random_bytes", "truncated", "bit_flip", "bad_header", "spliced", "non_finite",
                 "huge", "wrong_target", "unknown_id", "time_backwards", "time_forwards", "flood",
                 "strings")
KINDS_CONTROLLER = ("random_bytes", "truncated", "bit_flip", "bad_header", "spliced", "non_finite",
                    "huge", "wrong_target", "unknown_id", "time_backwards", "time_forwards", "flood",
                    "strings")
NAN, INF = math.nan, math.inf
HUGE_F32 = 3.0e38
PATHS = ("../../../../tmp/pwned", "/etc/passwd", "..\\..\\boot.ini", "a/b/../../c", "~/.ssh/id",
         "$(touch /tmp/x)", "`id`", "name\x00.mcap", "CON", "../" * 8)
GCS_SYSID, GCS_COMPID = 255, 190
UNKNOWN_MSG_IDS = (0xFFFFFF, 0x7A120, 54321, 9999)  # ids the common dialect does not define


@dataclass(frozen=True)
class Hostile:
    """One hostile datagram: its kind, its bytes, and whether any frame in it may decode."""

    kind: str
    data: bytes
    decodable: bool


class HostileTraffic:
    """A seeded stream of hostile datagrams for one receiver.

    Parameters
    ----------
    seed : of the generator (same seed → same datagrams).
    role : ``"vehicle"`` (feeds a vehicle) or ``"controller"`` (feeds an offboard controller).
    vehicle_sysid, vehicle_compid : the vehicle's ids (targets, or the impersonated source).
    kinds : restrict to these kinds (default: all of the role).
    clock_ms : the receiver's current time in ms, to stamp frames that are not about time
        (default: 20 ms more per datagram). Impersonated telemetry stamped ahead of the
        vehicle's clock would be a timestamp attack of its own, i.e. the ``time_*`` kinds.
    """

    def __init__(self, seed: int = 0, role: str = "vehicle", vehicle_sysid: int = 1,
                 vehicle_compid: int = 1, kinds: tuple[str, ...] | None = None,
                 clock_ms: Callable[[], int] | None = None):
        if role not in ("vehicle", "controller"):
            raise ValueError(f"role must be 'vehicle' or 'controller', got {role!r}")
        allowed = KINDS_VEHICLE if role == "vehicle" else KINDS_CONTROLLER
        self.kinds = tuple(kinds or allowed)
        bad = [k for k in self.kinds if k not in allowed]
        if bad:
            raise ValueError(f"unknown hostile kinds {bad}; allowed: {', '.join(allowed)}")
        self.role = role
        self.rng = np.random.default_rng(seed)
        self.sysid, self.compid = vehicle_sysid, vehicle_compid
        self._encoders: dict[tuple[int, int], Any] = {}
        self._clock_ms = clock_ms
        self._t_ms = 0

    def __iter__(self) -> Iterator[Hostile]:
        while True:
            yield self.next()

    def take(self, n: int) -> list[Hostile]:
        return [self.next() for _ in range(n)]

    def next(self) -> Hostile:
        kind = self.kinds[int(self.rng.integers(len(self.kinds)))]
        self._t_ms = int(self._clock_ms()) if self._clock_ms is not None else self._t_ms + 20
        return getattr(self, "_" + kind)()

    # ---- frame building --------------------------------------------------------------------------
    def _encode(self, msg: Any, src: tuple[int, int] | None = None) -> bytes:
        src = src or self._source()
        mav = self._encoders.get(src)
        if mav is None:
            mav = self._encoders[src] = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
        data = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        return data

    def _source(self) -> tuple[int, int]:
        """A ground station (vehicle role) or, mostly, the impersonated vehicle (controller role)."""
        if self.role == "vehicle":
            return GCS_SYSID, GCS_COMPID
        return (self.sysid, self.compid) if self.rng.random() < 0.8 else (self._other_sysid(), 1)

    def _other_sysid(self) -> int:
        s = int(self.rng.integers(2, 255))
        return s if s != self.sysid else s + 1

    def _pick(self, options: tuple[Callable[[], Any], ...]) -> Any:
        return options[int(self.rng.integers(len(options)))]()

    def _unhandled_command(self) -> int:
        """A command id no PX4-like vehicle acts on without checking (not arm, mode, land...)."""
        c = int(self.rng.integers(0, 65536))
        return c + 1000 if c < 600 else c

    def _bad_float(self) -> float:
        return float(self.rng.choice([NAN, INF, -INF]))

    def _valid_frame(self) -> bytes:
        """A well-formed frame of the role's ordinary traffic (as a base for mutations)."""
        return self._encode(self._ordinary())

    def _ordinary(self) -> Any:
        t = self._t_ms & 0xFFFFFFFF
        if self.role == "vehicle":
            return self._pick((
                lambda: mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3),
                lambda: mavlink2.MAVLink_set_attitude_target_message(
                    t, self.sysid, self.compid, 128, [1, 0, 0, 0], 0.1, -0.1, 0.2, 0.5),
                lambda: mavlink2.MAVLink_hil_actuator_controls_message(t * 1000, [0.6] * 4 + [0] * 12,
                                                                       128, 0),
                lambda: mavlink2.MAVLink_command_long_message(self.sysid, self.compid, 512, 0,
                                                              148, 0, 0, 0, 0, 0, 0),
            ))
        return self._pick((
            lambda: mavlink2.MAVLink_heartbeat_message(2, 12, 129, px4_custom_mode(6), 4, 3),
            lambda: mavlink2.MAVLink_attitude_quaternion_message(t, 1, 0, 0, 0, 0, 0, 0),
            lambda: mavlink2.MAVLink_local_position_ned_message(t, 0, 0, -1, 0, 0, 0),
            lambda: mavlink2.MAVLink_system_time_message(0, t),
        ))

    # ---- kinds: undecodable --------------------------------------------------------------------------
    def _random_bytes(self) -> Hostile:
        n = int(self.rng.integers(0, 300))
        data = bytearray(self.rng.bytes(n))
        if n and self.rng.random() < 0.5:  # look like a frame start to exercise the header path
            data[0] = int(self.rng.choice([0xFD, 0xFE]))
        # Random bytes can, very rarely, hold a frame that passes its CRC: say it may decode.
        return Hostile("random_bytes", bytes(data), True)

    def _truncated(self) -> Hostile:
        frame = self._valid_frame()
        return Hostile("truncated", frame[:int(self.rng.integers(1, len(frame)))], False)

    def _bit_flip(self) -> Hostile:
        frame = bytearray(self._valid_frame())
        flips = int(self.rng.integers(1, 4))
        # Flips in the payload/CRC (bytes 10..): a 16-bit CRC catches every 1-3 bit error there.
        for pos in self.rng.choice(np.arange(10, len(frame)), size=min(flips, len(frame) - 10),
                                   replace=False):
            frame[int(pos)] ^= 1 << int(self.rng.integers(8))
        return Hostile("bit_flip", bytes(frame), False)

    def _bad_header(self) -> Hostile:
        frame = bytearray(self._valid_frame())
        choice = int(self.rng.integers(3))
        if choice == 0:
            frame[2] |= 0xFE  # incompatibility flags nobody knows
        elif choice == 1:
            frame[1] = (frame[1] + int(self.rng.integers(1, 200))) % 256  # length lies
        else:
            frame[0] = 0xFE  # a v2 frame announced as v1
        return Hostile("bad_header", bytes(frame), False)

    def _spliced(self) -> Hostile:
        """Garbage around a frame whose CRC was broken: nothing in it may decode."""
        frame = bytearray(self._valid_frame())
        frame[-1] ^= 0x5A
        head = bytes(b for b in self.rng.bytes(int(self.rng.integers(0, 40))) if b not in (0xFD, 0xFE))
        tail = bytes(b for b in self.rng.bytes(int(self.rng.integers(0, 40))) if b not in (0xFD, 0xFE))
        return Hostile("spliced", head + bytes(frame) + tail, False)

    def _unknown_id(self) -> Hostile:
        msg_id = int(self.rng.choice(UNKNOWN_MSG_IDS))
        payload = self.rng.bytes(int(self.rng.integers(1, 60)))
        src = self._source()
        header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, src[0], src[1],
                             msg_id & 0xFFFF, msg_id >> 16)
        return Hostile("unknown_id", header + payload + self.rng.bytes(2), False)

    # ---- kinds: decodable, but to be rejected or ignored ----------------------------------------------
    def _non_finite(self) -> Hostile:
        b = self._bad_float
        t = self._t_ms & 0xFFFFFFFF
        if self.role == "vehicle":
            msg = self._pick((
                lambda: mavlink2.MAVLink_set_attitude_target_message(
                    t, self.sysid, self.compid, 128, [1, 0, 0, 0], b(), 0.0, 0.0, 0.5),
                lambda: mavlink2.MAVLink_set_attitude_target_message(
                    t, self.sysid, self.compid, 128, [NAN] * 4, 0.0, 0.0, 0.0, b()),
                lambda: mavlink2.MAVLink_set_actuator_control_target_message(
                    t * 1000, 0, self.sysid, self.compid, [0, 0, b(), 0.5, 0, 0, 0, 0]),
                lambda: mavlink2.MAVLink_hil_actuator_controls_message(
                    t * 1000, [0.6, b(), 0.6, 0.6] + [0] * 12, 128, 0),
                lambda: mavlink2.MAVLink_command_long_message(
                    self.sysid, self.compid, 400, 0, b(), b(), 0, 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_command_long_message(
                    self.sysid, self.compid, 176, 0, 1, b(), b(), 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_command_long_message(
                    self.sysid, self.compid, 511, 0, b(), b(), 0, 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_command_int_message(
                    self.sysid, self.compid, 1, 400, 0, 0, b(), b(), 0, 0, 0, 0, b()),
            ))
        else:
            msg = self._pick((
                lambda: mavlink2.MAVLink_attitude_quaternion_message(t, b(), 0, 0, 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_attitude_quaternion_message(t, 1, 0, 0, 0, b(), b(), b()),
                lambda: mavlink2.MAVLink_local_position_ned_message(t, b(), 0, -1, 0, 0, 0),
                lambda: mavlink2.MAVLink_local_position_ned_message(t, 0, 0, -1, 0, 0, b()),
                lambda: mavlink2.MAVLink_attitude_quaternion_message(t, 0, 0, 0, 0, 0, 0, 0),
            ))
        return Hostile("non_finite", self._encode(msg), True)

    def _huge(self) -> Hostile:
        h = HUGE_F32 * float(self.rng.choice([-1.0, 1.0]))
        t = self._t_ms & 0xFFFFFFFF
        if self.role == "vehicle":
            msg = self._pick((
                lambda: mavlink2.MAVLink_command_long_message(self.sysid, self.compid, 400, 0, h, h,
                                                              h, h, h, h, h),
                lambda: mavlink2.MAVLink_command_long_message(self.sysid, self.compid, 176, 0, h, h,
                                                              h, 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_command_long_message(self.sysid, self.compid, 511, 0, h, h,
                                                              0, 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_command_long_message(self.sysid, self.compid, 512, 0, h, 0,
                                                              0, 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_command_long_message(self.sysid, self.compid,
                                                              self._unhandled_command(), 255,
                                                              h, h, h, h, h, h, h),
                lambda: mavlink2.MAVLink_command_int_message(self.sysid, self.compid, 255, 176, 0, 0,
                                                             1, h, h, h, 2**31 - 1, -2**31, h),
                lambda: mavlink2.MAVLink_set_mode_message(self.sysid, 255, 0xFFFFFFFF),
                lambda: mavlink2.MAVLink_timesync_message(-2**63, 2**63 - 1),
            ))
        else:
            msg = self._pick((
                lambda: mavlink2.MAVLink_local_position_ned_message(t, h, h, h, h, h, h),
                lambda: mavlink2.MAVLink_attitude_quaternion_message(t, 1, 0, 0, 0, h, h, h),
                lambda: mavlink2.MAVLink_local_position_ned_message(t, 0, 0, -1, h, 0, 0),
            ))
        return Hostile("huge", self._encode(msg), True)

    def _wrong_target(self) -> Hostile:
        other, comp = self._other_sysid(), int(self.rng.integers(2, 256))
        t = self._t_ms & 0xFFFFFFFF
        if self.role == "vehicle":
            tgt = self._pick((lambda: (other, self.compid), lambda: (self.sysid, comp)))
            msg = self._pick((
                lambda: mavlink2.MAVLink_command_long_message(*tgt, 400, 0, 0, 21196, 0, 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_command_long_message(*tgt, 21, 0, 0, 0, 0, 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_command_long_message(*tgt, 176, 0, 1, 4, 6, 0, 0, 0, 0),
                lambda: mavlink2.MAVLink_set_attitude_target_message(t, *tgt, 128, [1, 0, 0, 0],
                                                                     5.0, 5.0, 5.0, 1.0),
                lambda: mavlink2.MAVLink_set_actuator_control_target_message(
                    t * 1000, 0, *tgt, [1, 1, 1, 1, 0, 0, 0, 0]),
                lambda: mavlink2.MAVLink_set_mode_message(other, 1, px4_custom_mode(4, 6)),
            ))
            return Hostile("wrong_target", self._encode(msg), True)
        # A second "vehicle": any message from another system id must be ignored.
        msg = self._pick((
            lambda: mavlink2.MAVLink_heartbeat_message(2, 12, 1, px4_custom_mode(4, 6), 4, 3),
            lambda: mavlink2.MAVLink_command_ack_message(176, 0, 0, 0, GCS_SYSID, 191),
            lambda: mavlink2.MAVLink_local_position_ned_message(t, 50, 50, -50, 9, 9, 9),
            lambda: mavlink2.MAVLink_attitude_quaternion_message(t, 0.7, 0.7, 0, 0, 3, 3, 3),
            lambda: mavlink2.MAVLink_system_time_message(0, 0xFFFFFFFF),
        ))
        return Hostile("wrong_target", self._encode(msg, (other, 1)), True)

    def _time_backwards(self) -> Hostile:
        return self._timed("time_backwards", 0)

    def _time_forwards(self) -> Hostile:
        return self._timed("time_forwards", 0xFFFFFFFF - int(self.rng.integers(0, 1000)))

    def _timed(self, kind: str, t_ms: int) -> Hostile:
        """Frames whose timestamp jumps; content inert (vehicle) or from the vehicle (controller)."""
        if self.role == "vehicle":
            msg = self._pick((
                lambda: mavlink2.MAVLink_timesync_message(0, int(t_ms) * 1_000_000),
                lambda: mavlink2.MAVLink_system_time_message(int(t_ms) * 1000, t_ms),
                lambda: mavlink2.MAVLink_set_attitude_target_message(
                    t_ms, self.sysid, self.compid, 128, [1, 0, 0, 0], NAN, 0, 0, 0.5),
                lambda: mavlink2.MAVLink_hil_actuator_controls_message(
                    int(t_ms) * 1000 if t_ms else 0, [INF] * 16, 128, 0),
            ))
            return Hostile(kind, self._encode(msg), True)
        msg = self._pick((
            lambda: mavlink2.MAVLink_attitude_quaternion_message(t_ms, 1, 0, 0, 0, 0, 0, 0),
            lambda: mavlink2.MAVLink_local_position_ned_message(t_ms, 0, 0, -1, 0, 0, 0),
            lambda: mavlink2.MAVLink_system_time_message(0, t_ms),
        ))
        return Hostile(kind, self._encode(msg, (self.sysid, self.compid)), True)

    def _flood(self) -> Hostile:
        """Many frames in one datagram: inert ones, broken ones and garbage, back to back."""
        parts = []
        for _ in range(int(self.rng.integers(5, 40))):
            pick = int(self.rng.integers(4))
            if pick == 0:
                parts.append(self._encode(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
                                          (self._other_sysid(), 1)))
            elif pick == 1:
                parts.append(self._bit_flip().data)
            elif pick == 2:
                parts.append(bytes(self.rng.integers(0, 0xFC, int(self.rng.integers(1, 20)), dtype=np.uint8)))
            else:
                parts.append(self._non_finite().data)
        return Hostile("flood", b"".join(parts), True)

    def _strings(self) -> Hostile:
        """Text fields with path separators and shell syntax (must never become file names)."""
        text = str(self.rng.choice(PATHS)).encode("utf-8", "replace")
        msg = self._pick((
            lambda: mavlink2.MAVLink_statustext_message(2, text[:50], 0, 0),
            lambda: mavlink2.MAVLink_param_set_message(self.sysid, self.compid, text[:16], 1.0, 9),
            lambda: mavlink2.MAVLink_param_request_read_message(self.sysid, self.compid, text[:16], -1),
            lambda: mavlink2.MAVLink_named_value_float_message(0, text[:10], NAN),
            lambda: mavlink2.MAVLink_log_request_data_message(self.sysid, self.compid, 0xFFFF, 0, 0xFFFFFFFF),
        ))
        return Hostile("strings", self._encode(msg), True)
