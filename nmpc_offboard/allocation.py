"""The lower level (17)-(18): virtual inputs [U1..U4] → rotor speeds, with a saturation priority.

Erratum 3: (18) as printed is not an inverse. The lower level is Ω = √(M⁻¹·[U1..U4])
element-wise, with M the matrix of (3) (erratum 1). It yields real rotor speeds within bounds
exactly when Ω_min² ≤ M⁻¹U ≤ Ω_max² (DESIGN.md §5); this module decides what to do otherwise.

Priority when the demand is outside that set (lexicographic, each stage exact):

1. **thrust** U1 is kept as close as possible: clipped to [b·ΣΩ_min², b·ΣΩ_max²];
2. **roll/pitch** (U2, U3), with U1 fixed at its stage-1 value: the point of the feasible
   (U2, U3) set nearest (Euclidean) to the demand;
3. **yaw** U4, with U1..U3 fixed: clipped to the interval that is still feasible.

Yaw is given up first, thrust last. The "+" layout of (3) makes each stage closed-form: with
s = Ω², T = U1/b, R = U2/b, P = U3/b, Y = U4/d, the pair (s1, s3) depends only on A = s1 + s3
and P, and the pair (s2, s4) only on B = s2 + s4 = T − A and R; yaw is Y = B − A. So for a
given thrust, everything is a function of the single scalar A: stage 2 minimises a convex,
piecewise quadratic function of A (exactly, over its breakpoints), stage 3 clips Y. No LP.

Non-finite demands (NaN/inf) are not an exception on the control path: the allocator returns
the allocation of the hover demand [mg, 0, 0, 0] with ``saturated=True`` and
``finite_demand=False``. Wrongly shaped input is a programming error and raises ``ValueError``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from nmpc_offboard.allocation_general import allocate_squared
from nmpc_offboard.model import virtual_inputs
from nmpc_offboard.params import NUM_ROTORS, VehicleParams

COMPONENT_NAMES = ("thrust", "roll", "pitch", "yaw")  # U1, U2, U3, U4 of (3)
# Relative tolerance (of the largest feasible Σ Ω²) below which a demand counts as feasible.
FEASIBILITY_REL_TOL = 1e-9


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class AllocationResult:
    """Outcome of one lower-level allocation.

    Attributes
    ----------
    omega_rad_s : (4,) rotor speeds, always finite and within [Ω_min, Ω_max] per rotor.
    u_tilde : (5,) achieved ũ = [U1 (N), U2 (N), U3 (N), U4 (N·m), Ω_r (rad/s)], from (3).
    saturated : True when the demand was outside the feasible set (or non-finite).
    shortfall : (4,) demanded − achieved [U1..U4]; non-finite exactly where the demand was.
    finite_demand : False when the demand had NaN/inf (hover was allocated instead).
    """

    omega_rad_s: np.ndarray
    u_tilde: np.ndarray
    saturated: bool
    shortfall: np.ndarray
    finite_demand: bool = True
    given_up: tuple[str, ...] = field(default=())

    @property
    def u14(self) -> np.ndarray:
        """Achieved [U1..U4]."""
        return self.u_tilde[:4]


def mixer_inverse(params: VehicleParams) -> np.ndarray:
    """M⁻¹ of (3) in closed form (Ω² = M⁻¹ [U1..U4]); exact zeros where the layout has them."""
    if not params.is_paper_layout:
        return np.linalg.inv(params.mixer)
    qb, hb, qd = 0.25 / params.thrust_coeff_n_s2, 0.5 / params.thrust_coeff_n_s2, \
        0.25 / params.drag_coeff_nm_s2
    return np.array(
        [
            [qb, 0.0, -hb, -qd],
            [qb, hb, 0.0, qd],
            [qb, 0.0, hb, -qd],
            [qb, -hb, 0.0, qd],
        ]
    )


def _bounds_squared(params: VehicleParams, omega_min_rad_s: Sequence[float] | np.ndarray | None,
                    omega_max_rad_s: Sequence[float] | np.ndarray | None
                    ) -> tuple[list[float], list[float], np.ndarray, np.ndarray]:
    """Per-rotor bounds as Python floats (fast scalar arithmetic) and as arrays (clipping)."""
    wlo = params.omega_min_rad_s if omega_min_rad_s is None else _rotor_values(omega_min_rad_s)
    whi = params.omega_max_rad_s if omega_max_rad_s is None else _rotor_values(omega_max_rad_s)
    custom = omega_min_rad_s is not None or omega_max_rad_s is not None  # params: pre-validated
    if custom and not all(math.isfinite(a) and math.isfinite(c) and 0.0 <= a <= c
                          for a, c in zip(wlo, whi, strict=True)):
        raise ValueError(f"invalid rotor bounds: min {list(wlo)}, max {list(whi)}")
    return [v * v for v in wlo], [v * v for v in whi], np.array(wlo), np.array(whi)


def _rotor_values(values: Sequence[float] | np.ndarray) -> tuple[float, ...]:
    out = tuple(float(v) for v in np.ravel(values))
    if len(out) != NUM_ROTORS:
        raise ValueError(f"rotor bounds must have 4 values, got {len(out)}")
    return out


def allocate(
    u14: Sequence[float] | np.ndarray,
    params: VehicleParams,
    omega_min_rad_s: Sequence[float] | np.ndarray | None = None,
    omega_max_rad_s: Sequence[float] | np.ndarray | None = None,
) -> AllocationResult:
    """Rotor speeds for the virtual inputs [U1 (N), U2 (N), U3 (N), U4 (N·m)] — (17)-(18).

    ``omega_min_rad_s`` / ``omega_max_rad_s`` override the per-rotor bounds of ``params``
    (e.g. the current limits of a degraded rotor). See the module docstring for the priority.
    """
    u = np.asarray(u14, dtype=float)
    if u.shape not in ((4,), (5,)):
        raise ValueError(f"allocate expects [U1..U4] (4 values; a 5th, Ω_r, is ignored), got shape "
                         f"{u.shape}")
    u = u[:4]
    lo, hi, wlo, whi = _bounds_squared(params, omega_min_rad_s, omega_max_rad_s)
    b, d = params.thrust_coeff_n_s2, params.drag_coeff_nm_s2
    finite = all(math.isfinite(v) for v in u.tolist())
    target = u if finite else np.array([params.hover_thrust_n, 0.0, 0.0, 0.0])
    if params.is_paper_layout:
        s, changed = _allocate_squared(float(target[0]) / b, float(target[1]) / b,
                                       float(target[2]) / b, float(target[3]) / d, lo, hi)
    else:  # another layout (X, H, ...): the same priority, solved for its own M
        s, changed = allocate_squared(params.mixer, target, lo, hi)
    omega = np.minimum(np.maximum(np.sqrt(np.asarray(s)), wlo), whi)
    achieved = np.asarray(virtual_inputs(omega, params), dtype=float)
    shortfall = u - achieved[:4]
    given_up: tuple[str, ...] = ()
    if changed or not finite:
        scale = np.array([b, b, b, d]) * max(sum(hi), 1.0)
        off = ~(np.abs(shortfall) <= FEASIBILITY_REL_TOL * scale)  # NaN counts as given up
        given_up = tuple(n for n, o in zip(COMPONENT_NAMES, off, strict=True) if o)
    return AllocationResult(
        omega_rad_s=_frozen(omega),
        u_tilde=_frozen(achieved),
        saturated=bool(changed or not finite),
        shortfall=_frozen(shortfall),
        finite_demand=finite,
        given_up=given_up,
    )


def _allocate_squared(T: float, R: float, P: float, Y: float, lo: list[float], hi: list[float]
                      ) -> tuple[tuple[float, float, float, float], bool]:
    """The three priority stages in s = Ω² units; returns (s1..s4, demand changed)."""
    tol = FEASIBILITY_REL_TOL * max(sum(hi), 1.0)
    # Stage 1: thrust.
    t_lo, t_hi = sum(lo), sum(hi)
    Ts = min(max(T, t_lo), t_hi)
    changed = abs(Ts - T) > tol
    # Range of A = s1 + s3 compatible with this thrust.
    a_lo = max(lo[0] + lo[2], Ts - hi[1] - hi[3])
    a_hi = min(hi[0] + hi[2], Ts - lo[1] - lo[3])
    a_hi = max(a_hi, a_lo)
    # Stage 2: roll/pitch.
    lo_a, hi_a = _a_interval(Ts, R, P, lo, hi, a_lo, a_hi)
    if lo_a > hi_a + tol:
        changed = True
        a_star = _argmin_torque_error(Ts, R, P, lo, hi, a_lo, a_hi)
        p_lo, p_hi = _p_box(a_star, lo, hi)
        r_lo, r_hi = _r_box(Ts - a_star, lo, hi)
        P = min(max(P, p_lo), p_hi)
        R = min(max(R, r_lo), r_hi)
        lo_a, hi_a = _a_interval(Ts, R, P, lo, hi, a_lo, a_hi)
        if lo_a > hi_a:  # rounding: the stage-2 optimum itself is feasible
            lo_a = hi_a = a_star
    elif lo_a > hi_a:
        lo_a = hi_a = 0.5 * (lo_a + hi_a)
    # Stage 3: yaw, Y = B − A = T − 2A over the remaining A interval.
    y_lo, y_hi = Ts - 2.0 * hi_a, Ts - 2.0 * lo_a
    Ys = min(max(Y, y_lo), y_hi)
    changed = changed or abs(Ys - Y) > tol
    A = 0.5 * (Ts - Ys)
    B = Ts - A
    s = ((A - P) * 0.5, (B + R) * 0.5, (A + P) * 0.5, (B - R) * 0.5)
    s = tuple(min(max(s[i], lo[i]), hi[i]) for i in range(NUM_ROTORS))
    return s, changed  # type: ignore[return-value]


def _p_box(A: float, lo: list[float], hi: list[float]) -> tuple[float, float]:
    """Feasible P = s3 − s1 given A = s1 + s3 (s1 = (A−P)/2, s3 = (A+P)/2 within bounds)."""
    return max(A - 2.0 * hi[0], 2.0 * lo[2] - A), min(A - 2.0 * lo[0], 2.0 * hi[2] - A)


def _r_box(B: float, lo: list[float], hi: list[float]) -> tuple[float, float]:
    """Feasible R = s2 − s4 given B = s2 + s4."""
    return max(2.0 * lo[1] - B, B - 2.0 * hi[3]), min(2.0 * hi[1] - B, B - 2.0 * lo[3])


def _a_interval(T: float, R: float, P: float, lo: list[float], hi: list[float], a_lo: float,
                a_hi: float) -> tuple[float, float]:
    """Values of A for which (T, R, P) is feasible (may be empty: first > second)."""
    lower = max(a_lo, 2.0 * lo[2] - P, P + 2.0 * lo[0],
                T - 2.0 * hi[1] + R, T - R - 2.0 * hi[3])
    upper = min(a_hi, P + 2.0 * hi[0], 2.0 * hi[2] - P,
                T - 2.0 * lo[1] + R, T - R - 2.0 * lo[3])
    return lower, upper


def _torque_error(A: float, T: float, R: float, P: float, lo: list[float], hi: list[float]
                  ) -> float:
    p_lo, p_hi = _p_box(A, lo, hi)
    r_lo, r_hi = _r_box(T - A, lo, hi)
    ep = max(p_lo - P, 0.0, P - p_hi)
    er = max(r_lo - R, 0.0, R - r_hi)
    return ep * ep + er * er


def _argmin_torque_error(T: float, R: float, P: float, lo: list[float], hi: list[float],
                         a_lo: float, a_hi: float) -> float:
    """Exact minimiser over [a_lo, a_hi] of the convex, piecewise quadratic torque error.

    Between consecutive breakpoints (where a box edge changes slope or crosses the demand)
    the error is one quadratic, so its minimum is at an end or at the vertex fitted through
    three points of the segment.
    """
    cand = [
        lo[2] + hi[0], lo[0] + hi[2], P + 2.0 * hi[0], 2.0 * lo[2] - P, P + 2.0 * lo[0],
        2.0 * hi[2] - P,
        T - lo[1] - hi[3], T - hi[1] - lo[3], T - 2.0 * lo[1] + R, T - 2.0 * hi[1] + R,
        T - R - 2.0 * hi[3], T - R - 2.0 * lo[3],
    ]
    pts = sorted({a_lo, a_hi, *(c for c in cand if a_lo < c < a_hi)})
    best_a, best_g = a_lo, _torque_error(a_lo, T, R, P, lo, hi)
    for left, right in itertools.pairwise(pts):
        h = right - left
        g_a = _torque_error(left, T, R, P, lo, hi)
        g_m = _torque_error(left + 0.5 * h, T, R, P, lo, hi)
        g_c = _torque_error(right, T, R, P, lo, hi)
        for a, g in ((left, g_a), (right, g_c)):
            if g < best_g:
                best_a, best_g = a, g
        curv = g_a - 2.0 * g_m + g_c
        if curv > 0.0:
            tau = -(4.0 * g_m - 3.0 * g_a - g_c) * h / (4.0 * curv)
            if 0.0 < tau < h:
                a = left + tau
                g = _torque_error(a, T, R, P, lo, hi)
                if g < best_g:
                    best_a, best_g = a, g
    return best_a


def hover_allocation(params: VehicleParams) -> AllocationResult:
    """The allocation of the hover demand [mg, 0, 0, 0] (the safe fallback command)."""
    return allocate([params.hover_thrust_n, 0.0, 0.0, 0.0], params)

