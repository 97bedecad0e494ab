"""What the estimator fuses: measurement records, the state groups they cover, their validation
(plausibility, noise), and the window that initialises the filter from the first of them.

Kept apart from :mod:`nmpc_offboard.estimation.ekf` (the filter's policy: time order, gating,
recovery, health) because none of this depends on the filter's state: a measurement is checked
and described before the filter sees it. Numeric only: no sockets, no clock.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.estimation.config import EstimatorConfig, UpdateStatus
from nmpc_offboard.estimation.process import TIME_EPS_S
from nmpc_offboard.frames import unwrap_to
from nmpc_offboard.model import DPHI, DPSI, DTHETA, DX, DY, DZ, NX, PHI, PSI, THETA, X, Y, Z

KINDS: tuple[str, ...] = ("attitude", "position", "velocity", "reduced")

ANGLE_IDX = (PHI, THETA, PSI)
RATE_IDX = (DPHI, DTHETA, DPSI)
POSITION_IDX = (X, Y, Z)
VELOCITY_IDX = (DX, DY, DZ)
GROUP_OF_INDEX = {**dict.fromkeys(ANGLE_IDX, "angles"), **dict.fromkeys(RATE_IDX, "rates"),
                  **dict.fromkeys(POSITION_IDX, "position"), **dict.fromkeys(VELOCITY_IDX, "velocity")}
WRAPPED = (PHI, PSI)  # angles compared modulo 2π (erratum 9 for ψ; roll for completeness)
# Groups that initialise the filter, and that must stay fresh for it to be healthy.
REQUIRED = {"full": ("angles", "position"), "paper20": ("velocity", "rates")}
# The state selections each measurement set fuses from a telemetry stream (attitude with rates,
# position, velocity; or ψ̇ and velocity under (20)): their update Functions are built up front.
SELECTIONS = {"full": (ANGLE_IDX + RATE_IDX, POSITION_IDX, VELOCITY_IDX),
              "paper20": ((DPSI,), VELOCITY_IDX)}
# States left out of the covariance bound under (20) (erratum 10): x, y, z are unobservable, ψ
# is observable only through the direction of the thrust while tilted.
UNOBSERVABLE_PAPER20 = (X, Y, Z, PSI)


class Measurement(NamedTuple):
    """Values ``z`` of the states ``idx`` at vehicle time ``t_s``, each with its σ ``std``.

    A named tuple, not a frozen dataclass: one is built per measurement, and the tuple costs a
    third of the dataclass's checked ``__setattr__`` calls. Its arrays are never written into.
    """

    kind: str
    t_s: float
    idx: tuple[int, ...]
    z: np.ndarray
    std: np.ndarray
    detail: str = ""


# Why a measurement is not fused: its status and a detail for the log.
Rejection = tuple[UpdateStatus, str]


def attitude_measurement(cfg: EstimatorConfig, t_s: float, angles: np.ndarray, rates: np.ndarray | None,
                         std_rad: float | Sequence[float] | None,
                         rate_std_rad_s: float | Sequence[float] | None) -> Measurement | Rejection:
    """(φ, θ, ψ) and optionally the Euler rates; under (20) only ψ̇.

    The values are finite (screened before): the range checks run on Python floats, cheaper
    than NumPy reductions over three entries and equal to them."""
    roll, pitch, _yaw = angles.tolist()
    if abs(roll) > math.pi + 1e-6 or abs(pitch) > 0.5 * math.pi + 1e-6:
        return UpdateStatus.IMPLAUSIBLE, f"roll/pitch {angles[:2].tolist()} rad out of range"
    if rates is not None and max(map(abs, rates.tolist())) > cfg.max_rate_rad_s:
        return UpdateStatus.IMPLAUSIBLE, f"Euler rates {rates.tolist()} rad/s beyond {cfg.max_rate_rad_s}"
    a_std = std_vector("std_rad", std_rad, cfg.attitude_std_rad, 3)
    r_std = std_vector("rate_std_rad_s", rate_std_rad_s, cfg.euler_rate_std_rad_s, 3)
    kind = "attitude"
    if cfg.paper20:
        if rates is None:
            return UpdateStatus.IGNORED, "(20) needs ψ̇"
        return Measurement(kind, t_s, (DPSI,), rates[2:], r_std[2:])
    if rates is None:
        return Measurement(kind, t_s, ANGLE_IDX, angles, a_std)
    if std_rad is None and rate_std_rad_s is None:  # the configured σ: concatenated once
        std = _default_attitude_std(cfg.attitude_std_rad, cfg.euler_rate_std_rad_s)
    else:
        std = np.concatenate([a_std, r_std])
    return Measurement(kind, t_s, ANGLE_IDX + RATE_IDX, np.concatenate([angles, rates]), std)


def position_measurement(cfg: EstimatorConfig, t_s: float, p: np.ndarray,
                         std_m: float | Sequence[float] | None) -> Measurement | Rejection:
    """(x, y, z) ENU (finite: screened before); ignored under (20)."""
    if max(map(abs, p.tolist())) > cfg.max_position_m:
        return UpdateStatus.IMPLAUSIBLE, f"position {p.tolist()} m beyond ±{cfg.max_position_m}"
    std = std_vector("std_m", std_m, cfg.position_std_m, 3)
    if cfg.paper20:
        return UpdateStatus.IGNORED, "not in (20)"
    return Measurement("position", t_s, POSITION_IDX, p, std)


def velocity_measurement(cfg: EstimatorConfig, t_s: float, v: np.ndarray,
                         std_m_s: float | Sequence[float] | None) -> Measurement | Rejection:
    """(ẋ, ẏ, ż) ENU."""
    speed = math.sqrt(float(v @ v))
    if speed > cfg.max_speed_m_s:
        return UpdateStatus.IMPLAUSIBLE, f"speed {speed:.1f} m/s implausible"
    std = std_vector("std_m_s", std_m_s, cfg.velocity_std_m_s, 3)
    return Measurement("velocity", t_s, VELOCITY_IDX, v, std)


def reduced_measurement(cfg: EstimatorConfig, t_s: float, y: np.ndarray,
                        std: float | Sequence[float] | None) -> Measurement | Rejection:
    """The paper's y = [ẋ, ẏ, ż, ψ̇] (20)."""
    if float(np.linalg.norm(y[:3])) > cfg.max_speed_m_s or abs(y[3]) > cfg.max_rate_rad_s:
        return UpdateStatus.IMPLAUSIBLE, f"y = {y.tolist()}"
    default = np.array([cfg.velocity_std_m_s] * 3 + [cfg.euler_rate_std_rad_s])
    s = default if std is None else std_vector("std", std, 1.0, 4)
    return Measurement("reduced", t_s, (*VELOCITY_IDX, DPSI), y, s)


def carried_forward(m: Measurement, t_s: float, xdot: np.ndarray, P: np.ndarray,
                    cfg: EstimatorConfig) -> Measurement:
    """A measurement late by t_s − m.t_s as it would read at ``t_s``: z + lag·ẋ (the model's
    derivative ``xdot``), with the variance of that shift added (the derivative's own variance
    in P for angles and positions, the acceleration noise for rates and velocities)."""
    lag = t_s - m.t_s
    var = np.array([P[i + 1, i + 1] if i % 2 == 0 else
                    (cfg.angular_accel_var_rad2_s4 if i < Z else cfg.linear_accel_var_m2_s4)
                    for i in m.idx])
    return Measurement(m.kind, t_s, m.idx, m.z + lag * xdot[list(m.idx)],
                       np.sqrt(np.square(m.std) + lag * lag * var), f"late by {lag:.4f} s")


class InitialisationWindow:
    """The measurements held until every required group is present within ``window_s``; then
    the first state: measured states take the measured value and its variance, the rest the
    prior."""

    def __init__(self, required: tuple[str, ...], window_s: float) -> None:
        self.required = required
        self.window_s = window_s
        self.pending: dict[str, tuple[float, tuple[int, ...], np.ndarray, np.ndarray]] = {}

    def missing(self) -> list[str]:
        return [g for g in self.required if g not in self.pending]

    def add(self, m: Measurement, newest_s: float) -> bool:
        """Hold ``m`` (per group, the newest one); True once the window is complete."""
        for group in {GROUP_OF_INDEX[i] for i in m.idx}:
            if group in self.pending and self.pending[group][0] > m.t_s:
                continue  # a late measurement does not replace a newer one
            sel = [j for j, i in enumerate(m.idx) if GROUP_OF_INDEX[i] == group]
            self.pending[group] = (m.t_s, tuple(m.idx[j] for j in sel), m.z[sel], m.std[sel])
        self.pending = {g: e for g, e in self.pending.items()
                        if newest_s - e[0] <= self.window_s + TIME_EPS_S}
        return not self.missing()

    def initial_state(self, prior: np.ndarray, initial_std: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """(x0, P0) from the held measurements over ``prior`` (wrapped angles unwrapped to it)."""
        x = prior.copy()
        var = np.square(np.array(initial_std, dtype=float))
        for _t, idx, z, std in self.pending.values():
            for i, zi, si in zip(idx, z, std, strict=True):
                x[i] = unwrap_to(zi, x[i]) if i in WRAPPED else zi
                var[i] = si * si
        return x, np.diag(var)


def zero_counters() -> dict[str, int]:
    """Every counter the estimator reports, at zero (so a report always has the same keys)."""
    out = {f"{kind}.{status.value}": 0 for kind in KINDS for status in UpdateStatus}
    out.update({f"rejected.{s.value}": 0 for s in UpdateStatus if s.rejected})
    out.update(dict.fromkeys(("rejected", "initialisations", "recoveries", "clock_resets",
                              "gap_reinitialisations", "late_carried_forward", "predictions"), 0))
    return out


def finite(value: object) -> bool:
    """Whether ``value`` converts to a finite float (False for None, text, NaN and infinities)."""
    try:
        return math.isfinite(float(value))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False


def vector(value: object, n: int) -> np.ndarray:
    """A float vector of ``n`` entries, or an empty array when the shape is wrong."""
    try:
        arr = np.asarray(value, dtype=float).ravel()
    except (TypeError, ValueError):
        return np.array([])
    return arr if arr.shape == (n,) else np.array([])


def finite_vector(name: str, value: object, n: int) -> np.ndarray:
    """A caller's vector (a programming interface, not telemetry): wrong values raise."""
    arr = vector(value, n)
    if arr.size == 0 or not all(map(math.isfinite, arr.tolist())):  # few entries: Python's check
        raise ParamsError(name, value, f"{n} finite numbers")
    return arr.copy()


def std_vector(name: str, value: float | Sequence[float] | None, default: float, n: int) -> np.ndarray:
    """``n`` standard deviations: ``value`` (one or ``n``, finite, > 0) or the default."""
    if value is None:
        return _default_std(default, n)
    arr = vector(np.full(n, value) if np.ndim(value) == 0 else value, n)
    if arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0.0):
        raise ParamsError(name, value, f"one or {n} finite standard deviations > 0")
    return arr.astype(float)


@functools.lru_cache(maxsize=64)
def _default_std(default: float, n: int) -> np.ndarray:
    """The configured standard deviations as an array, made once (read-only: it is shared)."""
    arr = np.full(n, float(default))
    arr.flags.writeable = False
    return arr


@functools.lru_cache(maxsize=16)
def _default_attitude_std(attitude_std_rad: float, euler_rate_std_rad_s: float) -> np.ndarray:
    """The configured σ of (φ, θ, ψ, φ̇, θ̇, ψ̇), made once (read-only: it is shared)."""
    arr = np.concatenate([_default_std(attitude_std_rad, 3), _default_std(euler_rate_std_rad_s, 3)])
    arr.flags.writeable = False
    return arr


def covariance_matrix(name: str, value: np.ndarray | None, default_var: np.ndarray) -> np.ndarray:
    """A symmetric PSD 12×12 covariance from ``value`` (12 variances or the matrix), or the
    diagonal of ``default_var``; anything else raises."""
    if value is None:
        return np.diag(default_var)
    try:
        P = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ParamsError(name, value, f"{NX} variances or a {NX}x{NX} covariance") from None
    if P.shape == (NX,):
        P = np.diag(P)
    ok = P.shape == (NX, NX) and bool(np.all(np.isfinite(P))) and np.allclose(P, P.T)
    if not ok or float(np.linalg.eigvalsh(0.5 * (P + P.T))[0]) < 0.0:
        raise ParamsError(name, f"array of shape {P.shape}",
                          f"{NX} variances or a symmetric positive semi-definite {NX}x{NX} matrix")
    return 0.5 * (P + P.T)
