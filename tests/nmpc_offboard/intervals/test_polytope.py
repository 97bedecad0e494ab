"""Algorithm 1 on other layouts: the exact rotor-polytope projection (rotor_polytope) against the
"+" closed form and against linear programs, and the contractor of intervals.py with an X."""

import itertools

import numpy as np
import pytest
from scipy.optimize import linprog

from nmpc_offboard.intervals.polytope import polytope_ranges
from nmpc_offboard.model import virtual_inputs
from nmpc_offboard.params import VehicleParams, params_from_mapping

try:  # Algorithm 1's module before and after the package layout (intervals/contractors.py)
    from nmpc_offboard.intervals import contractors as intervals
except ImportError:
    from nmpc_offboard import intervals  # type: ignore[no-redef]

T_MAX_N = 5.0


def sih_x(**extra) -> VehicleParams:
    return params_from_mapping({
        "rotor_positions_frd_m": [[0.2, 0.2], [-0.2, -0.2], [0.2, -0.2], [-0.2, 0.2]],
        "rotor_spin": [1, 1, -1, -1], "thrust_coeff_n_s2": 5e-6, "drag_coeff_nm_s2": 1e-7,
        "omega_max_rad_s": 1000.0, "mass_kg": 1.0, "ixx_kg_m2": 0.025, "iyy_kg_m2": 0.025,
        "izz_kg_m2": 0.03, "jr_kg_m2": 0.0, **extra})


def lp_ranges(m: np.ndarray, s_lo, s_hi, u_lo, u_hi) -> tuple[np.ndarray, np.ndarray]:
    """min/max of s_i and (M s)_j over the polytope, by HiGHS (an independent method)."""
    a_ub, b_ub = [], []
    for j in range(4):
        if np.isfinite(u_hi[j]):
            a_ub.append(m[j])
            b_ub.append(u_hi[j])
        if np.isfinite(u_lo[j]):
            a_ub.append(-m[j])
            b_ub.append(-u_lo[j])
    bounds = list(zip(s_lo, s_hi, strict=True))
    lo, hi = [], []
    for row in [*np.eye(4), *m]:
        lo.append(linprog(row, A_ub=a_ub or None, b_ub=b_ub or None, bounds=bounds).fun)
        hi.append(-linprog(-row, A_ub=a_ub or None, b_ub=b_ub or None, bounds=bounds).fun)
    return np.array(lo), np.array(hi)


def random_u_box(p: VehicleParams, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    centre = p.mixer @ rng.uniform(0.2, 0.8, 4) * float(np.max(p.omega_max)) ** 2
    half = np.abs(p.mixer @ np.full(4, float(np.max(p.omega_max)) ** 2)) * rng.uniform(0.0, 0.2, 4)
    half[1:3] = p.thrust_coeff_n_s2 * float(np.max(p.omega_max)) ** 2 * rng.uniform(0.0, 0.3, 2)
    half[3] = p.drag_coeff_nm_s2 * float(np.max(p.omega_max)) ** 2 * rng.uniform(0.0, 0.3)
    lo, hi = centre - half, centre + half
    free = rng.uniform(size=4) < 0.2
    lo[free], hi[free] = -np.inf, np.inf
    return lo, hi


def test_vertex_projection_equals_linear_programs_on_an_x_layout():
    p = sih_x()
    s_hi = p.omega_max**2
    rng = np.random.default_rng(9)
    for _ in range(15):
        u_lo, u_hi = random_u_box(p, rng)
        res = polytope_ranges(p.mixer, np.zeros(4), s_hi, u_lo, u_hi)
        assert res is not None
        lo, hi = lp_ranges(p.mixer, np.zeros(4), s_hi, u_lo, u_hi)
        got_lo = np.concatenate([res[0], res[2]])
        got_hi = np.concatenate([res[1], res[3]])
        scale = np.concatenate([s_hi, np.abs(p.mixer) @ s_hi])
        np.testing.assert_allclose(got_lo, lo, atol=1e-8 * np.max(scale))
        np.testing.assert_allclose(got_hi, hi, atol=1e-8 * np.max(scale))


def test_vertex_projection_reports_an_empty_polytope():
    p = sih_x()
    s_hi = p.omega_max**2
    too_much = np.array([21.0, -np.inf, -np.inf, -np.inf])  # more than 4 × 5 N
    assert polytope_ranges(p.mixer, np.zeros(4), s_hi, too_much, np.full(4, np.inf)) is None


def test_backward_contraction_of_the_plus_layout_agrees_with_the_vertex_projection():
    """The closed form of intervals.py ("+" only) and the vertex projection on the same boxes."""
    p = VehicleParams()
    ctc = intervals.contractor_for(p)
    rng = np.random.default_rng(21)
    for _ in range(25):
        u_lo, u_hi = random_u_box(p, rng)
        res = ctc.contract_step(p.omega_min, p.omega_max, [*u_lo, -np.inf], [*u_hi, np.inf])
        ref = polytope_ranges(p.mixer, p.omega_min**2, p.omega_max**2, u_lo, u_hi)
        assert (res is None) == (ref is None)
        if res is None:
            continue
        lo, hi = res
        np.testing.assert_allclose(lo[:4] ** 2, ref[0], atol=1e-6 * 400.0**2)
        np.testing.assert_allclose(hi[:4] ** 2, ref[1], atol=1e-6 * 400.0**2)


def test_x_forward_contraction_is_the_hull_of_the_rotor_box_vertices():
    p = sih_x(omega_min_rad_s=[100.0, 150.0, 0.0, 50.0], omega_max_rad_s=[1000.0, 900.0, 950.0, 700.0])
    boxes = intervals.contract_virtual_inputs(p, 1)
    corners = np.array([virtual_inputs(np.array(v), p) for v in
                        itertools.product(*zip(p.omega_min, p.omega_max, strict=True))])
    np.testing.assert_allclose(boxes.u_lo[0], corners.min(axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(boxes.u_hi[0], corners.max(axis=0), rtol=1e-12, atol=1e-12)


def test_x_backward_contraction_is_exact_for_the_rotor_speeds():
    p = sih_x()
    rng = np.random.default_rng(17)
    for _ in range(10):
        u_lo, u_hi = random_u_box(p, rng)
        lo, hi = intervals.rotor_boxes_for(p, [*u_lo, -np.inf], [*u_hi, np.inf])
        ref_lo, ref_hi = lp_ranges(p.mixer, np.zeros(4), p.omega_max**2, u_lo, u_hi)
        np.testing.assert_allclose(lo**2, ref_lo[:4], atol=1e-6 * 1000.0**2)
        np.testing.assert_allclose(hi**2, ref_hi[:4], atol=1e-6 * 1000.0**2)


def test_x_climb_authority_and_a_degraded_rotor():
    """All four rotors at full thrust hold zero torque on the X; with rotor 1 at 70 % of its
    speed (49 % thrust) zero roll and pitch force s1 = s2 and s3 = s4 (X symmetry), and zero yaw
    all four equal: 4 × 0.49 × 5 N; giving yaw up, 2 × 0.49 × 5 + 2 × 5 N."""
    p = sih_x()
    assert intervals.max_torque_free_thrust_n(p) == pytest.approx(4 * T_MAX_N, rel=1e-9)
    faulted = p.with_fault(1, 0.7)
    assert intervals.max_torque_free_thrust_n(faulted) == pytest.approx(4 * 0.49 * T_MAX_N, rel=1e-9)
    assert intervals.max_torque_free_thrust_n(faulted, hold_yaw=False) == pytest.approx(
        2 * 0.49 * T_MAX_N + 2 * T_MAX_N, rel=1e-9)
    assert intervals.check_hover(p).feasible
    hover = intervals.check_hover(faulted)  # 9.81 N > 9.8 N: hover holding yaw is out of reach
    assert not hover.feasible and hover.given_up == ("yaw",)


def test_contractors_are_cached_per_layout():
    plus = VehicleParams(thrust_coeff_n_s2=5e-6, drag_coeff_nm_s2=1e-7)
    x = sih_x()
    assert intervals.contractor_for(plus) is not intervals.contractor_for(x)
    assert intervals.contractor_for(x) is intervals.contractor_for(sih_x())
