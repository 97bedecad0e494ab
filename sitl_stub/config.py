"""Configuration of a stub run: scenario, disturbances, sensors, autopilot and timing settings.

Plain frozen dataclasses validated on construction (errors name the field, the value and the
allowed range), so the CLI, tests and benchmarks build the same thing. The scenarios are those
of the paper's §5 (DESIGN.md §3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.faults import MotorFault
from nmpc_offboard.model import STATE_NAMES
from nmpc_offboard.params import NUM_ROTORS, VehicleParams

# §5: friction K_a = [K_a^x, K_a^y, K_a^z] (1/s) and variance of ω_i (rad²/s⁴).
SCENARIOS: dict[str, tuple[tuple[float, float, float], float]] = {
    "deterministic": ((0.0, 0.0, 0.0), 0.0),
    "resistant": ((2.91, 2.91, 4.36), 0.0),
    "noisy": ((0.0, 0.0, 0.0), 0.05),
}


@dataclass(frozen=True)
class Impulse:
    """A step added to one state at a time, e.g. ``8.0:dz:0.5`` adds 0.5 m/s to ż at t = 8 s."""

    time_s: float
    state: str  # one of model.STATE_NAMES
    magnitude: float

    def __post_init__(self) -> None:
        _finite_non_negative("impulse time_s", self.time_s)
        if self.state not in STATE_NAMES:
            raise ParamsError("impulse state", self.state, f"one of {', '.join(STATE_NAMES)}")
        if not math.isfinite(self.magnitude):
            raise ParamsError("impulse magnitude", self.magnitude, "a finite number")

    @property
    def index(self) -> int:
        return STATE_NAMES.index(self.state)


@dataclass(frozen=True)
class PhysicsConfig:
    """What the simulated world does to the vehicle (DESIGN.md §3, §4 errata 6-7)."""

    params: VehicleParams = field(default_factory=VehicleParams)
    scenario: str = "deterministic"
    friction_per_s: tuple[float, float, float] | None = None  # overrides the scenario's K_a
    noise_variance_rad2_s4: float | None = None  # overrides the scenario's variance of ω_i
    noise_period_s: float = 0.1  # ω_i held for this long (zero-order hold), the paper's T_s
    wind_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_sigma_m_s: float = 0.0  # std of a Gauss-Markov gust added to the wind, per axis
    gust_time_constant_s: float = 2.0
    motor_time_constant_s: float = 0.0  # first-order motor lag; 0 = rotor speeds follow at once
    physics_rate_hz: float = 500.0
    impulses: tuple[Impulse, ...] = ()
    motor_faults: tuple[MotorFault, ...] = ()
    initial_position_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ParamsError("scenario", self.scenario, f"one of {', '.join(SCENARIOS)}")
        if self.friction_per_s is not None:
            for v in self.friction_per_s:
                _finite_non_negative("friction_per_s", v)
        if self.noise_variance_rad2_s4 is not None:
            _finite_non_negative("noise_variance_rad2_s4", self.noise_variance_rad2_s4)
        _finite_positive("noise_period_s", self.noise_period_s)
        for v in self.wind_enu_m_s:
            if not math.isfinite(v):
                raise ParamsError("wind_enu_m_s", self.wind_enu_m_s, "three finite numbers (m/s)")
        _finite_non_negative("gust_sigma_m_s", self.gust_sigma_m_s)
        _finite_positive("gust_time_constant_s", self.gust_time_constant_s)
        _finite_non_negative("motor_time_constant_s", self.motor_time_constant_s)
        if not math.isfinite(self.physics_rate_hz) or self.physics_rate_hz < 500.0:
            raise ParamsError("physics_rate_hz", self.physics_rate_hz, "a number >= 500 (Hz)")
        if self.initial_position_enu_m[2] < 0.0:
            raise ParamsError("initial_position_enu_m", self.initial_position_enu_m,
                              "z must be >= 0 (the ground is z = 0)")

    @property
    def friction(self) -> tuple[float, float, float]:
        return self.friction_per_s if self.friction_per_s is not None else SCENARIOS[self.scenario][0]

    @property
    def noise_variance(self) -> float:
        if self.noise_variance_rad2_s4 is not None:
            return self.noise_variance_rad2_s4
        return SCENARIOS[self.scenario][1]

    @property
    def physics_dt_us(self) -> int:
        return max(1, round(1e6 / self.physics_rate_hz))


@dataclass(frozen=True)
class SensorConfig:
    """Telemetry noise (1-σ, per axis) and latency; NED/FRD on the wire."""

    telemetry_rate_hz: float = 50.0
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    attitude_noise_rad: float = 0.0
    rate_noise_rad_s: float = 0.0
    latency_s: float = 0.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.telemetry_rate_hz) or not 0.0 < self.telemetry_rate_hz <= 500.0:
            raise ParamsError("telemetry_rate_hz", self.telemetry_rate_hz, "a number in (0, 500] (Hz)")
        for name in ("position_noise_m", "velocity_noise_m_s", "attitude_noise_rad",
                     "rate_noise_rad_s", "latency_s"):
            _finite_non_negative(name, getattr(self, name))


@dataclass(frozen=True)
class AutopilotConfig:
    """PX4-like behaviour: ids, offboard rules, failsafe, inner loops (DESIGN.md §6)."""

    system_id: int = 1
    component_id: int = 1
    offboard_timeout_s: float = 1.0  # PX4 COM_OF_LOSS_T
    failsafe_hold_s: float = 2.0  # hold this long after offboard loss, then land
    land_speed_m_s: float = 0.5
    disarm_after_land_s: float = 1.0
    max_body_rate_rad_s: float = 6.0  # rates-mode setpoints are clamped to this
    rate_gain_per_s: float = 25.0  # inner body-rate loop bandwidth

    def __post_init__(self) -> None:
        for name in ("system_id", "component_id"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 1 <= v <= 255:
                raise ParamsError(name, v, "an integer 1..255")
        for name in ("offboard_timeout_s", "land_speed_m_s", "max_body_rate_rad_s", "rate_gain_per_s"):
            _finite_positive(name, getattr(self, name))
        for name in ("failsafe_hold_s", "disarm_after_land_s"):
            _finite_non_negative(name, getattr(self, name))


@dataclass(frozen=True)
class StubConfig:
    """Everything a :class:`~sitl_stub.vehicle.Vehicle` needs besides its I/O."""

    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    seed: int = 0
    lockstep_period_s: float | None = None  # None: not lockstep
    signing_key: bytes | None = None
    unix_epoch_s: float = 1_767_225_600.0  # SYSTEM_TIME base (2026-01-01) unless set at start

    def __post_init__(self) -> None:
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ParamsError("seed", self.seed, "an integer >= 0")
        if self.lockstep_period_s is not None:
            _finite_positive("lockstep_period_s", self.lockstep_period_s)
            if self.lockstep_period_s > 10.0:
                raise ParamsError("lockstep_period_s", self.lockstep_period_s, "at most 10 s")
            dt_us = self.physics.physics_dt_us
            if round(self.lockstep_period_s * 1e6) % dt_us != 0:
                raise ParamsError("lockstep_period_s", self.lockstep_period_s,
                                  f"a whole number of physics steps ({dt_us} µs each)")


def _finite_non_negative(name: str, value: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0.0:
        raise ParamsError(name, value, "a finite number >= 0")


def _finite_positive(name: str, value: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0.0:
        raise ParamsError(name, value, "a finite number > 0")


__all__ = ["NUM_ROTORS", "SCENARIOS", "AutopilotConfig", "Impulse", "PhysicsConfig",
           "SensorConfig", "StubConfig"]
