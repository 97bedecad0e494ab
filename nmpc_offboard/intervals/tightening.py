"""Interval-tightened state constraints: enclose the NMPC prediction error, shrink the bounds.

The NMPC predicts with the nominal model (10); the vehicle follows the uncertain one (19) (plus
whatever else w(k) of (6a) holds). To keep the TRUE state inside x_min ≤ x ≤ x_max (7) (erratum
5: signed bounds), the prediction at step i must satisfy the bounds shrunk by an enclosure of
the prediction error e(i) = x(k+i) − x(k+i|k): ``lo_i = x_min + m_i``, ``hi_i = x_max − m_i``.

How the half-widths m_i are obtained (sound under the assumptions listed below):

- Both trajectories start from the estimate (|e(0)| ≤ ``initial_error``) and see the same
  inputs ũ (held over each step). Between samples, componentwise,
  |ė| ≤ L·|e| + c, where L ≥ 0 is a Lipschitz matrix of the nominal right-hand side (2) over the
  envelope below, and c bounds the model error of (19) (friction, disturbance).
- The comparison system ṙ = L r + c (L is non-negative, so e^{Lt} ≥ 0) bounds |e(t)| ≤ r(t).
  Its exact discretisation over Ts is r ← Φ r + Γ c with Φ = e^{L·Ts}, Γ = ∫₀^Ts e^{Lτ} dτ
  (one matrix exponential of the augmented matrix). Each step adds ``additive_per_step``
  (a user bound on w(k) of (6a), e.g. wind gusts or the discretisation error of the prediction
  model F) before the next.
- The result is inflated by 1e-9 (relative) for floating-point rounding.

Entries of L (state order (5a)): 1 for every position/angle ← its rate; for (2a)-(2c) the
derivatives of the gyroscopic/coupling terms, e.g. a1(θ̇ψ̇ − θ̇'ψ̇') = a1(θ̇·Δψ̇ + ψ̇'·Δθ̇) with
ψ̇' nominal (≤ R) and θ̇ true (≤ R + its margin), and a2·Ω_r·Δθ̇ (|Ω_r| ≤ Ω_r,max); for
(2d)-(2f) the thrust-direction terms, whose partial derivatives in each angle are bounded by 1
(Cauchy-Schwarz), and for cos φ cos θ by sin(tilt + margin) ⇒ U1,max/m times that. The friction
of the true model, −K_a·v = −K_a·v_nominal − K_a·e_v, only damps the error in its second part
(K_a ≥ 0), so L gets nothing from it and c gets K_a,max·|v_nominal|. Because L depends on the
margin itself, each step is solved for a self-consistent end-of-step margin (see
:func:`prediction_error_margins`).

Assumptions (the caller's to guarantee, e.g. by constraints on the nominal prediction): the
NOMINAL prediction keeps |φ̇|, |θ̇|, |ψ̇| ≤ ``rate_max_rad_s``, |φ|, |θ| ≤ ``tilt_max_rad`` and
speeds within ``speed_max_m_s`` (between samples too); the inputs keep |Ω_r| ≤
``omega_r_max_rad_s`` and U1 ≤ ``thrust_max_n`` (the defaults hold for any rotor speeds within
their bounds; :func:`input_envelope` gives smaller ones for an input box); the friction gains
lie in [0, K_a,max] and the angular-acceleration disturbances in [−ω_max, ω_max] (any time
variation). Nothing is assumed about the true trajectory. The discretisation error of the
prediction model F itself is not included: with RK4 at Ts = 0.1 s it is orders of magnitude
below these margins; with explicit Euler (one-step attitude error up to 0.5 rad, DESIGN.md §8)
put a bound on it in ``additive_per_step``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from nmpc_offboard.errors import InfeasibleError, ParamsError
from nmpc_offboard.model import (
    DPHI,
    DPSI,
    DTHETA,
    DX,
    DY,
    DZ,
    NX,
    PHI,
    PSI,
    STATE_NAMES,
    THETA,
    X,
    Y,
    Z,
)
from nmpc_offboard.params import VehicleParams

_ROUND_REL = 1e-9
_ANGLE_LIMIT_RAD = math.pi / 2  # (1a)-(1b)


def _vector(name: str, value: Sequence[float] | float | None, n: int) -> np.ndarray:
    if value is None:
        return np.zeros(n)
    arr = np.full(n, float(value)) if np.isscalar(value) else np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise ParamsError(name, value, f"{n} finite values >= 0 (or one for all)")
    return arr


@dataclass(frozen=True)
class ModelErrorBounds:
    """Bounds on the model error between (19) and the prediction model, and the envelope.

    Attributes
    ----------
    friction_max_per_s : K_a,max per axis [x, y, z] (1/s); the true K_a lies in [0, K_a,max].
    disturbance_max_rad_s2 : |ω| bound of (19a-c) per axis [φ̈, θ̈, ψ̈] (rad/s²).
    additive_per_step : |w(k)| bound of (6a) per state (12,), added at every step.
    initial_error : |x̂(k) − x(k)| bound per state (12,) (estimation error).
    rate_max_rad_s : envelope |φ̇|, |θ̇|, |ψ̇| of the nominal prediction.
    tilt_max_rad : envelope |φ|, |θ| of the nominal prediction (≤ π/2); it tightens the
        vertical channel, where ∂(cos φ cos θ)/∂φ = −sin φ cos θ is small near hover.
    speed_max_m_s : envelope of the nominal speeds per axis [x, y, z] (friction term).
    omega_r_max_rad_s : |Ω_r| bound (default 2·Ω_max of the vehicle when None; much smaller
        for a box on the inputs: see :func:`input_envelope`).
    thrust_max_n : U1 bound (default b·ΣΩ_max² of the vehicle when None).
    """

    friction_max_per_s: Sequence[float] | float = 0.0
    disturbance_max_rad_s2: Sequence[float] | float = 0.0
    additive_per_step: Sequence[float] | float | None = None
    initial_error: Sequence[float] | float | None = None
    rate_max_rad_s: float = 3.0
    tilt_max_rad: float = math.pi / 2
    speed_max_m_s: Sequence[float] | float = 5.0
    omega_r_max_rad_s: float | None = None
    thrust_max_n: float | None = None
    _arrays: dict[str, np.ndarray] = field(default_factory=dict, init=False, repr=False,
                                           compare=False)

    def __post_init__(self) -> None:
        arrays = {
            "friction_max_per_s": _vector("friction_max_per_s", self.friction_max_per_s, 3),
            "disturbance_max_rad_s2": _vector("disturbance_max_rad_s2",
                                              self.disturbance_max_rad_s2, 3),
            "additive_per_step": _vector("additive_per_step", self.additive_per_step, NX),
            "initial_error": _vector("initial_error", self.initial_error, NX),
            "speed_max_m_s": _vector("speed_max_m_s", self.speed_max_m_s, 3),
        }
        if not (_finite(self.tilt_max_rad) and 0.0 < self.tilt_max_rad <= _ANGLE_LIMIT_RAD):
            raise ParamsError("tilt_max_rad", self.tilt_max_rad, "a number in (0, π/2] rad")
        for name in ("rate_max_rad_s", "omega_r_max_rad_s", "thrust_max_n"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ParamsError(name, v, "a finite number >= 0")
        self._arrays.update(arrays)

    def array(self, name: str) -> np.ndarray:
        return self._arrays[name].copy()


def input_envelope(params: VehicleParams, u_lo: Sequence[float], u_hi: Sequence[float]
                   ) -> tuple[float, float]:
    """(thrust_max_n, omega_r_max_rad_s) for :class:`ModelErrorBounds` from a box on
    [U1..U4] the prediction respects (backward contraction of Algorithm 1, intervals.py).

    Raises :class:`~nmpc_offboard.errors.InfeasibleError` when no rotor speeds fit the box.
    """
    from nmpc_offboard.intervals.contractors import contract_virtual_inputs, rotor_boxes_for

    lo = np.append(np.asarray(u_lo, dtype=float)[:4], -np.inf)
    hi = np.append(np.asarray(u_hi, dtype=float)[:4], np.inf)
    rotor_boxes_for(params, lo, hi)  # raises when empty
    boxes = contract_virtual_inputs(params, 1, u_lo=lo, u_hi=hi)
    omega_r = max(abs(float(boxes.u_lo[0, 4])), abs(float(boxes.u_hi[0, 4])))
    return float(boxes.u_hi[0, 0]), omega_r


def lipschitz_matrix(params: VehicleParams, bounds: ModelErrorBounds,
                     error: np.ndarray | None = None) -> np.ndarray:
    """L (12, 12) ≥ 0 with |f(x_true) − f(x_nom)| ≤ L |x_true − x_nom| for the nominal (2),
    for a nominal state in the envelope of ``bounds`` and a true state within ``error`` (12,)
    of it (default 0: the envelope of both). See the module docstring."""
    p = params
    e = np.zeros(NX) if error is None else np.asarray(error, dtype=float)
    rate = float(bounds.rate_max_rad_s)
    omega_r = (2.0 * float(np.max(p.omega_max)) if bounds.omega_r_max_rad_s is None
               else float(bounds.omega_r_max_rad_s))
    thrust = p.max_thrust_n if bounds.thrust_max_n is None else float(bounds.thrust_max_n)
    L = np.zeros((NX, NX))
    for pos, vel in ((PHI, DPHI), (THETA, DTHETA), (PSI, DPSI), (Z, DZ), (X, DX), (Y, DY)):
        L[pos, vel] = 1.0
    # (2a): a1(θ̇ψ̇ − θ̇'ψ̇') = a1(θ̇ Δψ̇ + ψ̇' Δθ̇), θ̇ true (nominal + error), ψ̇' nominal.
    L[DPHI, DTHETA] = abs(p.a1) * rate + abs(p.a2) * omega_r
    L[DPHI, DPSI] = abs(p.a1) * (rate + e[DTHETA])
    L[DTHETA, DPHI] = abs(p.a3) * rate + abs(p.a4) * omega_r  # (2b)
    L[DTHETA, DPSI] = abs(p.a3) * (rate + e[DPHI])
    L[DPSI, DPHI] = abs(p.a5) * rate  # (2c)
    L[DPSI, DTHETA] = abs(p.a5) * (rate + e[DPHI])
    acc = thrust / p.mass_kg
    tilt = float(bounds.tilt_max_rad)
    # (2d): |∂(cos φ cos θ)/∂φ| = |sin φ cos θ| ≤ sin|φ| along the segment true–nominal.
    L[DZ, PHI] = acc * math.sin(min(tilt + e[PHI], _ANGLE_LIMIT_RAD))
    L[DZ, THETA] = acc * math.sin(min(tilt + e[THETA], _ANGLE_LIMIT_RAD))
    L[DX, PHI] = L[DX, THETA] = L[DX, PSI] = acc  # (2e)
    L[DY, PHI] = L[DY, THETA] = L[DY, PSI] = acc  # (2f)
    # Friction −K_a·v_true = −K_a·v_nom − K_a·e_v (erratum 6: friction, not +K_a·v): the second
    # part only shrinks |e_v| (K_a >= 0), so it adds nothing to L; the first is in c.
    return L


def model_error_rate(bounds: ModelErrorBounds) -> np.ndarray:
    """c (12,): bound of |f_(19)(x) − f_(2)(x)| at the nominal state (friction, disturbance)."""
    c = np.zeros(NX)
    ka, v = bounds.array("friction_max_per_s"), bounds.array("speed_max_m_s")
    c[DX], c[DY], c[DZ] = ka * v
    c[DPHI], c[DTHETA], c[DPSI] = bounds.array("disturbance_max_rad_s2")
    return c


def _comparison_step(L: np.ndarray, r0: np.ndarray, c: np.ndarray, dt_s: float) -> np.ndarray:
    """r(dt) of ṙ = L r + c from r0, exactly (augmented matrix exponential)."""
    aug = np.zeros((2 * NX, 2 * NX))
    aug[:NX, :NX] = L
    aug[:NX, NX:] = np.eye(NX)
    E = expm(aug * dt_s)
    return np.maximum(E[:NX, :NX], 0.0) @ r0 + np.maximum(E[:NX, NX:], 0.0) @ c


def prediction_error_margins(params: VehicleParams, bounds: ModelErrorBounds, dt_s: float,
                             horizon: int, max_iterations: int = 30) -> np.ndarray:
    """Half-widths (H_p, 12) enclosing |x(k+i) − x(k+i|k)|, row i−1 for step i = 1..H_p.

    The envelope of ``bounds`` (rates, tilt, speeds) is the nominal prediction's; the true
    state's follows from the margins themselves: per step, L is evaluated for a guessed
    end-of-step error g and accepted once the resulting r(Ts) ≤ g (r grows monotonically, so
    the guess then held over the whole step); otherwise g grows by 25 %. Steps where this does
    not settle within ``max_iterations`` (the error escapes every envelope) get ``inf``.
    """
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ParamsError("dt_s", dt_s, "a finite number > 0 (s)")
    if not isinstance(horizon, int) or horizon < 1:
        raise ParamsError("horizon", horizon, "an integer >= 1")
    c = model_error_rate(bounds)
    w = bounds.array("additive_per_step")
    r = bounds.array("initial_error")
    out = np.full((horizon, NX), np.inf)
    for i in range(horizon):
        guess = _comparison_step(lipschitz_matrix(params, bounds, r), r, c, dt_s)
        for _ in range(max_iterations):
            guess = guess * 1.25 + 1e-12
            r_end = _comparison_step(lipschitz_matrix(params, bounds, guess), r, c, dt_s)
            if np.all(r_end <= guess):
                break
        else:
            break  # no settled envelope: this and later steps stay inf
        r = r_end + w
        out[i] = r
    out = out * (1.0 + _ROUND_REL) + _ROUND_REL * 1e-3
    out.setflags(write=False)
    return out


def tighten_bounds(lower: Sequence[float] | np.ndarray, upper: Sequence[float] | np.ndarray,
                   margins: np.ndarray, on_empty: str = "collapse"
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per-step bounds (H_p, 12): ``lower + margins`` and ``upper − margins``.

    Infinite bounds stay infinite. Where a margin exceeds half the range (no nominal state can
    guarantee the original bounds), ``on_empty="collapse"`` sets both to the midpoint — the NMPC
    stays solvable and pushes the prediction to the centre — and ``"raise"`` raises
    :class:`~nmpc_offboard.errors.InfeasibleError` naming the state and step.
    """
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    m = np.asarray(margins, dtype=float)
    if lo.shape != (NX,) or hi.shape != (NX,) or m.ndim != 2 or m.shape[1] != NX:
        raise ValueError(f"expected lower/upper (12,) and margins (H_p, 12), got {lo.shape}, "
                         f"{hi.shape}, {m.shape}")
    if on_empty not in ("collapse", "raise"):
        raise ValueError(f"on_empty must be 'collapse' or 'raise', got {on_empty!r}")
    with np.errstate(invalid="ignore"):  # −inf + inf: an unbounded side stays unbounded
        t_lo = np.where(np.isneginf(lo)[None, :], -np.inf, lo[None, :] + m)
        t_hi = np.where(np.isposinf(hi)[None, :], np.inf, hi[None, :] - m)
    bad = t_lo > t_hi
    if np.any(bad):
        step, j = (int(v) for v in np.argwhere(bad)[0])
        if on_empty == "raise":
            raise InfeasibleError(f"state {STATE_NAMES[j]!r} at step {step + 1}: margin "
                                  f"{m[step, j]:.4g} leaves nothing of [{lo[j]:.4g}, {hi[j]:.4g}]")
        with np.errstate(invalid="ignore"):  # (−inf + inf) where unbounded: not used there
            mid = np.broadcast_to(0.5 * (lo + hi), t_lo.shape)
        t_lo = np.where(bad, mid, t_lo)
        t_hi = np.where(bad, mid, t_hi)
    return t_lo, t_hi


@dataclass(frozen=True)
class StateConstraints:
    """Configurable state constraints (7); everything None means no constraint beyond (1a)-(1b).

    Attributes
    ----------
    z_floor_m : z ≥ z_floor (ENU, up).
    geofence_enu_m : ((x_min, x_max), (y_min, y_max), (z_min, z_max)) in m.
    max_tilt_rad : |φ| ≤ max_tilt and |θ| ≤ max_tilt, in (0, π/2].
    """

    z_floor_m: float | None = None
    geofence_enu_m: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None
    max_tilt_rad: float | None = None

    def __post_init__(self) -> None:
        if self.z_floor_m is not None and not _finite(self.z_floor_m):
            raise ParamsError("z_floor_m", self.z_floor_m, "a finite height in m")
        if self.max_tilt_rad is not None and not (
                _finite(self.max_tilt_rad) and 0.0 < self.max_tilt_rad <= _ANGLE_LIMIT_RAD):
            raise ParamsError("max_tilt_rad", self.max_tilt_rad, "a number in (0, π/2] rad")
        if self.geofence_enu_m is not None:
            g = self.geofence_enu_m
            ok = len(g) == 3 and all(len(a) == 2 and not math.isnan(a[0]) and not math.isnan(a[1])
                                     and a[0] < a[1] for a in g)
            if not ok:
                raise ParamsError("geofence_enu_m", g, "((x_min, x_max), (y_min, y_max), "
                                  "(z_min, z_max)) with min < max, in m")

    @property
    def is_active(self) -> bool:
        """True when any constraint is set (tightening is off otherwise)."""
        return any(v is not None for v in (self.z_floor_m, self.geofence_enu_m, self.max_tilt_rad))

    def base_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower (12,), upper (12,)) before tightening; ±inf where unconstrained."""
        lo, hi = np.full(NX, -np.inf), np.full(NX, np.inf)
        tilt = _ANGLE_LIMIT_RAD if self.max_tilt_rad is None else float(self.max_tilt_rad)
        for j in (PHI, THETA):  # (1a)-(1b); heading is continuous (erratum 9): unbounded
            lo[j], hi[j] = -tilt, tilt
        if self.geofence_enu_m is not None:
            for j, (a, b) in zip((X, Y, Z), self.geofence_enu_m, strict=True):
                lo[j], hi[j] = float(a), float(b)
        if self.z_floor_m is not None:
            lo[Z] = max(lo[Z], float(self.z_floor_m))
        if lo[Z] > hi[Z]:
            raise ParamsError("z_floor_m", self.z_floor_m, f"below the geofence top {hi[Z]} m")
        return lo, hi

    def tightened(self, margins: np.ndarray, on_empty: str = "collapse"
                  ) -> tuple[np.ndarray, np.ndarray]:
        """:func:`tighten_bounds` of :meth:`base_bounds` (H_p, 12 each)."""
        lo, hi = self.base_bounds()
        return tighten_bounds(lo, hi, margins, on_empty)


def _finite(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))
