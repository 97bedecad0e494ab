"""Algorithm 1: sound and tight boxes, exact backward hull, faults, polytope, demand check."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from nmpc_offboard.allocation import allocate
from nmpc_offboard.errors import InfeasibleError
from nmpc_offboard.intervals.contractors import (
    check_demand,
    check_hover,
    contract_virtual_inputs,
    feasible_polytope,
    is_feasible,
    polytope_rhs_over_horizon,
    rotor_bounds_over_horizon,
    rotor_boxes_for,
)
from nmpc_offboard.model import virtual_inputs
from nmpc_offboard.params import VehicleParams

P = VehicleParams()
INF = np.inf


def _vertex_extremes(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """True extremes of ũ over a rotor box: (3) is monotone in each Ω_i, so they are at vertices."""
    verts = np.array([virtual_inputs(np.where(c, hi, lo), P)
                      for c in itertools.product([0, 1], repeat=4)])
    return verts.min(axis=0), verts.max(axis=0)


rotor_box = st.lists(st.tuples(st.floats(0.0, 500.0), st.floats(0.0, 500.0)), min_size=4,
                     max_size=4).map(lambda pairs: (np.array([min(p) for p in pairs]),
                                                    np.array([max(p) for p in pairs])))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(box=rotor_box, t=st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4))
def test_forward_boxes_are_sound(box, t):
    lo, hi = box
    boxes = contract_virtual_inputs(P, 1, lo, hi)
    u = virtual_inputs(np.clip(lo + np.asarray(t) * (hi - lo), lo, hi), P)  # rounding: stay in
    # NumPy's own rounding of (3) may differ from the real value by an ulp; codac's box
    # encloses the real value (outward rounding), so compare with a 1e-12 relative slack.
    tol = 1e-12 * np.maximum(np.abs(boxes.u_lo[0]), np.abs(boxes.u_hi[0]))
    assert np.all(boxes.u_lo[0] - tol <= u) and np.all(u <= boxes.u_hi[0] + tol)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(box=rotor_box)
def test_forward_boxes_are_tight(box):
    lo, hi = box
    boxes = contract_virtual_inputs(P, 1, lo, hi)
    true_lo, true_hi = _vertex_extremes(lo, hi)
    scale = np.maximum(np.abs(true_lo), np.abs(true_hi)) + 1e-300
    assert np.all(np.abs(boxes.u_lo[0] - true_lo) <= 1e-6 * scale + 1e-12)
    assert np.all(np.abs(boxes.u_hi[0] - true_hi) <= 1e-6 * scale + 1e-12)


def test_default_boxes_are_the_known_values():
    boxes = contract_virtual_inputs(P, 10)
    b, d, w2 = P.thrust_coeff_n_s2, P.drag_coeff_nm_s2, 400.0**2
    np.testing.assert_allclose(boxes.u_hi, np.tile([4 * b * w2, b * w2, b * w2, 2 * d * w2, 800.0],
                                                   (10, 1)), rtol=1e-9)
    np.testing.assert_allclose(boxes.u_lo[:, 1:], -boxes.u_hi[:, 1:], rtol=1e-9)
    assert np.all(boxes.u_lo[:, 0] == 0.0) and not boxes.any_empty


def test_fault_changes_exactly_the_later_steps_and_affected_bounds():
    lo, hi = rotor_bounds_over_horizon(P, 8, faults=[(3, 2, 0.5)])
    base = contract_virtual_inputs(P, 8)
    faulty = contract_virtual_inputs(P, 8, lo, hi)
    np.testing.assert_array_equal(faulty.u_lo[:3], base.u_lo[:3])
    np.testing.assert_array_equal(faulty.u_hi[:3], base.u_hi[:3])
    b, d, w2, f2 = P.thrust_coeff_n_s2, P.drag_coeff_nm_s2, 400.0**2, 200.0**2
    # Rotor 2 (left, CW) enters U1, +U2, +U4 and +Ω_r: only those upper bounds shrink.
    expected_hi = [b * (3 * w2 + f2), b * f2, b * w2, d * (w2 + f2), 400.0 + 200.0 + 400.0 - 0.0]
    expected_hi[4] = 200.0 + 400.0
    expected_lo = base.u_lo[0].copy()
    for i in range(3, 8):
        np.testing.assert_allclose(faulty.u_hi[i], expected_hi, rtol=1e-9)
        np.testing.assert_allclose(faulty.u_lo[i], expected_lo, rtol=1e-9)
    changed = np.flatnonzero(~np.isclose(faulty.u_hi[3], base.u_hi[3]))
    assert changed.tolist() == [0, 1, 3, 4]


def test_contract_ms_needs_a_clock():
    ticks = iter([1.0, 1.002])
    boxes = contract_virtual_inputs(P, 3, clock=lambda: next(ticks))
    assert boxes.contract_ms == pytest.approx(2.0)
    assert contract_virtual_inputs(P, 3).contract_ms is None


def _lp_rotor_hull(ulo, uhi, wlo, whi):
    A = np.vstack([P.mixer, -P.mixer])
    bb = np.concatenate([uhi, -ulo])
    bounds = list(zip(wlo**2, whi**2, strict=True))
    lo, hi = np.zeros(4), np.zeros(4)
    for i in range(4):
        e = np.eye(4)[i]
        r1 = linprog(e, A_ub=A, b_ub=bb, bounds=bounds, method="highs")
        r2 = linprog(-e, A_ub=A, b_ub=bb, bounds=bounds, method="highs")
        if r1.status == 2:
            return None
        lo[i], hi[i] = np.sqrt(max(r1.fun, 0.0)), np.sqrt(-r2.fun)
    return lo, hi


def test_backward_rotor_boxes_are_the_exact_hull():
    rng = np.random.default_rng(3)
    n_feasible = 0
    for _ in range(60):
        c = rng.uniform([2, -3, -3, -0.1], [15, 3, 3, 0.1])
        r = rng.uniform([0.5, 0.2, 0.2, 0.01], [5, 2, 2, 0.1])
        wlo, whi = np.zeros(4), rng.uniform(300.0, 450.0, 4)
        ref = _lp_rotor_hull(c - r, c + r, wlo, whi)
        ulo, uhi = np.append(c - r, -INF), np.append(c + r, INF)
        if ref is None:
            with pytest.raises(InfeasibleError):
                rotor_boxes_for(P, ulo, uhi, wlo, whi)
            continue
        n_feasible += 1
        lo, hi = rotor_boxes_for(P, ulo, uhi, wlo, whi)
        np.testing.assert_allclose(lo, ref[0], rtol=0, atol=1e-6 * whi.max())
        np.testing.assert_allclose(hi, ref[1], rtol=0, atol=1e-6 * whi.max())
    assert n_feasible >= 20


@settings(max_examples=60, deadline=None, derandomize=True)
@given(t=st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4),
       width=st.lists(st.floats(0.0, 2.0), min_size=5, max_size=5))
def test_backward_boxes_are_sound(t, width):
    omega = np.asarray(t) * P.omega_max
    u = virtual_inputs(omega, P)
    half = np.asarray(width) * np.array([1.0, 0.5, 0.5, 0.02, 50.0])
    boxes = contract_virtual_inputs(P, 1, u_lo=u - half, u_hi=u + half)
    assert not boxes.empty[0]
    # In Ω² units (what (3) sees): a zero-width box holds the rounded image of omega, whose
    # exact preimage may sit 1e-12·Ω_max² away, i.e. a few µrad/s from Ω = 0 after the √.
    tol = 1e-9 * P.omega_max.max() ** 2
    assert np.all(boxes.omega_lo[0] ** 2 <= omega**2 + tol)
    assert np.all(omega**2 <= boxes.omega_hi[0] ** 2 + tol)
    assert np.all(boxes.u_lo[0] <= u) and np.all(u <= boxes.u_hi[0])


def test_empty_box_is_reported():
    boxes = contract_virtual_inputs(P, 2, u_lo=[25.0, -INF, -INF, -INF, -INF])  # > 4bΩ_max²
    assert boxes.empty.tolist() == [True, True] and np.all(np.isnan(boxes.u_lo))


def test_polytope_is_the_exact_set_and_smaller_than_the_box():
    rng = np.random.default_rng(5)
    poly = feasible_polytope(P)
    for _ in range(200):
        omega = rng.uniform(0.0, 400.0, 4)
        assert poly.contains(virtual_inputs(omega, P)[:4])
    box = contract_virtual_inputs(P, 1)
    corner = np.array([box.u_hi[0, 0], box.u_hi[0, 1], 0.0, 0.0])  # full thrust + full roll
    assert not is_feasible(corner, P)
    for _ in range(300):
        u = rng.uniform(box.u_lo[0, :4], box.u_hi[0, :4])
        assert is_feasible(u, P) == (not allocate(u, P).saturated)
    n = poly.normalised()
    assert np.allclose(np.max(np.abs(n.A), axis=1), 1.0)
    assert not is_feasible([np.nan, 0.0, 0.0, 0.0], P)


def test_polytope_rhs_per_step():
    lo, hi = rotor_bounds_over_horizon(P, 4, faults=[(2, 1, 0.5)])
    rhs = polytope_rhs_over_horizon(lo, hi)
    assert rhs.shape == (4, 8)
    for i in range(4):
        np.testing.assert_allclose(rhs[i], feasible_polytope(P, lo[i], hi[i]).b)


def test_hover_check_under_a_failed_rotor_gives_up_yaw():
    ok = check_hover(P)
    assert ok.feasible and ok.given_up == () and len(ok.kept) == 4
    failed = check_hover(P, omega_hi=[400.0, 0.0, 400.0, 400.0])
    assert not failed.feasible
    assert failed.given_up == ("yaw",) and failed.kept == ("thrust", "roll", "pitch")
    np.testing.assert_allclose(failed.achievable_u14[:3], [P.hover_thrust_n, 0, 0], atol=1e-12)
    weak = check_demand([P.hover_thrust_n, 0.0, 0.0, 0.0], P.with_fault(2, 0.9))
    assert weak.feasible and weak.given_up == ()


def test_rotor_bounds_validation():
    with pytest.raises(ValueError):
        rotor_bounds_over_horizon(P, 0)
    with pytest.raises(ValueError):
        rotor_bounds_over_horizon(P, 3, faults=[(0, 5, 0.5)])


def test_codac_leaves_the_process_rounding_mode_alone():
    from nmpc_offboard.intervals.codac_env import CODAC_MODE, rounding_mode

    before = rounding_mode()
    contract_virtual_inputs(P, 2, u_lo=[1.0, -INF, -INF, -INF, -INF])
    check_hover(P)
    assert rounding_mode() == before == 0  # FE_TONEAREST
    assert np.float64(1.0) / np.float64(3.0) == 0.3333333333333333  # not rounded upward
    assert CODAC_MODE != 0  # codac itself wants upward rounding (measured: 2048 on x86-64)
    # ... and codac still rounds outward inside its mode: 1/3 is a proper interval.
    from nmpc_offboard.intervals.codac_env import cd, codac_rounding

    with codac_rounding():
        third = cd.Interval(1.0) / cd.Interval(3.0)
        lb, ub = third.lb(), third.ub()
    assert lb < ub


def test_backward_omega_r_bound_is_sound_and_uses_the_torque_box():
    rng = np.random.default_rng(11)
    mg = P.hover_thrust_n
    u_lo = np.array([0.8 * mg, -0.05, -0.05, -0.005, -INF])
    u_hi = np.array([1.2 * mg, 0.05, 0.05, 0.005, INF])
    boxes = contract_virtual_inputs(P, 1, u_lo=u_lo, u_hi=u_hi)
    r_lo, r_hi = boxes.u_lo[0, 4], boxes.u_hi[0, 4]
    hull_image = boxes.omega_hi[0, 1] + boxes.omega_hi[0, 3] - boxes.omega_lo[0, 0] \
        - boxes.omega_lo[0, 2]
    assert r_hi < 0.3 * hull_image  # much tighter than the image of the rotor hull
    omega = rng.uniform(boxes.omega_lo[0], boxes.omega_hi[0], (200_000, 4))
    u = (P.mixer @ (omega**2).T).T
    inside = np.all((u >= u_lo[:4]) & (u <= u_hi[:4]), axis=1)
    assert inside.sum() > 100
    omega_r = -omega[:, 0] + omega[:, 1] - omega[:, 2] + omega[:, 3]
    assert np.all(omega_r[inside] >= r_lo) and np.all(omega_r[inside] <= r_hi)
    assert np.max(np.abs(omega_r[inside])) > 0.5 * r_hi  # and not vacuous


def test_invalid_boxes_are_value_errors():
    with pytest.raises(ValueError, match="rotor bounds"):
        contract_virtual_inputs(P, 1, omega_lo=[-1.0, 0, 0, 0])
    with pytest.raises(ValueError, match="rotor bounds"):
        contract_virtual_inputs(P, 1, omega_hi=[400.0, np.nan, 400.0, 400.0])
    with pytest.raises(ValueError, match="NaN"):
        contract_virtual_inputs(P, 1, u_lo=[np.nan, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        contract_virtual_inputs(P, 3, omega_hi=np.full((2, 4), 400.0))
    # An inverted ũ box is simply empty.
    assert contract_virtual_inputs(P, 1, u_lo=[5, 0, 0, 0, 0], u_hi=[4, 0, 0, 0, 0]).empty[0]
