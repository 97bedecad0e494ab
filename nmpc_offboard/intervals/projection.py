"""The exact backward projection of a virtual-input box for the paper's "+" layout, in closed form.

Interval propagation through (3) alone is not exact on a linear system: codac's contraction
leaves a hull wider than the set of rotor speeds that really produce the ũ box. For the "+"
layout the rotors pair up — (1, 3) on the pitch axis, (2, 4) on the roll axis — and the exact
ranges follow from two nested 2-D polygons (sums and differences of Ω² in each pair, coupled
through thrust and yaw). :mod:`nmpc_offboard.intervals.polytope` does the same for any layout by
vertex enumeration, at a higher cost.
"""

from __future__ import annotations

import numpy as np

from nmpc_offboard.params import VehicleParams

ROUND_REL = 1e-12  # outward inflation of the analytic projection (floating-point rounding)


def _x_range(xl: float, xh: float, yl: float, yh: float, sl: float, sh: float, dl: float,
             dh: float) -> tuple[float, float]:
    """Exact projection on x of {x ∈ [xl,xh], y ∈ [yl,yh], x+y ∈ [sl,sh], y−x ∈ [dl,dh]}.

    x is feasible iff the three intervals for y (its box, sum, difference) meet; in 1-D that is
    pairwise, which gives six linear bounds on x.
    """
    lo = max(xl, sl - yh, yl - dh, 0.5 * (sl - dh))
    hi = min(xh, sh - yl, yh - dl, 0.5 * (sh - dl))
    if yl > yh or sl > sh or dl > dh:
        return np.inf, -np.inf
    return lo, hi


def _polygon(xl: float, xh: float, yl: float, yh: float, sl: float, sh: float, dl: float,
             dh: float, eps: float) -> tuple[tuple[float, float], ...]:
    """Exact ranges of x, y, x+y, y−x over the polygon of :func:`_x_range`, each widened by
    ``eps`` so that floating-point rounding can neither lose a solution nor fake an empty set."""
    x = _x_range(xl, xh, yl, yh, sl, sh, dl, dh)
    y = _x_range(yl, yh, xl, xh, sl, sh, -dh, -dl)
    # (s, d) coordinates: x = (s−d)/2, y = (s+d)/2.
    s = _x_range(sl, sh, dl, dh, 2 * yl, 2 * yh, -2 * xh, -2 * xl)
    d = _x_range(dl, dh, sl, sh, 2 * yl, 2 * yh, 2 * xl, 2 * xh)
    return tuple((r[0] - eps, r[1] + eps) for r in (x, y, s, d))


def sharpen_plus_box(params: VehicleParams, lo: np.ndarray, hi: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray] | None:
    """Intersect a contracted [Ω, ũ] box with the exact projection of the linear part of (3)
    (the paper's "+" layout); None when the projection is empty."""
    b, d = params.thrust_coeff_n_s2, params.drag_coeff_nm_s2
    sl, sh = lo[:4] ** 2, hi[:4] ** 2  # lo >= 0 after contraction with Ω_min >= 0
    scale = np.array([b, b, b, d])
    tl, rl, pl, yl = lo[4:8] / scale
    th, rh, ph, yh = hi[4:8] / scale
    inf = np.inf
    eps = ROUND_REL * max(float(np.max(sh)), 1.0)
    # Pair (s1, s3): sum A, difference P = s3 − s1; pair (s4, s2): sum B, difference R = s2 − s4.
    a_rng = _polygon(sl[0], sh[0], sl[2], sh[2], -inf, inf, pl, ph, eps)[2]
    b_rng = _polygon(sl[3], sh[3], sl[1], sh[1], -inf, inf, rl, rh, eps)[2]
    # Coupling: T = A + B, Y = B − A.
    a_c, b_c, t_c, y_c = _polygon(a_rng[0], a_rng[1], b_rng[0], b_rng[1], tl, th, yl, yh, eps)
    s1, s3, _, p_c = _polygon(sl[0], sh[0], sl[2], sh[2], a_c[0], a_c[1], pl, ph, eps)
    s4, s2, _, r_c = _polygon(sl[3], sh[3], sl[1], sh[1], b_c[0], b_c[1], rl, rh, eps)
    ranges = [(float(np.sqrt(max(a, 0.0))), float(np.sqrt(max(c, 0.0)))) for a, c in
              (s1, s2, s3, s4)]
    ranges += [(a * k, c * k) for (a, c), k in zip((t_c, r_c, p_c, y_c), scale, strict=True)]
    if any(a > c for a, c in [s1, s2, s3, s4, t_c, r_c, p_c, y_c, a_c, b_c]):
        return None
    new_lo, new_hi = lo.copy(), hi.copy()
    for i, (a, c) in enumerate(ranges):
        if max(lo[i], a) <= min(hi[i], c):  # otherwise rounding: keep codac's (sound) bounds
            new_lo[i], new_hi[i] = max(lo[i], a), min(hi[i], c)
    r_lo, r_hi = _omega_r_range(new_lo, new_hi, scale)
    r_lo, r_hi = max(lo[8], r_lo), min(hi[8], r_hi)
    if r_lo <= r_hi:  # otherwise rounding: keep codac's
        new_lo[8], new_hi[8] = r_lo, r_hi
    return new_lo, new_hi


def _omega_r_range(lo: np.ndarray, hi: np.ndarray, scale: np.ndarray) -> tuple[float, float]:
    """An outer range of Ω_r over a [Ω, U] box (sound, usually much tighter than the image of
    the rotor hull when the torques are small).

    Ω_r = (Ω2 − Ω1) + (Ω4 − Ω3) = (s2 − s1)/(Ω1 + Ω2) + (s4 − s3)/(Ω3 + Ω4) with s = Ω², and
    by (3) s2 − s1 = (R + P + Y)/2, s4 − s3 = (Y − R − P)/2 (R = U2/b, P = U3/b, Y = U4/d): the
    torque box bounds the numerators, the rotor box the denominators.
    """
    wl, wh = lo[:4], hi[:4]
    out_lo = -wh[0] + wl[1] - wh[2] + wl[3]  # image of the rotor box
    out_hi = -wl[0] + wh[1] - wl[2] + wh[3]
    rl, pl, yl = lo[5:8] / scale[1:]
    rh, ph, yh = hi[5:8] / scale[1:]
    num = [(0.5 * (rl + pl + yl), 0.5 * (rh + ph + yh)), (0.5 * (yl - rh - ph), 0.5 * (yh - rl - pl))]
    den = [(wl[0] + wl[1], wh[0] + wh[1]), (wl[2] + wl[3], wh[2] + wh[3])]
    if min(den[0][0], den[1][0]) <= 0.0 or not all(np.isfinite(np.ravel(num))):
        return out_lo, out_hi
    t_lo = t_hi = 0.0
    for (n_lo, n_hi), (d_lo, d_hi) in zip(num, den, strict=True):
        q = (n_lo / d_lo, n_lo / d_hi, n_hi / d_lo, n_hi / d_hi)
        t_lo, t_hi = t_lo + min(q), t_hi + max(q)
    eps = ROUND_REL * 1e3 * max(abs(t_lo), abs(t_hi), 1.0)
    return max(out_lo, t_lo - eps), min(out_hi, t_hi + eps)
