"""Exact projections of the rotor polytope {s ∈ [s_min, s_max], M s ∈ [U_lo, U_hi]} for any M.

The backward direction of Algorithm 1 (a ũ box → the rotor speeds and virtual inputs consistent
with it) needs the ranges of each s_i = Ω_i² and each U_j over that polytope. Interval
propagation alone is not exact on a linear system (intervals.py), and its closed-form projection
uses the "+" layout of (3). For another layout this module finds the ranges by enumerating the
polytope's vertices: a bounded polytope in 4-D takes the extremes of every linear function at
vertices, and each vertex is where four of its (at most 16) constraint planes meet. That is at
most 1820 4×4 solves, done in one batched NumPy call (about a millisecond), exact up to
rounding, which the ``eps`` widening covers.

Pure NumPy: used at start-up and on faults (bounds, hover checks, input envelopes), not per
control step.
"""

from __future__ import annotations

import itertools
from functools import lru_cache

import numpy as np


@lru_cache(maxsize=8)
def _subsets(n: int) -> np.ndarray:
    """All 4-element index subsets of range(n), (C(n, 4), 4)."""
    return np.array(list(itertools.combinations(range(n), 4)), dtype=int).reshape(-1, 4)


def polytope_ranges(mixer: np.ndarray, s_lo: np.ndarray, s_hi: np.ndarray, u_lo: np.ndarray,
                    u_hi: np.ndarray, eps_rel: float = 1e-12
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Ranges of s (4,) and of U = M s (4,) over {s_lo ≤ s ≤ s_hi, u_lo ≤ M s ≤ u_hi}.

    Parameters
    ----------
    mixer : M of (3), (4, 4), invertible.
    s_lo, s_hi : finite bounds on s = Ω² ((rad/s)²), 0 ≤ s_lo ≤ s_hi.
    u_lo, u_hi : bounds on [U1..U4] (N, N, N, N·m); ±inf for a free component.
    eps_rel : tolerance, relative to the largest |s_hi| (and its image), for the constraint
        check of a vertex; each returned range is widened by it so that rounding can neither
        lose a solution nor fake an empty set.

    Returns ``(s_min, s_max, u_min, u_max)`` or ``None`` when the polytope is empty.
    """
    m = np.asarray(mixer, dtype=float)
    s_lo, s_hi = np.asarray(s_lo, dtype=float), np.asarray(s_hi, dtype=float)
    u_lo, u_hi = np.asarray(u_lo, dtype=float), np.asarray(u_hi, dtype=float)
    eye = np.eye(4)
    a_rows = [eye, -eye]
    c_rows = [s_hi, -s_lo]
    for sign, bound in ((1.0, u_hi), (-1.0, -u_lo)):
        finite = np.isfinite(bound)
        a_rows.append(sign * m[finite])
        c_rows.append(bound[finite])
    a = np.vstack(a_rows)
    c = np.concatenate(c_rows)
    scale_s = max(float(np.max(np.abs(s_hi))), 1.0)
    row_scale = np.max(np.abs(a), axis=1) * scale_s  # each constraint's magnitude over the box
    subsets = _subsets(len(a))
    lhs = a[subsets]  # (k, 4, 4)
    rhs = c[subsets]  # (k, 4)
    det = np.linalg.det(lhs / np.max(np.abs(lhs), axis=2, keepdims=True))
    ok = np.abs(det) > 1e-12
    if not np.any(ok):
        return None
    verts = np.linalg.solve(lhs[ok], rhs[ok][:, :, None])[:, :, 0]
    slack = verts @ a.T - c  # ≤ 0 where satisfied
    inside = np.all(slack <= eps_rel * row_scale * 1e3, axis=1)
    if not np.any(inside):
        return None
    v = verts[inside]
    u = v @ m.T
    eps_s = eps_rel * scale_s
    eps_u = eps_rel * np.max(np.abs(m), axis=1) * scale_s * 4.0
    return (np.min(v, axis=0) - eps_s, np.max(v, axis=0) + eps_s,
            np.min(u, axis=0) - eps_u, np.max(u, axis=0) + eps_u)


def sharpen_box(mixer: np.ndarray, omega_r_coefficients: tuple[float, ...], lo: np.ndarray,
                hi: np.ndarray, eps_rel: float = 1e-12) -> tuple[np.ndarray, np.ndarray] | None:
    """Intersect a contracted [Ω1..Ω4, U1..U4, Ω_r] box (9,) with the exact projection of the
    rotor polytope; ``None`` when it is empty.

    Rotor speeds and U1..U4 get their exact ranges (:func:`polytope_ranges`); Ω_r = c · Ω is not
    a function of U1..U4, it gets the (sound) image of the sharpened rotor box. A range that
    misses the given box only through rounding keeps the given (sound) bounds.
    """
    res = polytope_ranges(mixer, np.square(lo[:4]), np.square(hi[:4]), lo[4:8], hi[4:8], eps_rel)
    if res is None:
        return None
    s_min, s_max, u_min, u_max = res
    ranges = [(float(np.sqrt(max(a, 0.0))), float(np.sqrt(max(c, 0.0))))
              for a, c in zip(s_min, s_max, strict=True)]
    ranges += [(float(a), float(c)) for a, c in zip(u_min, u_max, strict=True)]
    new_lo, new_hi = np.array(lo, dtype=float), np.array(hi, dtype=float)
    for i, (a, c) in enumerate(ranges):
        if max(lo[i], a) <= min(hi[i], c):
            new_lo[i], new_hi[i] = max(lo[i], a), min(hi[i], c)
    coef = np.asarray(omega_r_coefficients, dtype=float)
    r_lo = float(np.sum(np.where(coef > 0.0, coef * new_lo[:4], coef * new_hi[:4])))
    r_hi = float(np.sum(np.where(coef > 0.0, coef * new_hi[:4], coef * new_lo[:4])))
    r_lo, r_hi = max(lo[8], r_lo), min(hi[8], r_hi)
    if r_lo <= r_hi:
        new_lo[8], new_hi[8] = r_lo, r_hi
    return new_lo, new_hi
