"""The priority allocation for any layout (allocation_general) against the "+" closed form and an
independent LP / least-squares reference on X and asymmetric layouts."""

import numpy as np
import pytest
from scipy.optimize import linprog, minimize

from nmpc_offboard.allocation_general import allocate_squared
from nmpc_offboard.model import virtual_inputs
from nmpc_offboard.params import VehicleParams, params_from_mapping

try:  # the lower level before and after its move into nmpc_offboard.control
    from nmpc_offboard.control.allocation import _allocate_squared, allocate
except ImportError:
    from nmpc_offboard.allocation import _allocate_squared, allocate

OMEGA_MAX = 1000.0
S_MAX = OMEGA_MAX**2


def x_params(**extra) -> VehicleParams:
    """PX4 SIH's quad-X (rotors at 0.2 m along each axis, FRD)."""
    return params_from_mapping({
        "rotor_positions_frd_m": [[0.2, 0.2], [-0.2, -0.2], [0.2, -0.2], [-0.2, 0.2]],
        "rotor_spin": [1, 1, -1, -1], "thrust_coeff_n_s2": 5e-6, "drag_coeff_nm_s2": 1e-7,
        "omega_max_rad_s": OMEGA_MAX, "mass_kg": 1.0, **extra})


def asymmetric_params() -> VehicleParams:
    """PX4's gz x500 allocation geometry (4001_gz_x500: front arms 0.22, rear 0.20 m wide)."""
    return params_from_mapping({
        "rotor_positions_frd_m": [[0.13, 0.22], [-0.13, -0.20], [0.13, -0.22], [-0.13, 0.20]],
        "rotor_spin": [1, 1, -1, -1], "thrust_coeff_n_s2": 8.54858e-06,
        "drag_coeff_nm_s2": 0.016 * 8.54858e-06, "omega_max_rad_s": OMEGA_MAX, "mass_kg": 2.0})


def demands(p: VehicleParams, rng: np.random.Generator, n: int) -> np.ndarray:
    """Demands in and around the feasible set: M·s for s partly outside the box, plus noise."""
    out = []
    for _ in range(n):
        s = rng.uniform(-0.4, 1.4, 4) * S_MAX
        noise = rng.normal(0.0, 1.0, 4) * np.abs(p.mixer @ np.full(4, S_MAX)) * 0.05
        noise[1:3] = rng.normal(0.0, 1.0, 2) * p.thrust_coeff_n_s2 * S_MAX * 0.5
        noise[3] = rng.normal(0.0, 1.0) * p.drag_coeff_nm_s2 * S_MAX * 0.5
        out.append(p.mixer @ s + noise * rng.uniform(0.0, 1.0))
    return np.array(out)


def test_general_allocation_equals_the_plus_closed_form():
    p = VehicleParams()
    b, d = p.thrust_coeff_n_s2, p.drag_coeff_nm_s2
    hi = [400.0**2] * 4
    rng = np.random.default_rng(11)
    for k, u in enumerate(demands(p, rng, 600) * (400.0**2 / S_MAX)):
        lo = list(rng.uniform(0.0, 0.3, 4) * hi[0]) if k % 3 == 0 else [0.0] * 4
        s_closed, changed_closed = _allocate_squared(u[0] / b, u[1] / b, u[2] / b, u[3] / d, lo, hi)
        s_general, changed_general = allocate_squared(p.mixer, u, lo, hi)
        np.testing.assert_allclose(s_general, s_closed, rtol=0.0, atol=1e-12 * hi[0])
        assert changed_general == changed_closed


def test_feasible_demands_are_met_exactly_on_an_x_layout():
    p = x_params()
    rng = np.random.default_rng(2)
    for w in rng.uniform(50.0, OMEGA_MAX, (100, 4)):
        res = allocate(p.mixer @ w**2, p)
        assert not res.saturated and res.given_up == ()
        np.testing.assert_allclose(res.omega_rad_s, w, rtol=1e-9)


def _reference(p: VehicleParams, u: np.ndarray, lo: np.ndarray, hi: np.ndarray
               ) -> tuple[float, float]:
    """Stages 1 and 2 by a generic optimiser: (Σ s, smallest (U2, U3) error² in s units)."""
    m = p.mixer
    b = m[0, 0]
    total = float(np.clip(u[0] / b, lo.sum(), hi.sum()))
    g = m[1:3] / b  # scaled for the optimiser
    want = u[1:3] / b
    # A convex problem (least squares over a polytope): one start suffices.
    r = minimize(lambda s: float(np.sum((g @ s - want) ** 2)) / S_MAX**2, np.full(4, total / 4),
                 bounds=list(zip(lo, hi, strict=True)),
                 constraints=[{"type": "eq", "fun": lambda s: (s.sum() - total) / S_MAX}],
                 method="SLSQP", options={"ftol": 1e-14, "maxiter": 200})
    best = float(np.sum((g @ r.x - want) ** 2))
    return total, best


@pytest.mark.parametrize("make", [x_params, asymmetric_params])
def test_saturated_demands_follow_the_priority_on_other_layouts(make):
    p = make()
    m = p.mixer
    b = m[0, 0]
    lo, hi = np.zeros(4), np.full(4, S_MAX)
    rng = np.random.default_rng(4)
    saturated = 0
    for u in demands(p, rng, 60):
        s, changed = allocate_squared(m, u, lo, hi)
        assert np.all(s >= lo) and np.all(s <= hi)
        if not changed:
            np.testing.assert_allclose(m @ s, u, rtol=1e-9, atol=1e-9 * b * S_MAX)
            continue
        saturated += 1
        total, best_err = _reference(p, u, lo, hi)
        assert s.sum() == pytest.approx(total, rel=1e-9)  # stage 1: thrust kept or clipped
        err = float(np.sum((m[1:3] @ s / b - u[1:3] / b) ** 2))
        assert err <= best_err + 1e-10 * S_MAX**2  # stage 2: no closer (U2, U3) exists
        # Stage 3: yaw is the demand clipped to what the box allows with U1..U3 as achieved.
        achieved = m @ s
        bounds = list(zip(lo, hi, strict=True))
        y_min = linprog(m[3], A_eq=m[:3], b_eq=achieved[:3], bounds=bounds).fun
        y_max = -linprog(-m[3], A_eq=m[:3], b_eq=achieved[:3], bounds=bounds).fun
        assert achieved[3] == pytest.approx(float(np.clip(u[3], y_min, y_max)),
                                            abs=1e-7 * p.drag_coeff_nm_s2 * S_MAX)
    assert saturated >= 20  # the demands do exercise the saturated stages


def test_x_layout_gives_up_yaw_first_then_roll_pitch_never_thrust_first():
    p = x_params()
    hover = p.hover_thrust_n
    yaw_max = 4 * p.drag_coeff_nm_s2 * S_MAX
    res = allocate([hover, 0.0, 0.0, yaw_max], p)  # full yaw torque needs two rotors off
    assert res.given_up == ("yaw",)
    assert res.u14[0] == pytest.approx(hover)
    res = allocate([19.0, 3.0, 0.0, 0.0], p)  # near full thrust with a large roll torque
    assert "thrust" not in res.given_up and "roll" in res.given_up
    assert res.u14[0] == pytest.approx(19.0)


def test_x_layout_omega_r_in_the_allocation_result():
    p = x_params()
    res = allocate(p.mixer @ np.array([800.0, 700.0, 600.0, 500.0]) ** 2, p)
    assert res.u_tilde[4] == pytest.approx(-800.0 - 700.0 + 600.0 + 500.0)
    np.testing.assert_allclose(res.u_tilde, virtual_inputs(res.omega_rad_s, p))
