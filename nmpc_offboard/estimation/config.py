"""Configuration and result types of the state estimator (:mod:`nmpc_offboard.estimation.ekf`).

Kept apart from the filter so the loop, the log schemas and the CLI can describe an estimator
(and validate its settings) without building one. Everything is a frozen dataclass validated in
``__post_init__``; an invalid value raises :class:`~nmpc_offboard.errors.ParamsError` naming the
field, the value and the allowed range (STYLE.md, "Parameters").
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.model import NX

MEASUREMENT_SETS: tuple[str, ...] = ("full", "paper20")
# What the vehicle does with the command, i.e. which process model the EKF integrates
# (:func:`nmpc_offboard.estimation.process.inner_loop_dynamics`).
INNER_LOOPS: tuple[str, ...] = ("rotors", "rates", "hold", "attitude")

# Default prior standard deviations (5a order): angles, Euler rates, positions, velocities.
DEFAULT_INITIAL_STD: tuple[float, ...] = (0.1, 0.5, 0.1, 0.5, 0.1, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)

# (field, lower bound, strict?) of every positive/non-negative float field.
_FLOAT_FIELDS: tuple[tuple[str, float, bool], ...] = (
    ("angular_accel_var_rad2_s4", 0.0, True),
    ("linear_accel_var_m2_s4", 0.0, True),
    ("attitude_std_rad", 0.0, True),
    ("euler_rate_std_rad_s", 0.0, True),
    ("position_std_m", 0.0, True),
    ("velocity_std_m_s", 0.0, True),
    ("rate_time_constant_s", 0.0, True),
    ("max_step_s", 0.0, True),
    ("max_gap_s", 0.0, True),
    ("max_prediction_s", 0.0, True),
    ("max_measurement_age_s", 0.0, True),
    ("max_rate_rad_s", 0.0, True),
    ("max_speed_m_s", 0.0, True),
    ("max_position_m", 0.0, True),
    ("position_jump_gate_m", 0.0, True),
    ("max_mean_nis", 0.0, True),
    ("max_covariance_trace", 0.0, True),
    ("init_window_s", 0.0, False),
    ("late_tolerance_s", 0.0, False),
)
_INT_FIELDS: tuple[tuple[str, int], ...] = (
    ("max_consecutive_rejections", 1),
    ("nis_window", 1),
    ("settle_updates", 0),
    ("clock_reset_after", 1),
    ("rk4_substeps", 1),
)


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of the EKF: measurement set, noise models, gates and health limits.

    Attributes
    ----------
    measurements : ``"full"`` fuses attitude, Euler rates, position and velocity (what an
        autopilot streams; erratum 10's default). ``"paper20"`` fuses only y = [ẋ, ẏ, ż, ψ̇] of
        (20) (position updates are counted as ignored, attitude updates give ψ̇ only): position
        is then unobservable and its covariance grows without bound; heading is observable only
        through the direction of the thrust while tilted (not at hover). The health check leaves
        x, y, z and ψ out of its trace bound, so the filter stays healthy while they drift; the
        initial position and heading come from ``initial_state`` (or :meth:`Estimator.reset`).
    angular_accel_var_rad2_s4 : variance of the angular-acceleration process noise ω of (19a-c)
        (erratum 7), held over each prediction step; the noisy scenario of §5 has 0.05.
    linear_accel_var_m2_s4 : variance of the translational acceleration noise that stands for the
        unmodelled friction (19d-f) and wind.
    inner_loop : what the vehicle applies, hence the process model's input ũ
        (:func:`~nmpc_offboard.estimation.process.inner_loop_dynamics`). ``"rotors"`` (rotor
        speeds, thrust + torques): ũ = [U1..U4, Ω_r] of the rotor speeds (3) into (2).
        ``"rates"`` (body rates + thrust to the vehicle's own rate loop): ũ = [U1, p_c, q_c, r_c,
        0], translation as (2) under the commanded thrust, the body rates a first-order response
        to the command. ``"hold"``: that ũ with no rotational input (the rates a random walk).
        ``"attitude"`` (attitude target + feed-forward rates + thrust): PX4's attitude loop in
        front of that rate loop, ũ = [U1, p_ff, q_ff, r_ff, φ_sp, θ_sp, ψ_sp, 1]. Why: behind
        the vehicle's own loops the planned rotor speeds are not what it applies. Measured
        (docs/px4.md, 2026-12-18): on the bundled stub ``"rates"`` predicts the body rates one
        telemetry period (20 ms) ahead within 0.35 °/s, ``"rotors"`` 2.9 °/s, ``"hold"``
        5.2 °/s, and the rates demo's attitude samples out of the gate go from 32 to 0; on PX4
        SIH (three figure-8 flights) ``"rates"`` (τ = 0.07 s) is within ±5 % of ``"rotors"``
        (9-18 °/s) and 10-30 % better than ``"hold"``; there the angular process noise gates the
        attitude, not the model (0.5: ~85 % of the samples gated with any model; 400: none).
        The attitude mode's feedback K·e (0.06-0.21 rad/s RMS, as large as the rate model's
        error) is why ``"attitude"`` carries the target.
    rate_time_constant_s : τ of the body-rate response of ``"rates"`` and ``"attitude"`` (s).
        Default: the bundled stub's rate loop (first order at 25/s); PX4 SIH's best fit is 0.07.
    attitude_gains_per_s : K of ``"attitude"`` (roll, pitch, yaw; 1/s): PX4's MC_ROLL_P,
        MC_PITCH_P, MC_YAW_P defaults.
    max_step_s : longest single RK4 prediction step; longer intervals are split.
    max_gap_s : a forward gap in the measurements longer than this re-initialises the filter
        from the next measurements instead of predicting blindly across it.
    max_prediction_s : how far :meth:`Estimator.predict_to` predicts beyond the last measurement.
    max_measurement_age_s : health: the required measurements must be at most this old.
    max_rate_rad_s, max_speed_m_s, max_position_m : plausibility limits of a measurement.
    position_jump_gate_m : a position innovation longer than this is a jump, whatever the
        covariance says.
    gate_probability : the χ² innovation gate: a measurement whose normalised innovation squared
        exceeds the χ² quantile of this probability (dof = its size) is rejected.
    max_consecutive_rejections : after this many gated measurements of one kind in a row the
        filter declares divergence: it is unhealthy, and the next one is fused after resetting
        the covariance of the states it measures (a recovery).
    nis_window : time constant (in updates) of the running mean of NIS/dof.
    max_mean_nis : health: the running mean of NIS/dof must stay below this (1 when consistent).
    settle_updates : health stays false for this many fused updates after an (re)initialisation.
    max_covariance_trace : health: bound on the trace of the covariance of the observable states.
    clock_reset_after : this many out-of-order measurements in a row mean the vehicle clock
        restarted (a reboot): the filter re-initialises.
    init_window_s : measurements collected for initialisation must lie within this span.
    late_tolerance_s : a measurement at most this much older than the filter time (but newer
        than the last one of its kind) is not rejected as out of order: it is carried forward to
        the filter time with the model's derivative, its variance grown by that of the shift.
        0 (the default) rejects every measurement older than the filter. Useful when a vehicle
        stamps its message kinds from different samples (attitude and position interleaved).
    initial_state : prior state for states no initialising measurement gives (None: hover at
        the origin, heading 0).
    initial_std : prior σ of each state (5a order), used with ``initial_state``.
    rk4_substeps : RK4 substeps inside one prediction step.
    """

    measurements: str = "full"
    angular_accel_var_rad2_s4: float = 0.05
    linear_accel_var_m2_s4: float = 1.0
    inner_loop: str = "rotors"
    rate_time_constant_s: float = 0.04
    attitude_gains_per_s: tuple[float, float, float] = (6.5, 6.5, 2.8)
    attitude_std_rad: float = 0.01
    euler_rate_std_rad_s: float = 0.02
    position_std_m: float = 0.02
    velocity_std_m_s: float = 0.05
    max_step_s: float = 0.02
    max_gap_s: float = 1.0
    max_prediction_s: float = 1.0
    max_measurement_age_s: float = 0.5
    max_rate_rad_s: float = 50.0
    max_speed_m_s: float = 50.0
    max_position_m: float = 1.0e4
    position_jump_gate_m: float = 5.0
    gate_probability: float = 0.9999
    max_consecutive_rejections: int = 25
    nis_window: int = 50
    max_mean_nis: float = 5.0
    settle_updates: int = 10
    max_covariance_trace: float = 100.0
    clock_reset_after: int = 25
    init_window_s: float = 0.1
    late_tolerance_s: float = 0.0
    initial_state: tuple[float, ...] | None = None
    initial_std: tuple[float, ...] = DEFAULT_INITIAL_STD
    rk4_substeps: int = 1

    def __post_init__(self) -> None:
        if self.measurements not in MEASUREMENT_SETS:
            raise ParamsError("measurements", self.measurements, f"one of {MEASUREMENT_SETS}")
        if self.inner_loop not in INNER_LOOPS:
            raise ParamsError("inner_loop", self.inner_loop, f"one of {INNER_LOOPS}")
        try:
            gains = np.asarray(self.attitude_gains_per_s, dtype=float)
        except (TypeError, ValueError):
            gains = np.array([])
        if gains.shape != (3,) or not all(math.isfinite(g) and g > 0.0 for g in gains):
            raise ParamsError("attitude_gains_per_s", self.attitude_gains_per_s,
                              "three finite numbers > 0 (roll, pitch, yaw; 1/s)")
        object.__setattr__(self, "attitude_gains_per_s", tuple(float(g) for g in gains))
        for name, lower, strict in _FLOAT_FIELDS:
            _check_float(name, getattr(self, name), lower, strict)
        for name, lower in _INT_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < lower:
                raise ParamsError(name, value, f"an integer >= {lower}")
        p = self.gate_probability
        if not _is_number(p) or not 0.0 < float(p) < 1.0:
            raise ParamsError("gate_probability", p, "a probability strictly between 0 and 1")
        if self.initial_state is not None:
            object.__setattr__(self, "initial_state",
                               _vector12("initial_state", self.initial_state, positive=False))
        object.__setattr__(self, "initial_std", _vector12("initial_std", self.initial_std,
                                                          positive=True))

    @property
    def paper20(self) -> bool:
        """True when only the reduced measurement set (20) is fused."""
        return self.measurements == "paper20"


class UpdateStatus(enum.Enum):
    """What became of one measurement."""

    FUSED = "fused"  # used in a Kalman update
    COLLECTED = "collected"  # held to initialise the filter
    IGNORED = "ignored"  # not part of the configured measurement set
    RECOVERED = "recovered"  # fused after a divergence reset of the measured states
    NOT_FINITE = "not_finite"
    WRONG_SHAPE = "wrong_shape"
    OUT_OF_ORDER = "out_of_order"
    DUPLICATE = "duplicate"
    IMPLAUSIBLE = "implausible"
    JUMP = "jump"
    INNOVATION_GATE = "innovation_gate"

    @property
    def accepted(self) -> bool:
        return self in (UpdateStatus.FUSED, UpdateStatus.COLLECTED, UpdateStatus.RECOVERED)

    @property
    def rejected(self) -> bool:
        return not self.accepted and self is not UpdateStatus.IGNORED


@dataclass(frozen=True)
class UpdateResult:
    """The outcome of one ``update_*`` call.

    ``nis`` is the normalised innovation squared (χ² distributed with ``dof`` degrees of
    freedom when the filter is consistent), or None when no innovation was formed.
    """

    kind: str
    t_s: float
    status: UpdateStatus
    nis: float | None = None
    dof: int = 0
    detail: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.status, UpdateStatus):
            raise ParamsError("status", self.status, "an UpdateStatus")

    @property
    def accepted(self) -> bool:
        return self.status.accepted

    @classmethod
    def _unchecked(cls, kind: str, t_s: float, status: UpdateStatus, nis: float | None, dof: int,
           detail: str) -> UpdateResult:
        """The same result without the field-by-field checked construction: for the estimator,
        which makes one per measurement and whose ``status`` is always an :class:`UpdateStatus`."""
        result = object.__new__(cls)
        result.__dict__.update(kind=kind, t_s=t_s, status=status, nis=nis, dof=dof, detail=detail)
        return result


@dataclass(frozen=True)
class Health:
    """Whether the estimate may be flown on, and if not, why (``reason`` is "" when healthy)."""

    healthy: bool
    reason: str = ""

    def __post_init__(self) -> None:
        if self.healthy and self.reason:
            raise ParamsError("reason", self.reason, "empty when healthy")
        if not self.healthy and not self.reason:
            raise ParamsError("reason", self.reason, "a non-empty explanation when unhealthy")


@dataclass(frozen=True)
class Estimate:
    """The state estimate at a requested time: what a controller step starts from.

    The one result type of every estimator (the EKF, the telemetry pass-through, test fakes).

    Attributes
    ----------
    t_s : the requested time, vehicle clock.
    state : x̂ (5a); NaN before initialisation.
    covariance_diagonal : variances of x̂ (5a order); NaN before initialisation, zeros for an
        estimator without a covariance.
    healthy : whether the estimate may be flown on.
    reason : why not ("" when healthy).
    predicted_s : how far the estimator predicted past its last measurement to reach ``t_s``
        (0 when ``t_s`` is not ahead of it).
    """

    t_s: float
    state: np.ndarray
    covariance_diagonal: np.ndarray
    healthy: bool
    reason: str = ""
    predicted_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("state", "covariance_diagonal"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (NX,):
                raise ParamsError(name, value.shape, f"shape ({NX},)")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "healthy", bool(self.healthy))
        if self.healthy and self.reason:
            raise ParamsError("reason", self.reason, "empty when healthy")
        if not self.healthy and not self.reason:
            raise ParamsError("reason", self.reason, "a non-empty explanation when unhealthy")
        if not _is_number(self.predicted_s) or self.predicted_s < 0.0:
            raise ParamsError("predicted_s", self.predicted_s, "a finite number >= 0")


def _is_number(value: object) -> bool:
    return (isinstance(value, (int, float, np.floating)) and not isinstance(value, bool)
            and math.isfinite(float(value)))


def _check_float(name: str, value: object, lower: float, strict: bool) -> None:
    op = ">" if strict else ">="
    if not _is_number(value):
        raise ParamsError(name, value, f"a finite number {op} {lower}")
    v = float(value)  # type: ignore[arg-type]
    if v < lower or (strict and v == lower):
        raise ParamsError(name, value, f"a finite number {op} {lower}")


def _vector12(name: str, value: object, positive: bool) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=float) if not isinstance(value, str) else np.array([])
    if arr.shape != (NX,):
        raise ParamsError(name, value, f"{NX} numbers in the state order (5a)")
    for i, v in enumerate(arr):
        if not math.isfinite(v) or (positive and v <= 0.0):
            raise ParamsError(f"{name}[{i}]", float(v), "a finite number" + (" > 0" if positive
                                                                              else ""))
    return tuple(float(v) for v in arr)
