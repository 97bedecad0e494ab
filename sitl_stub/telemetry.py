"""Telemetry: which message is due when, and how each is built from the true vehicle state.

Streams run on the sim clock on a grid (a 50 Hz stream is sampled at t = 0, 20, 40 ms, ...), so
lockstep runs are reproducible. Sensor messages (ATTITUDE, ATTITUDE_QUATERNION,
LOCAL_POSITION_NED, ODOMETRY, HIGHRES_IMU) carry the configured noise — one noisy sample per
instant, shared by all messages of that instant — and are released ``latency_s`` after their
sample time (their timestamps stay the sample time). Everything goes out in NED/FRD through
:mod:`nmpc_offboard.frames`.

Wire conventions worth knowing on the receiving side:

* ODOMETRY: frame_id LOCAL_NED, child_frame_id BODY_FRD; per the MAVLink spec its velocity is in
  the child frame (body FRD); ``nmpc_offboard.mavlink.codec.odometry_to_ned`` rotates it back.
* HIGHRES_IMU: specific force in FRD (≈ [0, 0, −9.81] at rest), gyro = body rates FRD.
* ACTUATOR_OUTPUT_STATUS: ``actuator[0..3]`` are the rotor speeds Ω1..Ω4 in rad/s (not PWM).
"""

from __future__ import annotations

import functools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from nmpc_offboard.frames import (
    NedTelemetry,
    euler_zyx_from_rotation,
    flu_to_frd,
    rotation_from_quaternion_wxyz,
    rotation_ned_frd_to_enu_flu,
    state_to_ned,
)
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import px4_custom_mode
from nmpc_offboard.model import PHI, PSI, THETA, Z
from sitl_stub.autopilot import Mode
from sitl_stub.config import SensorConfig

US_PER_S = 1_000_000
SENSOR_MESSAGES = ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY", "HIGHRES_IMU")
ONE_HZ = ("HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "SYSTEM_TIME")
FAST = (*SENSOR_MESSAGES, "ACTUATOR_OUTPUT_STATUS")
FIVE_HZ = ("GLOBAL_POSITION_INT", "GPS_RAW_INT")  # for ground stations that want a map position
STREAMED = (*ONE_HZ, *FAST, *FIVE_HZ)
MESSAGE_IDS = {name: getattr(mavlink2, f"MAVLINK_MSG_ID_{name}") for name in
               (*STREAMED, "AUTOPILOT_VERSION", "HOME_POSITION")}
NAMES_BY_ID = {v: k for k, v in MESSAGE_IDS.items()}

HOME_LAT_E7, HOME_LON_E7, HOME_ALT_MM = 473977420, 85455940, 488_000  # PX4 SITL's default home
EARTH_RADIUS_M = 6_371_000.0
MAG_NED_GAUSS = np.array([0.21, 0.01, 0.42])
_SENSORS = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 0xFF  # 1.14.0 release


@dataclass(frozen=True)
class Snapshot:
    """What telemetry needs of the vehicle at one instant."""

    t_us: int
    x: np.ndarray  # true state (5a)
    omega_rad_s: np.ndarray
    accel_enu_m_s2: np.ndarray | None  # None: ask ``accel_fn`` (see :meth:`acceleration_enu_m_s2`)
    armed: bool
    mode: Mode
    failsafe: bool
    landed: bool
    errors_comm: int = 0
    gravity_m_s2: float = 9.81
    # The true acceleration at t_us, computed on first use: only the IMU stream needs it (stopped
    # in the lockstep demo), and it costs a model evaluation per telemetry instant. Called at the
    # snapshot's instant (telemetry builds its messages there).
    accel_fn: Callable[[], np.ndarray] | None = None

    def acceleration_enu_m_s2(self) -> np.ndarray:
        """The true linear acceleration at ``t_us`` (ENU, m/s²)."""
        if self.accel_enu_m_s2 is None:
            if self.accel_fn is None:
                raise ValueError("a Snapshot needs accel_enu_m_s2 or accel_fn")
            object.__setattr__(self, "accel_enu_m_s2", np.asarray(self.accel_fn(), dtype=float))
        return self.accel_enu_m_s2


@dataclass(frozen=True)
class _Sample:
    """One instant's measurement (noise applied) in the wire's frames; the attitude's other
    forms are made on first use (a lockstep client stops the messages that need them)."""

    t_us: int
    ned: NedTelemetry

    @functools.cached_property
    def R_ned_frd(self) -> np.ndarray:
        return rotation_from_quaternion_wxyz(self.ned.q_wxyz)

    @functools.cached_property
    def euler_ned_rad(self) -> tuple[float, float, float]:
        return euler_zyx_from_rotation(self.R_ned_frd)

    @functools.cached_property
    def R_enu_flu(self) -> np.ndarray:
        """The measured attitude in the paper's frames, for the IMU's specific force."""
        return rotation_ned_frd_to_enu_flu(self.R_ned_frd)


class StreamSchedule:
    """Per-message intervals on the sim clock; ``due(t)`` says what to send at time t."""

    def __init__(self, rate_hz: float):
        fast_us = max(1, round(US_PER_S / rate_hz))
        self.default_us = ({name: US_PER_S for name in ONE_HZ} | {name: fast_us for name in FAST}
                           | {name: US_PER_S // 5 for name in FIVE_HZ})
        self.interval_us: dict[str, int | None] = dict(self.default_us)
        self._next_us: dict[str, int] = dict.fromkeys(STREAMED, 0)
        self._first_us: int | None = 0  # min of _next_us over the running streams (None: none)

    def set_interval(self, name: str, interval_us: int, t_us: int) -> None:
        """interval > 0: that period; 0: back to the default; < 0: stop the stream."""
        if interval_us < 0:
            self.interval_us[name] = None
        else:
            value = self.default_us[name] if interval_us == 0 else max(1000, int(interval_us))
            self.interval_us[name] = value
            self._next_us[name] = (t_us // value + 1) * value
        self._first_us = self._earliest()

    def next_due_us(self) -> int | None:
        """The earliest time any running stream falls due (None: every stream stopped)."""
        return self._first_us

    def _earliest(self) -> int | None:
        times = [self._next_us[name] for name, interval in self.interval_us.items()
                 if interval is not None]
        return min(times) if times else None

    def due(self, t_us: int) -> list[str]:
        if self._first_us is None or t_us < self._first_us:
            return []  # the common case between sample instants: nothing to scan
        out = []
        for name, interval in self.interval_us.items():
            if interval is None or self._next_us[name] > t_us:
                continue
            out.append(name)
            self._next_us[name] = (t_us // interval + 1) * interval
        self._first_us = self._earliest()
        return out


class Telemetry:
    """Builds and times the outgoing telemetry of one vehicle."""

    def __init__(self, config: SensorConfig, rng: np.random.Generator, unix_epoch_s: float):
        self.config = config
        self.schedule = StreamSchedule(config.telemetry_rate_hz)
        self._rng = rng
        self._epoch_us = int(unix_epoch_s * US_PER_S)
        self._delayed: deque[tuple[int, Any]] = deque()
        self._sample: _Sample | None = None

    def collect(self, t_us: int, snapshot: Callable[[], Snapshot]) -> list[Any]:
        """Messages to send now: the streams due at ``t_us`` and released delayed ones.

        ``snapshot()`` is called only when something is due (it costs a model evaluation).
        """
        due = self.schedule.due(t_us)
        if not due and not (self._delayed and self._delayed[0][0] <= t_us):
            return []
        out = []
        latency_us = round(self.config.latency_s * US_PER_S)
        snap = snapshot() if due else None
        for name in due:
            assert snap is not None
            msg = self.build(name, snap)
            if latency_us > 0 and name in SENSOR_MESSAGES:
                self._delayed.append((t_us + latency_us, msg))
            else:
                out.append(msg)
        while self._delayed and self._delayed[0][0] <= t_us:
            out.append(self._delayed.popleft()[1])
        return out

    def next_due_us(self) -> int | None:
        """The earliest time :meth:`collect` can return something (a stream or a delayed one)."""
        times = [t for t in (self.schedule.next_due_us(),
                             self._delayed[0][0] if self._delayed else None) if t is not None]
        return min(times) if times else None

    def build(self, name: str, snap: Snapshot) -> Any:
        return getattr(self, "_" + name.lower())(snap)

    # ---- measurement with noise ----------------------------------------------------------------
    def _measure(self, snap: Snapshot) -> _Sample:
        """The noisy measurement of one instant, computed once and shared by its messages."""
        if self._sample is not None and self._sample.t_us == snap.t_us:
            return self._sample
        c, rng = self.config, self._rng
        x = np.array(snap.x, dtype=float)
        if c.attitude_noise_rad > 0.0:
            x[[PHI, THETA, PSI]] += rng.normal(0.0, c.attitude_noise_rad, size=3)
        t = state_to_ned(x)
        t = NedTelemetry(
            position_ned_m=t.position_ned_m + _noise(rng, c.position_noise_m),
            velocity_ned_m_s=t.velocity_ned_m_s + _noise(rng, c.velocity_noise_m_s),
            q_wxyz=t.q_wxyz,
            body_rates_frd_rad_s=t.body_rates_frd_rad_s + _noise(rng, c.rate_noise_rad_s),
        )
        self._sample = _Sample(snap.t_us, t)
        return self._sample

    # ---- builders ------------------------------------------------------------------------------
    def _heartbeat(self, snap: Snapshot) -> Any:
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if snap.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        if snap.mode in (Mode.OFFBOARD, Mode.HOLD, Mode.LAND, Mode.TAKEOFF):
            base |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        if snap.mode in (Mode.HOLD, Mode.LAND, Mode.TAKEOFF):
            base |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
        if snap.failsafe:
            status = mavlink2.MAV_STATE_CRITICAL
        else:
            status = mavlink2.MAV_STATE_ACTIVE if snap.armed else mavlink2.MAV_STATE_STANDBY
        # A generic autopilot with PX4's custom modes: not PX4 itself, whose profile differs
        # (outputs, thrust scale, motor reports; nmpc_offboard.offboard.autopilot).
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC, base,
            px4_custom_mode(*snap.mode.value), status, 3)

    def _attitude(self, snap: Snapshot) -> Any:
        m = self._measure(snap)
        t = m.ned
        roll, pitch, yaw = m.euler_ned_rad
        p, q, r = (float(v) for v in t.body_rates_frd_rad_s)
        return mavlink2.MAVLink_attitude_message(_ms(snap.t_us), roll, pitch, yaw, p, q, r)

    def _attitude_quaternion(self, snap: Snapshot) -> Any:
        t = self._measure(snap).ned
        p, q, r = (float(v) for v in t.body_rates_frd_rad_s)
        return mavlink2.MAVLink_attitude_quaternion_message(
            _ms(snap.t_us), *(float(v) for v in t.q_wxyz), p, q, r, [0.0, 0.0, 0.0, 0.0])

    def _local_position_ned(self, snap: Snapshot) -> Any:
        t = self._measure(snap).ned
        return mavlink2.MAVLink_local_position_ned_message(
            _ms(snap.t_us), *(float(v) for v in t.position_ned_m), *(float(v) for v in t.velocity_ned_m_s))

    def _odometry(self, snap: Snapshot) -> Any:
        m = self._measure(snap)
        t = m.ned
        v_frd = m.R_ned_frd.T @ t.velocity_ned_m_s
        nan21 = [math.nan] * 21
        return mavlink2.MAVLink_odometry_message(
            snap.t_us, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
            *(float(v) for v in t.position_ned_m), [float(v) for v in t.q_wxyz],
            *(float(v) for v in v_frd), *(float(v) for v in t.body_rates_frd_rad_s), nan21, nan21,
            0, mavlink2.MAV_ESTIMATOR_TYPE_NAIVE, 100)

    def _highres_imu(self, snap: Snapshot) -> Any:
        m = self._measure(snap)
        f_enu = snap.acceleration_enu_m_s2() + np.array([0.0, 0.0, snap.gravity_m_s2])  # a − g
        t, f_frd = m.ned, flu_to_frd(m.R_enu_flu.T @ f_enu)  # with the measured attitude
        mag = m.R_ned_frd.T @ MAG_NED_GAUSS
        alt_m = float(snap.x[Z]) + HOME_ALT_MM / 1000.0
        pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588
        return mavlink2.MAVLink_highres_imu_message(
            snap.t_us, *(float(v) for v in f_frd), *(float(v) for v in t.body_rates_frd_rad_s),
            *(float(v) for v in mag), pressure_hpa, 0.0, alt_m, 20.0, 0x1FFF, 0)

    def _sys_status(self, snap: Snapshot) -> Any:
        return mavlink2.MAVLink_sys_status_message(
            _SENSORS, _SENSORS, _SENSORS, 200, 16200, -1, 100, 0, min(snap.errors_comm, 65535),
            0, 0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self, snap: Snapshot) -> Any:
        if snap.landed:
            state = mavlink2.MAV_LANDED_STATE_ON_GROUND
        elif snap.mode is Mode.LAND:
            state = mavlink2.MAV_LANDED_STATE_LANDING
        elif snap.mode is Mode.TAKEOFF:
            state = mavlink2.MAV_LANDED_STATE_TAKEOFF
        else:
            state = mavlink2.MAV_LANDED_STATE_IN_AIR
        return mavlink2.MAVLink_extended_sys_state_message(mavlink2.MAV_VTOL_STATE_UNDEFINED, state)

    def _system_time(self, snap: Snapshot) -> Any:
        return mavlink2.MAVLink_system_time_message(self._epoch_us + snap.t_us, _ms(snap.t_us))

    def _actuator_output_status(self, snap: Snapshot) -> Any:
        act = [float(v) for v in snap.omega_rad_s] + [0.0] * 28
        return mavlink2.MAVLink_actuator_output_status_message(snap.t_us, 0b1111, act)

    def _global_position_int(self, snap: Snapshot) -> Any:
        m = self._measure(snap)
        t = m.ned
        lat, lon, alt_mm = _geodetic(t.position_ned_m)
        v = t.velocity_ned_m_s
        yaw_cdeg = round(math.degrees(m.euler_ned_rad[2]) * 100) % 36000
        return mavlink2.MAVLink_global_position_int_message(
            _ms(snap.t_us), lat, lon, alt_mm, round(-t.position_ned_m[2] * 1000),
            *(round(float(c) * 100) for c in v), yaw_cdeg)

    def _gps_raw_int(self, snap: Snapshot) -> Any:
        t = self._measure(snap).ned
        lat, lon, alt_mm = _geodetic(t.position_ned_m)
        v = t.velocity_ned_m_s
        cog = round(math.degrees(math.atan2(v[1], v[0])) * 100) % 36000
        return mavlink2.MAVLink_gps_raw_int_message(
            snap.t_us, mavlink2.GPS_FIX_TYPE_3D_FIX, lat, lon, alt_mm, 80, 120,
            round(math.hypot(v[0], v[1]) * 100), cog, 12)

    def _autopilot_version(self, snap: Snapshot) -> Any:
        caps = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
        return mavlink2.MAVLink_autopilot_version_message(
            caps, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1, [0] * 18)

    def _home_position(self, snap: Snapshot) -> Any:
        return mavlink2.MAVLink_home_position_message(
            HOME_LAT_E7, HOME_LON_E7, HOME_ALT_MM, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            snap.t_us)


def _ms(t_us: int) -> int:
    return (int(t_us) // 1000) & 0xFFFFFFFF


def _geodetic(position_ned_m: np.ndarray) -> tuple[int, int, int]:
    """(lat·1e7, lon·1e7, alt mm AMSL) of a local NED position, flat earth around home."""
    lat0 = math.radians(HOME_LAT_E7 * 1e-7)
    lat = HOME_LAT_E7 + round(math.degrees(position_ned_m[0] / EARTH_RADIUS_M) * 1e7)
    lon = HOME_LON_E7 + round(math.degrees(position_ned_m[1] / (EARTH_RADIUS_M * math.cos(lat0))) * 1e7)
    return lat, lon, HOME_ALT_MM - round(position_ned_m[2] * 1000)


def _noise(rng: np.random.Generator, sigma: float) -> np.ndarray:
    return rng.normal(0.0, sigma, size=3) if sigma > 0.0 else np.zeros(3)
