"""PX4-like autopilot logic: arming, modes, the offboard stream rule, failsafe, setpoint checks.

No I/O and no clock: every method takes the sim time (integer µs) and the true state. The
command handlers translate MAVLink commands into calls here, the vehicle calls
:meth:`Autopilot.control` once per physics step to get the rotor speeds to hold.

Rules emulated (DESIGN.md §6):

* OFFBOARD is accepted only while a setpoint stream is alive: at least 3 valid setpoints in the
  last second and the newest at most 0.5 s old (i.e. > 2 Hz);
* in OFFBOARD, no valid setpoint for ``offboard_timeout_s`` → failsafe: hold position (mode
  AUTO.LOITER) for ``failsafe_hold_s``, then AUTO.LAND; after touchdown disarm;
* arming only when landed (and, in OFFBOARD, with a live stream); disarming in the air only
  when forced (param2 = 21196, as PX4);
* setpoints: non-finite → rejected; out of range → clamped; both counted, never obeyed blindly.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import Enum

import numpy as np

from nmpc_offboard.mavlink.modes import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_TAKEOFF,
)
from nmpc_offboard.mavlink.setpoints import RatesThrust, RotorSpeeds, Setpoint, SetpointScales, TorquesThrust
from nmpc_offboard.model import PSI, X, Y, Z
from nmpc_offboard.params import VehicleParams
from sitl_stub.config import AutopilotConfig
from sitl_stub.flight_control import allocate, hold_control, rate_control

US_PER_S = 1_000_000
STREAM_WINDOW_US = 1_000_000
STREAM_MIN_COUNT = 3
STREAM_MAX_AGE_US = 500_000
IDLE_FRACTION_OF_HOVER = 0.3
DEFAULT_TAKEOFF_ALTITUDE_M = 2.5
TAKEOFF_DONE_M = 0.1
FORCE_DISARM_MAGIC = 21196

SEVERITY_CRITICAL = 2
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6


class Mode(Enum):
    """Flight modes as PX4 (main, sub) custom-mode pairs."""

    POSCTL = (PX4_MAIN_POSCTL, 0)
    HOLD = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
    LAND = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)
    TAKEOFF = (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF)
    OFFBOARD = (PX4_MAIN_OFFBOARD, 0)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> Mode | None:
        for mode in cls:
            if mode.value == (main, sub) or (mode.value[0] == main and main != PX4_MAIN_AUTO):
                return mode
        return None


class Result(Enum):
    """Outcome of a command (mapped to MAV_RESULT by the handlers)."""

    ACCEPTED = "accepted"
    TEMPORARILY_REJECTED = "temporarily_rejected"
    DENIED = "denied"
    UNSUPPORTED = "unsupported"


@dataclass
class SetpointCounters:
    """How many setpoints the autopilot took as they were, clamped into range, or rejected."""
    accepted: int = 0
    clamped: int = 0
    rejected: int = 0  # non-finite or malformed


class Autopilot:
    """Arming state, flight mode, offboard stream supervision and the inner loops."""

    def __init__(self, config: AutopilotConfig, params: VehicleParams, scales: SetpointScales):
        self.config = config
        self.params = params  # nominal: what the autopilot was tuned for
        self.scales = scales
        self.armed = False
        self.mode = Mode.HOLD
        self.failsafe = False
        self.counters = SetpointCounters()
        self.setpoint: Setpoint | None = None
        self._stream_us: deque[int] = deque()
        self._last_setpoint_us: int | None = None
        self._failsafe_since_us = 0
        self._landed_since_us: int | None = None
        self._target_enu = np.zeros(3)
        self._target_yaw = 0.0
        self.events: list[tuple[int, str]] = []
        self._idle = np.full(4, IDLE_FRACTION_OF_HOVER * params.hover_omega_rad_s)  # read-only

    # ---- commands ------------------------------------------------------------------------------
    def arm(self, t_us: int, x: np.ndarray, landed: bool, force: bool = False) -> Result:
        if self.armed:
            return Result.ACCEPTED
        if not landed and not force:
            return Result.TEMPORARILY_REJECTED
        if self.mode is Mode.OFFBOARD and not self.stream_alive(t_us):
            return Result.TEMPORARILY_REJECTED
        if self.mode is Mode.LAND:
            self.mode = Mode.HOLD
        self.armed = True
        self.failsafe = False
        self._set_target(x)
        self._landed_since_us = None
        self._note(SEVERITY_INFO, "Armed")
        return Result.ACCEPTED

    def disarm(self, landed: bool, force: bool = False) -> Result:
        if not self.armed:
            return Result.ACCEPTED
        if not landed and not force:
            return Result.TEMPORARILY_REJECTED
        self.armed = False
        self._note(SEVERITY_INFO, "Disarmed")
        return Result.ACCEPTED

    def set_mode(self, mode: Mode, t_us: int, x: np.ndarray,
                 takeoff_altitude_m: float = DEFAULT_TAKEOFF_ALTITUDE_M) -> Result:
        if mode is Mode.OFFBOARD and not self.stream_alive(t_us):
            return Result.TEMPORARILY_REJECTED
        if mode is Mode.TAKEOFF and not self.armed:
            return Result.TEMPORARILY_REJECTED
        if mode is not self.mode:
            self._set_target(x)
            self._note(SEVERITY_INFO, f"Mode {mode.name}")
        if mode is Mode.TAKEOFF:
            self._target_enu[2] = max(float(x[Z]), takeoff_altitude_m)
        self.mode = mode
        self.failsafe = False
        return Result.ACCEPTED

    # ---- setpoints -----------------------------------------------------------------------------
    def offer_setpoint(self, sp: Setpoint, t_us: int) -> bool:
        """Validate a setpoint; a valid (possibly clamped) one feeds the stream and is held."""
        checked, clamped = check_setpoint(sp, self.scales, self.config.max_body_rate_rad_s)
        if checked is None:
            self.counters.rejected += 1
            return False
        self.counters.accepted += 1
        self.counters.clamped += int(clamped)
        self.setpoint = checked
        self._last_setpoint_us = t_us
        self._stream_us.append(t_us)
        self._trim_stream(t_us)
        return True

    def _trim_stream(self, t_us: int) -> None:
        while self._stream_us and self._stream_us[0] <= t_us - STREAM_WINDOW_US:
            self._stream_us.popleft()

    def stream_alive(self, t_us: int) -> bool:
        self._trim_stream(t_us)
        return (len(self._stream_us) >= STREAM_MIN_COUNT and self._last_setpoint_us is not None
                and t_us - self._last_setpoint_us <= STREAM_MAX_AGE_US)

    # ---- the per-step loop ---------------------------------------------------------------------
    def control(self, t_us: int, x: np.ndarray, omega_rad_s: np.ndarray, landed: bool) -> np.ndarray:
        """Rotor speeds (rad/s) to hold for the next physics step."""
        self._supervise(t_us, x, landed)
        if not self.armed:
            return np.zeros(4)
        idle = self._idle
        if self.mode is Mode.OFFBOARD:
            return self._offboard_output(x, omega_rad_s, idle)
        if self.mode is Mode.TAKEOFF:
            if abs(x[Z] - self._target_enu[2]) < TAKEOFF_DONE_M:
                self.mode = Mode.HOLD
                self._note(SEVERITY_INFO, "Takeoff complete")
            return allocate(hold_control(x, self._target_enu, self._target_yaw, self.params), self.params)
        if landed:
            return idle.copy()
        climb = -self.config.land_speed_m_s if self.mode is Mode.LAND else None
        u14 = hold_control(x, self._target_enu, self._target_yaw, self.params, climb)
        return allocate(u14, self.params)

    def held_until_us(self) -> int | None:
        """The last sim time (µs) up to which :meth:`control` keeps returning the rotor speeds
        it returns now, with no side effect; None when that is not known in advance.

        True for OFFBOARD with a rotor-speed setpoint (the output ignores the state) until the
        offboard-loss timeout would fire; the vehicle then runs the physics in one chunk.
        """
        if not (self.armed and self.mode is Mode.OFFBOARD and isinstance(self.setpoint, RotorSpeeds)):
            return None
        if self._last_setpoint_us is None or self._landed_since_us is not None:
            return None
        return self._last_setpoint_us + math.floor(self.config.offboard_timeout_s * US_PER_S)

    def _offboard_output(self, x: np.ndarray, omega_rad_s: np.ndarray, idle: np.ndarray) -> np.ndarray:
        sp = self.setpoint
        if isinstance(sp, RotorSpeeds):
            return sp.omega_rad_s.copy()
        if isinstance(sp, TorquesThrust):
            return allocate(sp.virtual_inputs(self.params), self.params)
        if isinstance(sp, RatesThrust):
            w = omega_rad_s
            c = self.params.omega_r_coefficients  # ±1 by spin: −Ω1+Ω2−Ω3+Ω4 for the paper's layout
            omega_r = c[0] * w[0] + c[1] * w[1] + c[2] * w[2] + c[3] * w[3]
            u14 = rate_control(x, sp.body_rates_flu_rad_s, sp.thrust_n, omega_r, self.params,
                               self.config.rate_gain_per_s)
            return allocate(u14, self.params)
        return idle.copy()

    def _supervise(self, t_us: int, x: np.ndarray, landed: bool) -> None:
        cfg = self.config
        if self.mode is Mode.OFFBOARD and self.armed:
            last = self._last_setpoint_us
            if last is None or t_us - last > cfg.offboard_timeout_s * US_PER_S:
                self.mode = Mode.HOLD
                self.failsafe = True
                self._failsafe_since_us = t_us
                self._set_target(x)
                self._note(SEVERITY_CRITICAL, "Failsafe: offboard signal lost, holding position")
        if self.failsafe and self.mode is Mode.HOLD and (
                t_us - self._failsafe_since_us >= cfg.failsafe_hold_s * US_PER_S):
            self.mode = Mode.LAND
            self._set_target(x)
            self._note(SEVERITY_CRITICAL, "Failsafe: landing")
        if self.armed and self.mode is Mode.LAND and landed:
            if self._landed_since_us is None:
                self._landed_since_us = t_us
                self._note(SEVERITY_INFO, "Landing detected")
            elif t_us - self._landed_since_us >= cfg.disarm_after_land_s * US_PER_S:
                self.armed = False
                self._landed_since_us = None
                self._note(SEVERITY_INFO, "Disarmed after landing")
        elif not landed:
            self._landed_since_us = None

    def _set_target(self, x: np.ndarray) -> None:
        self._target_enu = np.array([x[X], x[Y], x[Z]])
        self._target_yaw = float(x[PSI])

    def _note(self, severity: int, text: str) -> None:
        self.events.append((severity, text))

    def pop_events(self) -> list[tuple[int, str]]:
        out, self.events = self.events, []
        return out


def check_setpoint(sp: Setpoint, scales: SetpointScales, max_rate_rad_s: float
                   ) -> tuple[Setpoint | None, bool]:
    """(setpoint clamped to the wire ranges or None if non-finite, whether anything was clamped)."""
    if isinstance(sp, RatesThrust):
        rates = np.asarray(sp.body_rates_flu_rad_s, dtype=float)
        if not (np.all(np.isfinite(rates)) and math.isfinite(sp.thrust_n)):
            return None, False
        r = np.clip(rates, -max_rate_rad_s, max_rate_rad_s)
        t = min(max(sp.thrust_n, 0.0), scales.thrust_max_n)
        return RatesThrust(r, t), _moved(rates, r) or _moved(sp.thrust_n, t)
    if isinstance(sp, TorquesThrust):
        tau = np.asarray(sp.torques_flu_nm, dtype=float)
        if not (np.all(np.isfinite(tau)) and math.isfinite(sp.thrust_n)):
            return None, False
        lim = scales.torque_max_frd_nm
        c = np.clip(tau, -lim, lim)
        t = min(max(sp.thrust_n, 0.0), scales.thrust_max_n)
        return TorquesThrust(c, t), _moved(tau, c) or _moved(sp.thrust_n, t)
    if isinstance(sp, RotorSpeeds):
        w = np.asarray(sp.omega_rad_s, dtype=float)
        if w.shape != (4,) or not np.all(np.isfinite(w)):
            return None, False
        c = np.clip(w, 0.0, np.asarray(scales.omega_max_rad_s))
        return RotorSpeeds(c), _moved(w, c)
    return None, False


def _moved(before: object, after: object) -> bool:
    """True when clamping changed a value by more than float round-off."""
    b, a = np.asarray(before, dtype=float), np.asarray(after, dtype=float)
    return bool(np.any(np.abs(b - a) > 1e-6 * np.maximum(1.0, np.abs(b))))
