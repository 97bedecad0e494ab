"""The lower level (17)-(18): round trip with (3), bounds always respected, priority order."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, minimize

from nmpc_offboard.allocation import COMPONENT_NAMES, allocate, hover_allocation, mixer_inverse
from nmpc_offboard.model import virtual_inputs
from nmpc_offboard.params import VehicleParams

P = VehicleParams()


def _rotor_bounds(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    hi = rng.uniform(150.0, 450.0, 4)
    lo = rng.uniform(0.0, 1.0, 4) * hi * rng.integers(0, 2, 4) * 0.5
    return lo, hi


def test_mixer_inverse_is_the_inverse_of_3():
    np.testing.assert_allclose(mixer_inverse(P) @ P.mixer, np.eye(4), atol=1e-12)
    assert mixer_inverse(P)[0, 1] == 0.0  # exact zeros of the "+" layout


def test_round_trip_on_random_feasible_rotor_speeds():
    rng = np.random.default_rng(1)
    for _ in range(300):
        lo, hi = _rotor_bounds(rng)
        omega = rng.uniform(lo, hi)
        u = virtual_inputs(omega, P)
        res = allocate(u[:4], P, lo, hi)
        assert not res.saturated and res.given_up == ()
        np.testing.assert_allclose(res.omega_rad_s**2, omega**2, rtol=0, atol=1e-9 * hi.max() ** 2)
        np.testing.assert_allclose(res.u_tilde[:4], u[:4], rtol=1e-9, atol=1e-12)
        # Ω_r of the result comes from (3) (erratum 2), so it matches the original speeds.
        assert res.u_tilde[4] == pytest.approx(u[4], abs=1e-4)


def test_hover_is_four_equal_speeds():
    res = hover_allocation(P)
    np.testing.assert_allclose(res.omega_rad_s, P.hover_omega_rad_s, rtol=1e-12)
    assert not res.saturated


finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e3, 1e3),
    st.floats(-1.0, 1.0),
)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(u=st.lists(finite_or_not, min_size=4, max_size=4),
       fault=st.tuples(st.integers(1, 4), st.floats(0.0, 1.0)),
       omega_min=st.floats(0.0, 200.0))
def test_allocator_never_leaves_the_rotor_bounds(u, fault, omega_min):
    params = VehicleParams(omega_min_rad_s=(omega_min,) * 4).with_fault(*fault)
    res = allocate(u, params)
    assert np.all(np.isfinite(res.omega_rad_s))
    assert np.all(res.omega_rad_s >= params.omega_min)
    assert np.all(res.omega_rad_s <= params.omega_max)
    assert np.all(np.isfinite(res.u_tilde))
    if not np.all(np.isfinite(u)):
        assert res.saturated and not res.finite_demand


def test_non_finite_demand_gives_the_hover_allocation():
    res = allocate([np.nan, 0.0, 0.0, 0.0], P)
    assert res.saturated and not res.finite_demand
    np.testing.assert_allclose(res.omega_rad_s, hover_allocation(P).omega_rad_s)
    assert np.isnan(res.shortfall[0])
    np.testing.assert_allclose(res.shortfall[1:], 0.0, atol=1e-12)


def test_wrong_shape_is_a_value_error():
    with pytest.raises(ValueError, match="4 values"):
        allocate([1.0, 2.0], P)


def test_infeasible_yaw_keeps_thrust_and_roll_pitch_exact():
    u = np.array([P.hover_thrust_n, 0.3, -0.2, 5.0])  # 5 N·m of yaw: far beyond 4dΩ_max²
    res = allocate(u, P)
    assert res.saturated and res.given_up == ("yaw",)
    np.testing.assert_allclose(res.u14[:3], u[:3], rtol=1e-9, atol=1e-12)
    # The yaw kept is the largest feasible with U1..U3 fixed (an independent LP on Ω²).
    s_max = linprog(-P.mixer[3], A_eq=P.mixer[:3], b_eq=u[:3],
                    bounds=[(0.0, w**2) for w in P.omega_max]).x
    assert res.u14[3] == pytest.approx(P.mixer[3] @ s_max, rel=1e-6)


def test_failed_rotor_hover_gives_up_yaw_only():
    params = P.with_fault(3, 0.0)
    res = allocate([params.hover_thrust_n, 0.0, 0.0, 0.0], params)
    assert res.given_up == ("yaw",)
    assert res.omega_rad_s[2] == 0.0
    np.testing.assert_allclose(res.u14[:3], [params.hover_thrust_n, 0.0, 0.0], atol=1e-12)


def test_thrust_has_priority_over_torques():
    u = np.array([30.0, 2.0, -1.0, 0.1])  # more thrust than 4bΩ_max² = 20 N
    res = allocate(u, P)
    assert res.u14[0] == pytest.approx(P.max_thrust_n, rel=1e-12)
    np.testing.assert_allclose(res.omega_rad_s, P.omega_max)
    assert set(res.given_up) == set(COMPONENT_NAMES)


def _nearest_torque_error(u: np.ndarray, thrust: float, params: VehicleParams) -> float:
    """Independent reference: min (U2−U2d)² + (U3−U3d)² over Ω² in the box with U1 = thrust."""
    hi2 = params.omega_max**2
    m = params.mixer

    def cost(x: np.ndarray) -> float:
        s = x * hi2
        return float(((m[1] @ s - u[1]) ** 2 + (m[2] @ s - u[2]) ** 2) / params.thrust_coeff_n_s2**2)

    best = np.inf
    for x0 in (np.full(4, 0.5), np.array([0.1, 0.9, 0.9, 0.1]), np.array([0.9, 0.1, 0.1, 0.9])):
        r = minimize(cost, x0, method="SLSQP", bounds=[(0.0, 1.0)] * 4,
                     constraints=[{"type": "eq", "fun": lambda x: (m[0] @ (x * hi2) - thrust) * 10}],
                     options={"ftol": 1e-14, "maxiter": 500})
        if r.success:
            best = min(best, r.fun)
    return best * params.thrust_coeff_n_s2**2


def test_roll_pitch_saturation_is_the_nearest_feasible_torque():
    rng = np.random.default_rng(7)
    n_saturated = 0
    for _ in range(15):
        params = P.with_fault(int(rng.integers(1, 5)), float(rng.uniform(0.3, 1.0)))
        u = np.array([rng.uniform(3.0, 12.0), *rng.uniform(-4.0, 4.0, 2), rng.uniform(-0.2, 0.2)])
        res = allocate(u, params)
        thrust = min(u[0], params.max_thrust_n)
        assert res.u14[0] == pytest.approx(thrust, rel=1e-9)
        err = (res.u14[1] - u[1]) ** 2 + (res.u14[2] - u[2]) ** 2
        ref = _nearest_torque_error(u, thrust, params)
        assert err <= ref * (1 + 1e-6) + 1e-10
        n_saturated += bool({"roll", "pitch"} & set(res.given_up))
    assert n_saturated >= 5  # the cases do exercise the roll/pitch stage


def test_shortfall_is_demand_minus_achieved():
    u = np.array([15.0, 4.0, 0.0, 0.2])
    res = allocate(u, P)
    np.testing.assert_allclose(res.shortfall, u - res.u14)
    with pytest.raises(ValueError):
        res.omega_rad_s[0] = 1.0  # results are read-only


def test_invalid_rotor_bounds_are_a_value_error():
    with pytest.raises(ValueError, match="invalid rotor bounds"):
        allocate([6.0, 0, 0, 0], P, omega_min_rad_s=[300.0] * 4, omega_max_rad_s=[200.0] * 4)
    with pytest.raises(ValueError, match="invalid rotor bounds"):
        allocate([6.0, 0, 0, 0], P, omega_max_rad_s=[400.0, np.nan, 400.0, 400.0])
    with pytest.raises(ValueError, match="4 values"):
        allocate([6.0, 0, 0, 0], P, omega_max_rad_s=[400.0] * 3)
