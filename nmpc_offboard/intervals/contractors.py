"""Constraint satisfaction of the virtual inputs (Algorithm 1) with codac 2 contractors.

The constraint set C of Algorithm 1 is (3): ũ = [U1..U4, Ω_r] as a function of the rotor speeds
Ω within their bounds (4). Per step i = 0..H_p−1 of the horizon (the inputs ũ(k+i|k), erratum 4)
the domain is the 9-vector [Ω1..Ω4, U1..U4, Ω_r]; one :class:`codac.CtcInverse` of the rows of
(3) plus the redundant rows Ω_i² = (M⁻¹U)_i (DESIGN.md §5) contracts it. Erratum 5: the domains
are signed, not [0, x_max].

- **Forward** (rotor box → ũ box): each row of (3) is monotone in each Ω_i² and uses each Ω_i
  once, so the contractor's interval image is the exact hull (tested against the rotor-box
  vertices).
- **Backward** (ũ box → rotor boxes): interval propagation on a linear system is not exact in
  general, even with the redundant rows (measured: up to 5 % of Ω_max too wide). So the codac
  result is intersected with the exact projection of the polytope {Ω² ∈ box, M·Ω² ∈ U box}:
  the "+" layout splits it into two planar polygons (rotors 1-3 and 2-4) coupled by one more
  planar polygon (their sums), each a box cut by a 45°-rotated box, whose projections are
  closed-form. The Ω_r bound in that direction is sound but not claimed tight (Ω_r is not a
  function of U1..U4): the tighter of the rotor-hull image and (Ω2²−Ω1²)/(Ω1+Ω2) + (Ω4²−Ω3²)/
  (Ω3+Ω4) evaluated over the boxes. Another layout (X, H, asymmetric: ``params.is_paper_layout``
  false) has the rows of its own M and the exact projection of :mod:`nmpc_offboard.intervals.polytope`.

Rotor bounds may differ per step (a fault from step k changes only the steps ≥ k). The exact
feasible set of [U1..U4] (not only its bounding box) is :func:`feasible_polytope`, 8 linear
inequalities for the NMPC. :func:`check_demand` says which reference components (thrust, roll,
pitch, yaw, in that priority) have to be given up for a demanded trim.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nmpc_offboard.allocation import COMPONENT_NAMES, allocate, mixer_inverse
from nmpc_offboard.errors import InfeasibleError
from nmpc_offboard.intervals.codac_env import cd, codac_rounding
from nmpc_offboard.intervals.polytope import sharpen_box
from nmpc_offboard.intervals.projection import ROUND_REL, sharpen_plus_box
from nmpc_offboard.model import NU_VIRTUAL, VIRTUAL_INPUT_NAMES
from nmpc_offboard.params import NUM_ROTORS, VehicleParams, check_fault

_NDOM = NUM_ROTORS + NU_VIRTUAL  # [Ω1..Ω4, U1..U4, Ω_r]


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _ro_bool(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=bool)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class VirtualInputBoxes:
    """Contracted boxes over a horizon; row i is the input step ũ(k+i|k).

    Attributes
    ----------
    u_lo, u_hi : (H_p, 5) bounds of [U1 (N), U2 (N), U3 (N), U4 (N·m), Ω_r (rad/s)].
    omega_lo, omega_hi : (H_p, 4) contracted rotor-speed bounds (rad/s).
    empty : (H_p,) True where no rotor speeds satisfy the constraints (boxes are NaN there).
    contract_ms : wall time of the contraction, when a clock was given.
    """

    u_lo: np.ndarray
    u_hi: np.ndarray
    omega_lo: np.ndarray
    omega_hi: np.ndarray
    empty: np.ndarray
    contract_ms: float | None = None

    @property
    def horizon(self) -> int:
        return int(self.u_lo.shape[0])

    @property
    def any_empty(self) -> bool:
        return bool(np.any(self.empty))

    def step_dict(self, i: int) -> dict[str, Any]:
        """Step ``i`` as plain data: ``{"U1": [lo, hi], ..., "Omega_r": [lo, hi], "rotor": ...}``."""
        out: dict[str, Any] = {name: [float(self.u_lo[i, j]), float(self.u_hi[i, j])]
                               for j, name in enumerate(VIRTUAL_INPUT_NAMES)}
        out["rotor_lo"] = [float(v) for v in self.omega_lo[i]]
        out["rotor_hi"] = [float(v) for v in self.omega_hi[i]]
        out["empty"] = bool(self.empty[i])
        return out


@dataclass(frozen=True)
class FeasiblePolytope:
    """The exact feasible set of [U1..U4]: ``A @ u <= b`` ⟺ Ω_min² ≤ M⁻¹u ≤ Ω_max².

    Rows 0..3: (M⁻¹u)_i ≤ Ω_max,i²; rows 4..7: −(M⁻¹u)_i ≤ −Ω_min,i². Raw units (entries of
    order 1/b); :meth:`normalised` scales each row to unit ∞-norm for solvers.
    """

    A: np.ndarray  # (8, 4)
    b: np.ndarray  # (8,)

    def residual(self, u14: Sequence[float] | np.ndarray) -> np.ndarray:
        """``A u − b`` (≤ 0 where satisfied)."""
        return self.A @ np.asarray(u14, dtype=float) - self.b

    def contains(self, u14: Sequence[float] | np.ndarray,
                 rel_tol: float = 1e-9) -> bool:
        scale = max(float(np.max(np.abs(self.b[:NUM_ROTORS]))), 1.0)
        r = self.residual(u14)
        return bool(np.all(np.isfinite(r)) and np.all(r <= rel_tol * scale))

    def normalised(self) -> FeasiblePolytope:
        n = np.max(np.abs(self.A), axis=1)
        return FeasiblePolytope(_ro(self.A / n[:, None]), _ro(self.b / n))


@dataclass(frozen=True)
class DemandCheck:
    """Whether a demanded [U1..U4] (e.g. a hover/trim) is feasible, and what to give up.

    ``given_up`` lists the components (``"thrust"``, ``"roll"``, ``"pitch"``, ``"yaw"``) that the
    priority allocation (thrust, then roll/pitch, then yaw) cannot keep at their demanded value;
    ``achievable_u14`` is what it gets instead.
    """

    feasible: bool
    kept: tuple[str, ...]
    given_up: tuple[str, ...]
    demand_u14: np.ndarray
    achievable_u14: np.ndarray
    shortfall: np.ndarray


class VirtualInputContractor:
    """The codac contractor of (3) + redundant rows for one vehicle (b, d); build once, reuse."""

    def __init__(self, params: VehicleParams):
        self.params = params
        b, d = params.thrust_coeff_n_s2, params.drag_coeff_nm_s2
        with codac_rounding():  # codac's arithmetic needs its rounding mode (codac_env.py)
            v = cd.VectorVar(_NDOM)
            w = [v[i] for i in range(NUM_ROTORS)]
            u = [v[NUM_ROTORS + j] for j in range(NU_VIRTUAL)]
            s = [cd.sqr(wi) for wi in w]
            rows = [
                b * (s[0] + s[1] + s[2] + s[3]) - u[0],  # (3) U1
                b * (s[1] - s[3]) - u[1],  # (3) U2
                b * (s[2] - s[0]) - u[2],  # (3) U3
                d * (-s[0] + s[1] - s[2] + s[3]) - u[3],  # (3) U4
                -w[0] + w[1] - w[2] + w[3] - u[4],  # (3) Ω_r
            ]
            # Redundant rows Ω_i² = (M⁻¹U)_i, written with divisions by the exact doubles 4b, 2b,
            # 4d so that codac's outward rounding encloses the real M⁻¹ (a rounded M⁻¹ matrix
            # would contradict the rows above by 1e-16 and empty degenerate boxes).
            t, r, p, y = u[0] / (4.0 * b), u[1] / (2.0 * b), u[2] / (2.0 * b), u[3] / (4.0 * d)
            rows += [s[0] - (t - p - y), s[1] - (t + r + y), s[2] - (t + p - y), s[3] - (t - r + y)]
            self._paper_layout = params.is_paper_layout
            if not self._paper_layout:  # another layout: its own M and Ω_r; backward is exact
                rows = _layout_rows(params, w, s, u)  # through polytope.sharpen_box
            self._f = cd.AnalyticFunction([v], cd.vec(*rows))  # 9 outputs: below codac's limit of 10
            # One HC4 pass suffices: forward it is already the exact hull, backward the exact
            # projection below finishes the job (a CtcFixpoint only doubled the time). No
            # centered form: each variable occurs once per row, so it cannot help, and it costs
            # 2.7x the time (measured).
            self._ctc = cd.CtcInverse(self._f, cd.IntervalVector([[0.0, 0.0]] * len(rows)), False)

    def contract_step(self, omega_lo: Sequence[float], omega_hi: Sequence[float],
                      u_lo: Sequence[float] | None = None, u_hi: Sequence[float] | None = None
                      ) -> tuple[np.ndarray, np.ndarray] | None:
        """One step: contract [Ω, ũ]; returns (lo (9,), hi (9,)) or None when empty."""
        ul = [-np.inf] * NU_VIRTUAL if u_lo is None else [float(x) for x in u_lo]
        uh = [np.inf] * NU_VIRTUAL if u_hi is None else [float(x) for x in u_hi]
        wl, wh = [float(x) for x in omega_lo], [float(x) for x in omega_hi]
        if len(wl) != NUM_ROTORS or len(wh) != NUM_ROTORS or len(ul) != NU_VIRTUAL \
                or len(uh) != NU_VIRTUAL:
            raise ValueError("expected 4 rotor bounds and 5 virtual-input bounds per side")
        if not all(math.isfinite(a) and math.isfinite(c) and 0.0 <= a <= c
                   for a, c in zip(wl, wh, strict=True)):
            raise ValueError(f"invalid rotor bounds: min {wl}, max {wh} (need 0 <= min <= max)")
        if any(math.isnan(x) for x in ul + uh):
            raise ValueError(f"NaN in the virtual-input box [{ul}, {uh}]")
        if any(lo > hi for lo, hi in zip(ul, uh, strict=True)):
            return None
        if u_lo is not None or u_hi is not None:
            # A ũ box computed in floating point (a point box above all) may exclude its own
            # exact preimage by a rounding error: widen it by 1e-12 of each full scale.
            b, d = self.params.thrust_coeff_n_s2, self.params.drag_coeff_nm_s2
            full = max(sum(w * w for w in wh), 1.0)
            slack = [ROUND_REL * k for k in (b * full, b * full, b * full, d * full, sum(wh))]
            ul = [x - e for x, e in zip(ul, slack, strict=True)]
            uh = [x + e for x, e in zip(uh, slack, strict=True)]
        with codac_rounding():
            box = cd.IntervalVector([[a, c] for a, c in zip(wl + ul, wh + uh, strict=True)])
            self._ctc.contract(box)
            if box.is_empty():
                return None
            lo = np.array(box.lb(), dtype=float).reshape(_NDOM)
            hi = np.array(box.ub(), dtype=float).reshape(_NDOM)
        if u_lo is None and u_hi is None:
            return lo, hi  # forward: the interval image is already the exact hull
        if not self._paper_layout:
            return sharpen_box(self.params.mixer, self.params.omega_r_coefficients, lo, hi)
        return sharpen_plus_box(self.params, lo, hi)


_CONTRACTORS: dict[tuple[float, float, bytes], VirtualInputContractor] = {}


def contractor_for(params: VehicleParams) -> VirtualInputContractor:
    """A cached contractor for these (b, d) and layout (building one costs about a millisecond)."""
    key = (params.thrust_coeff_n_s2, params.drag_coeff_nm_s2, params.mixer.tobytes())
    ctc = _CONTRACTORS.get(key)
    if ctc is None:
        ctc = _CONTRACTORS[key] = VirtualInputContractor(params)
    return ctc


def rotor_bounds_over_horizon(
    params: VehicleParams,
    horizon: int,
    faults: Sequence[tuple[int, int, float]] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """Per-step rotor bounds (H_p, 4) min and max; a fault ``(step, rotor, fraction)`` keeps
    ``fraction`` of rotor's Ω_max from input step ``step`` (0-based) on; earlier steps keep it."""
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    lo = np.tile(params.omega_min, (horizon, 1))
    hi = np.tile(params.omega_max, (horizon, 1))
    for step, rotor, fraction in faults:
        check_fault(rotor, fraction)
        if not 0 <= step:
            raise ValueError(f"fault step must be >= 0, got {step}")
        hi[step:, rotor - 1] *= fraction
        lo[step:, rotor - 1] = np.minimum(lo[step:, rotor - 1], hi[step:, rotor - 1])
    return lo, hi


def contract_virtual_inputs(
    params: VehicleParams,
    horizon: int = 10,
    omega_lo: np.ndarray | None = None,
    omega_hi: np.ndarray | None = None,
    u_lo: np.ndarray | None = None,
    u_hi: np.ndarray | None = None,
    clock: Callable[[], float] | None = None,
) -> VirtualInputBoxes:
    """Algorithm 1 over the horizon: per-step boxes of ũ (and contracted rotor boxes).

    Parameters
    ----------
    omega_lo, omega_hi : rotor bounds, (4,) for every step or (H_p, 4) per step (rad/s);
        default: those of ``params``.
    u_lo, u_hi : optional ũ domains (5,) or (H_p, 5) (the backward direction); default ℝ⁵.
    clock : a monotonic clock in seconds (e.g. ``time.perf_counter``) to fill ``contract_ms``.
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    t0 = clock() if clock is not None else 0.0
    wl = _per_step(params.omega_min if omega_lo is None else omega_lo, horizon, NUM_ROTORS)
    wh = _per_step(params.omega_max if omega_hi is None else omega_hi, horizon, NUM_ROTORS)
    ul = None if u_lo is None else _per_step(u_lo, horizon, NU_VIRTUAL)
    uh = None if u_hi is None else _per_step(u_hi, horizon, NU_VIRTUAL)
    if ul is not None and uh is None:
        uh = np.full((horizon, NU_VIRTUAL), np.inf)
    if uh is not None and ul is None:
        ul = np.full((horizon, NU_VIRTUAL), -np.inf)
    ctc = contractor_for(params)
    lo = np.full((horizon, _NDOM), np.nan)
    hi = np.full((horizon, _NDOM), np.nan)
    empty = np.zeros(horizon, dtype=bool)
    memo: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray] | None] = {}
    for i in range(horizon):
        key = tuple(wl[i]) + tuple(wh[i]) + (() if ul is None else tuple(ul[i]) + tuple(uh[i]))
        if key not in memo:  # identical steps (no fault in between) are contracted once
            memo[key] = ctc.contract_step(wl[i], wh[i], None if ul is None else ul[i],
                                          None if uh is None else uh[i])
        res = memo[key]
        if res is None:
            empty[i] = True
        else:
            lo[i], hi[i] = res
    ms = (clock() - t0) * 1e3 if clock is not None else None
    return VirtualInputBoxes(
        u_lo=_ro(lo[:, NUM_ROTORS:]), u_hi=_ro(hi[:, NUM_ROTORS:]),
        omega_lo=_ro(lo[:, :NUM_ROTORS]), omega_hi=_ro(hi[:, :NUM_ROTORS]),
        empty=_ro_bool(empty), contract_ms=ms,
    )


def rotor_boxes_for(params: VehicleParams, u_lo: Sequence[float], u_hi: Sequence[float],
                    omega_lo: Sequence[float] | None = None,
                    omega_hi: Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Backward, one step: the rotor-speed hull consistent with a ũ box (5 values each; use
    ±inf to leave a component free). Raises :class:`InfeasibleError` when none exists."""
    wl = params.omega_min if omega_lo is None else np.asarray(omega_lo, dtype=float)
    wh = params.omega_max if omega_hi is None else np.asarray(omega_hi, dtype=float)
    res = contractor_for(params).contract_step(wl, wh, u_lo, u_hi)
    if res is None:
        raise InfeasibleError(f"no rotor speeds within [{wl.tolist()}, {wh.tolist()}] rad/s "
                              f"produce virtual inputs in [{list(u_lo)}, {list(u_hi)}]")
    return res[0][:NUM_ROTORS], res[1][:NUM_ROTORS]


def feasible_polytope(params: VehicleParams, omega_lo: Sequence[float] | None = None,
                      omega_hi: Sequence[float] | None = None) -> FeasiblePolytope:
    """The exact feasible set of [U1..U4] as 8 inequalities ``A u <= b`` (DESIGN.md §5)."""
    wl = params.omega_min if omega_lo is None else np.asarray(omega_lo, dtype=float)
    wh = params.omega_max if omega_hi is None else np.asarray(omega_hi, dtype=float)
    mi = mixer_inverse(params)
    return FeasiblePolytope(_ro(np.vstack([mi, -mi])), _ro(np.concatenate([wh**2, -(wl**2)])))


def polytope_rhs_over_horizon(omega_lo: np.ndarray, omega_hi: np.ndarray) -> np.ndarray:
    """The right-hand sides b (H_p, 8) of :func:`feasible_polytope` for per-step rotor bounds
    (A does not change with the bounds, so an NMPC can keep A and take b as a parameter)."""
    return np.hstack([np.asarray(omega_hi, dtype=float) ** 2, -np.asarray(omega_lo, dtype=float) ** 2])


def is_feasible(u14: Sequence[float] | np.ndarray, params: VehicleParams,
                omega_lo: Sequence[float] | None = None, omega_hi: Sequence[float] | None = None,
                rel_tol: float = 1e-9) -> bool:
    """Can rotor speeds within bounds produce exactly [U1..U4]? (False for non-finite input.)"""
    return feasible_polytope(params, omega_lo, omega_hi).contains(u14, rel_tol)


def check_demand(u14: Sequence[float] | np.ndarray, params: VehicleParams,
                 omega_lo: Sequence[float] | None = None,
                 omega_hi: Sequence[float] | None = None) -> DemandCheck:
    """Feasibility of a demanded [U1..U4], and the components the priority has to give up.

    ``feasible`` comes from the contractor on the point box (exact for a point, and sound:
    codac rounds outward); ``given_up``/``achievable_u14`` from the priority allocation. The two
    agree except for demands within the allocator's relative tolerance (1e-9) of the boundary.
    """
    demand = np.asarray(u14, dtype=float)[:4]
    wl = params.omega_min if omega_lo is None else np.asarray(omega_lo, dtype=float)
    wh = params.omega_max if omega_hi is None else np.asarray(omega_hi, dtype=float)
    point = np.concatenate([demand, [-np.inf]])
    upper = np.concatenate([demand, [np.inf]])
    finite = bool(np.all(np.isfinite(demand)))
    res = contractor_for(params).contract_step(wl, wh, point, upper) if finite else None
    alloc = allocate(demand, params, wl, wh)
    given_up = alloc.given_up
    return DemandCheck(
        feasible=res is not None,
        kept=tuple(n for n in COMPONENT_NAMES if n not in given_up),
        given_up=given_up,
        demand_u14=_ro(demand),
        achievable_u14=_ro(alloc.u14),
        shortfall=_ro(alloc.shortfall),
    )


def check_hover(params: VehicleParams, omega_lo: Sequence[float] | None = None,
                omega_hi: Sequence[float] | None = None) -> DemandCheck:
    """:func:`check_demand` for the hover trim U1 = mg, U2 = U3 = U4 = 0."""
    return check_demand([params.hover_thrust_n, 0.0, 0.0, 0.0], params, omega_lo, omega_hi)



def max_torque_free_thrust_n(params: VehicleParams, hold_yaw: bool = True) -> float:
    """The largest collective thrust U1 the rotor bounds allow with zero roll and pitch torque
    (and zero yaw torque with ``hold_yaw``): the climb authority a degraded rotor leaves.

    The contractor's backward projection is exact (:mod:`~nmpc_offboard.intervals.projection`,
    :mod:`~nmpc_offboard.intervals.polytope`), so this is the true maximum (0 when not even zero
    torque is feasible). With a rotor at 70 % of 400 rad/s: 1.54 × the
    weight holding yaw, 2.34 × giving yaw up (3.14 × healthy).
    """
    inf = math.inf
    u_lo = [0.0, 0.0, 0.0, 0.0 if hold_yaw else -inf, -inf]
    u_hi = [inf, 0.0, 0.0, 0.0 if hold_yaw else inf, inf]
    res = contractor_for(params).contract_step(params.omega_min, params.omega_max, u_lo, u_hi)
    return 0.0 if res is None else max(0.0, float(res[1][NUM_ROTORS]))

def _layout_rows(params: VehicleParams, w: list[Any], s: list[Any], u: list[Any]) -> list[Any]:
    """The rows of (3) for any layout: U_j = Σ_i M_ji Ω_i², Ω_r = c · Ω (forward they give the
    exact hull, as for the "+" layout: each Ω_i occurs once per row, monotone)."""
    m, c = params.mixer, params.omega_r_coefficients
    rows = [sum((float(m[j, i]) * s[i] for i in range(1, NUM_ROTORS)), float(m[j, 0]) * s[0])
            - u[j] for j in range(4)]
    rows.append(sum((c[i] * w[i] for i in range(1, NUM_ROTORS)), c[0] * w[0]) - u[4])
    return rows


def _per_step(a: Any, horizon: int, n: int) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.shape == (n,):
        return np.tile(arr, (horizon, 1))
    if arr.shape != (horizon, n):
        raise ValueError(f"expected shape ({n},) or ({horizon}, {n}), got {arr.shape}")
    return arr
