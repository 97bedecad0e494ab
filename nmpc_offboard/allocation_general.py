"""The lower level (17)-(18) for any quadrotor layout: [U1..U4] → Ω² with the saturation priority.

:mod:`nmpc_offboard.allocation` solves the paper's "+" layout in closed form; that form rests on
rotors 1-3 and 2-4 being opposite pairs on the body axes. An X, H or asymmetric frame (PX4's
airframes) has another M, so this module does the same three priority stages for any invertible
M of (3) whose thrust row is b·(1, 1, 1, 1) (vertical rotor axes), in s = Ω² units:

1. **thrust**: Σ s = U1/b clipped to [Σ s_min, Σ s_max];
2. **roll/pitch**: with Σ s fixed, the (U2, U3) nearest (Euclidean, as in allocation.py) to the
   demand among those the rotor box allows. That set is the image under rows 2-3 of M of the slice
   {s_min ≤ s ≤ s_max, Σ s = T}, a convex polygon: its vertices are images of the slice's
   vertices, which lie on the box's edges (three coordinates at a bound, the fourth solved from
   the sum);
3. **yaw**: with U1..U3 fixed the solutions form the line s(Y) = M⁻¹[U1, U2, U3, Y]; the box
   cuts an interval of Y and the demand is clipped to it.

Pure NumPy; no exceptions on the control path (the caller checks shapes and finiteness).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

# Relative tolerance (of the largest feasible Σ Ω²) below which a demand counts as feasible; the
# same as allocation.FEASIBILITY_REL_TOL.
_REL_TOL = 1e-9


def _box_edges() -> tuple[np.ndarray, np.ndarray]:
    """The 32 edges of the rotor box: the free coordinate of each (32,), and which bound each
    other coordinate takes (32, 4; the free one's entry unused)."""
    free, at_hi = [], []
    for i in range(4):
        others = [j for j in range(4) if j != i]
        for pattern in itertools.product((False, True), repeat=3):
            row = [False] * 4
            for j, h in zip(others, pattern, strict=True):
                row[j] = h
            free.append(i)
            at_hi.append(row)
    return np.array(free), np.array(at_hi)


_FREE, _AT_HI = _box_edges()


def allocate_squared(mixer: np.ndarray, u14: Sequence[float], lo: Sequence[float],
                     hi: Sequence[float]) -> tuple[np.ndarray, bool]:
    """Ω² (4,) within [lo, hi] for the demand [U1 (N), U2 (N), U3 (N), U4 (N·m)] (finite).

    Returns (s, changed): ``changed`` is True when the demand was outside the feasible set and
    the priority (thrust, then roll/pitch, then yaw) had to give something up.
    """
    m = np.asarray(mixer, dtype=float)
    inv = np.linalg.inv(m)
    u = np.asarray(u14, dtype=float)
    s_lo, s_hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    tol = _REL_TOL * max(float(np.sum(s_hi)), 1.0)
    s = inv @ u
    if np.all(s >= s_lo - tol) and np.all(s <= s_hi + tol):
        return np.clip(s, s_lo, s_hi), False
    b = float(m[0, 0])
    # Stage 1: thrust.
    t = min(max(float(u[0]) / b, float(np.sum(s_lo))), float(np.sum(s_hi)))
    changed = abs(t - float(u[0]) / b) > tol
    # Stage 2: roll/pitch, the nearest point of the achievable polygon.
    torque_rows = m[1:3]
    corners = _slice_vertices(t, s_lo, s_hi, tol)
    polygon = _convex_hull(corners @ torque_rows.T)
    want = u[1:3]
    got = _nearest_in_polygon(polygon, want)
    if float(np.max(np.abs(got - want))) > tol * float(np.max(np.abs(torque_rows))):
        changed = True
        want = got
    # Stage 3: yaw along the remaining line of solutions.
    base = inv[:, :3] @ np.array([b * t, want[0], want[1]])
    slope = inv[:, 3]
    y_lo, y_hi = _line_interval(base, slope, s_lo, s_hi)
    if y_lo > y_hi:  # rounding: the stage-2 point is on the polygon's edge, take the middle
        y_lo = y_hi = 0.5 * (y_lo + y_hi)
    y = min(max(float(u[3]), y_lo), y_hi)
    changed = changed or abs(y - float(u[3])) > tol * float(np.max(np.abs(m[3])))
    return np.clip(base + slope * y, s_lo, s_hi), changed


def _slice_vertices(total: float, lo: np.ndarray, hi: np.ndarray, tol: float) -> np.ndarray:
    """Vertices of {lo ≤ s ≤ hi, Σ s = total} (k, 4): on each box edge parallel to axis i, the
    point whose coordinate i makes the sum (kept when within its bounds)."""
    s = np.where(_AT_HI, hi, lo)  # (32, 4): the fixed coordinates; the free one is replaced
    rows = np.arange(len(_FREE))
    s[rows, _FREE] = 0.0
    free = total - s.sum(axis=1)
    keep = (free >= lo[_FREE] - tol) & (free <= hi[_FREE] + tol)
    if not np.any(keep):  # only through rounding at the thrust limits: the nearest box corner
        return np.array([lo if total <= float(np.sum(lo)) else hi])
    s[rows, _FREE] = np.clip(free, lo[_FREE], hi[_FREE])
    return s[keep]


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Vertices (k, 2) of the convex hull, counter-clockwise (Andrew's monotone chain)."""
    pts = sorted({(float(p[0]), float(p[1])) for p in points})
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    upper: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0.0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0.0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _nearest_in_polygon(polygon: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The point of the convex polygon (vertices counter-clockwise) nearest to ``p``."""
    n = len(polygon)
    if n == 1:
        return polygon[0].copy()
    if n >= 3:
        edges = np.roll(polygon, -1, axis=0) - polygon
        rel = p - polygon
        if np.all(edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0] >= 0.0):
            return np.array(p, dtype=float)
    best, best_d = polygon[0].copy(), np.inf
    for k in range(n if n >= 3 else 1):
        a, b = polygon[k], polygon[(k + 1) % n]
        ab = b - a
        denom = float(ab @ ab)
        tau = 0.0 if denom == 0.0 else min(max(float((p - a) @ ab) / denom, 0.0), 1.0)
        q = a + tau * ab
        dist = float((p - q) @ (p - q))
        if dist < best_d:
            best, best_d = q, dist
    return best


def _line_interval(base: np.ndarray, slope: np.ndarray, lo: np.ndarray, hi: np.ndarray
                   ) -> tuple[float, float]:
    """The Y for which lo ≤ base + slope·Y ≤ hi (may be empty: first > second)."""
    y_lo, y_hi = -np.inf, np.inf
    for i in range(4):
        if slope[i] > 0.0:
            y_lo = max(y_lo, (lo[i] - base[i]) / slope[i])
            y_hi = min(y_hi, (hi[i] - base[i]) / slope[i])
        elif slope[i] < 0.0:
            y_lo = max(y_lo, (hi[i] - base[i]) / slope[i])
            y_hi = min(y_hi, (lo[i] - base[i]) / slope[i])
    return float(y_lo), float(y_hi)
