"""The NMPC of Problem 1: transcription, solution properties, online limits and fallbacks."""

import math

import casadi as ca
import numpy as np
import pytest

from nmpc_offboard.control.interface import SolveStatus
from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig, build_problem, unwrap_reference
from nmpc_offboard.control.ocp import default_state_bounds, du_scale
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.model import (
    PHI,
    PSI,
    THETA,
    Z,
    discrete_model_function,
    hover_state,
    virtual_inputs,
)
from nmpc_offboard.params import VehicleParams

P = VehicleParams()
H = 10


def window(row, horizon=H):
    return np.tile(np.asarray(row, dtype=float), (horizon + 1, 1))


@pytest.fixture(scope="module")
def nmpc():
    return Nmpc(NmpcConfig(), P)


@pytest.mark.parametrize("field, value", [
    ("horizon", 0), ("horizon", 2.5), ("ts_s", -0.1), ("ts_s", math.nan),
    ("discretisation", "rk45"), ("lambda_x", -1.0), ("du_scaling", "max"),
    ("max_tilt_rad", 2.0), ("max_tilt_rad", 0.0), ("z_floor_m", math.inf), ("backend", "acados"),
    ("warm_start", 1), ("offset_free", "yes"), ("bias_filter", 0.0), ("bias_limit_m_s2", -1.0),
])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ParamsError, match=field):
        NmpcConfig(**{field: value})


def test_transcription_dynamics_match_the_model_twin():
    cfg = NmpcConfig(horizon=3)
    desc = build_problem(cfg, P)
    rng = np.random.default_rng(0)
    states = rng.normal(size=(4, 12)) * 0.3
    w = rng.uniform(100.0, 300.0, size=(3, 4)) ** 2
    u_prev = np.array([6.0, 0.1, -0.1, 0.01, 12.0])
    ref = rng.normal(size=(4, 4))
    g = ca.Function("g", [desc.z, desc.p], [desc.g])
    res = np.asarray(g(desc.pack(states, w), desc.pack_parameters(states[0], ref, u_prev))).ravel()
    F = discrete_model_function(P, cfg.ts_s, "rk4")
    r = res[desc.g_index]
    assert np.allclose(r[0], 0.0)
    for i in range(3):
        u = np.concatenate([P.mixer @ w[i], [u_prev[4]]])  # Ω_r held (erratum 2)
        expected = states[i + 1] - np.asarray(F(states[i], u)).ravel()
        assert np.allclose(r[i + 1], expected, atol=1e-12)


def test_cost_is_the_squared_weighted_tracking_error_plus_scaled_slew():
    cfg = NmpcConfig(horizon=2)
    desc = build_problem(cfg, P)
    states = np.zeros((3, 12))
    states[1:, 8] = 0.5  # x error 0.5 m at i = 1, 2
    w_hover = P.hover_omega_rad_s**2
    w = np.full((2, 4), w_hover)
    w[1, 0] += 1000.0
    u_prev = np.concatenate([P.mixer @ w[0], [0.0]])
    cost = ca.Function("c", [desc.z, desc.p], [desc.cost])
    got = float(cost(desc.pack(states, w), desc.pack_parameters(states[0], np.zeros((3, 4)), u_prev)))
    du = P.mixer @ (w[1] - w[0]) / du_scale(cfg, P)
    expected = 10.0 * 2 * 0.5**2 + 0.1 * float(du @ du)
    assert got == pytest.approx(expected, rel=1e-12)


def test_hover_reference_at_hover_returns_the_hover_command(nmpc):
    nmpc.reset()
    x = hover_state((1.0, -2.0, 3.0), 0.3)
    res = nmpc.step(0.0, x, window([1.0, -2.0, 3.0, 0.3]))
    assert res.status is SolveStatus.OK
    assert res.omega_rad_s == pytest.approx(np.full(4, P.hover_omega_rad_s), abs=1e-3)
    assert res.predicted_states.shape == (H + 1, 12)
    assert res.info["cost"] == pytest.approx(0.0, abs=1e-8)


def test_a_solved_step_carries_its_rotor_plan_for_the_overrun_fallback(nmpc):
    nmpc.reset()
    res = nmpc.step(0.0, hover_state((0.0, 0.0, 1.0), 0.0), window([1.0, 0.0, 1.5, 0.0]))
    assert res.status is SolveStatus.OK
    plan = res.omega_plan_rad_s
    assert plan.shape == (H, 4) and np.all(np.isfinite(plan))
    assert plan[0] == pytest.approx(res.omega_rad_s, abs=1e-6)  # row 0 is what is applied now
    assert np.all(plan >= P.omega_min - 1e-9) and np.all(plan <= P.omega_max + 1e-9)
    assert np.abs(plan[1] - plan[0]).max() > 1e-3  # a step plans changing inputs, not one held


def test_large_step_stays_in_the_exact_rotor_set(nmpc):
    nmpc.reset()
    res = nmpc.step(0.0, hover_state((0, 0, 1)), window([3.0, -3.0, 4.0, 1.0]))
    assert res.status is SolveStatus.OK
    assert np.all(res.omega_rad_s >= P.omega_min - 1e-9)
    assert np.all(res.omega_rad_s <= P.omega_max + 1e-9)
    assert res.u_tilde == pytest.approx(virtual_inputs(res.omega_rad_s, P), rel=1e-12)
    assert np.max(res.omega_rad_s) > 390.0  # the step saturates a rotor, yet stays feasible


def test_tilt_limit_bounds_the_predicted_attitude():
    step = window([3.0, 0.0, 1.0, 0.0])
    free = Nmpc(NmpcConfig(), P).step(0.0, hover_state((0, 0, 1)), step)
    limited = Nmpc(NmpcConfig(max_tilt_rad=0.2), P).step(0.0, hover_state((0, 0, 1)), step)
    assert np.max(np.abs(free.predicted_states[:, [PHI, THETA]])) > 0.3
    assert np.max(np.abs(limited.predicted_states[:, [PHI, THETA]])) <= 0.2 + 1e-6


def test_heading_reference_is_unwrapped_near_the_current_heading(nmpc):
    ref = window([0.0, 0.0, 1.0, 0.1 + 4 * math.pi])
    assert unwrap_reference(ref, 0.1)[:, 3] == pytest.approx(np.full(H + 1, 0.1))
    across = window([0.0, 0.0, 1.0, math.pi - 0.05])
    assert unwrap_reference(across, -math.pi + 0.05)[0, 3] == pytest.approx(-math.pi - 0.05)
    nmpc.reset()
    res = nmpc.step(0.0, hover_state((0, 0, 1), 0.1), ref)
    assert res.predicted_states[:, PSI] == pytest.approx(np.full(H + 1, 0.1), abs=1e-6)


def test_shifted_warm_start_needs_fewer_iterations_than_cold_starts():
    def iterations(warm_start):
        c = Nmpc(NmpcConfig(warm_start=warm_start), P)
        x, total = hover_state((0, 0, 1)), 0
        for k in range(15):  # nominal closed loop: the plant is the prediction model
            res = c.step(0.1 * k, x, window([1.0, 0.5, 1.5, 0.2]))
            assert res.status is SolveStatus.OK
            total += res.iterations if k > 0 else 0
            x = res.predicted_states[1]
        return total

    assert iterations(True) < iterations(False)


def test_euler_prediction_option_solves():
    c = Nmpc(NmpcConfig(discretisation="euler", horizon=5), P)
    res = c.step(0.0, hover_state((0, 0, 1)), window([0.5, 0.0, 1.0, 0.0], 5))
    assert res.status is SolveStatus.OK and np.all(np.isfinite(res.omega_rad_s))


def test_declared_motor_fault_limits_that_rotor_at_once(nmpc):
    nmpc.reset()
    climb = window([0.0, 0.0, 5.0, 0.0])
    healthy = nmpc.step(0.0, hover_state((0, 0, 1)), climb)
    assert healthy.omega_rad_s[2] > 300.0
    faulty = P.with_fault(3, 0.75)
    res = nmpc.step(0.1, hover_state((0, 0, 1)), climb, faulty)
    assert res.status is SolveStatus.OK
    assert res.omega_rad_s[2] <= 300.0 + 1e-9
    nmpc.reset()  # a new flight forgets the fault
    assert nmpc.params == P


def test_per_step_rotor_limits_and_state_bounds_are_honoured():
    c = Nmpc(NmpcConfig(horizon=4), P)
    hi = np.full((4, 4), 400.0)
    hi[0] = 240.0  # only the first step is limited
    c.set_rotor_limits(np.zeros(4), hi)
    lo_x, hi_x = default_state_bounds(c.config)
    lo_x[:, Z] = 0.95  # a floor just below the start
    c.set_state_bounds(lo_x, hi_x)
    res = c.step(0.0, hover_state((0, 0, 1)), window([0.0, 0.0, 0.0, 0.0], 4))
    assert res.status is SolveStatus.OK
    assert np.all(res.omega_rad_s <= 240.0 + 1e-9)
    assert np.min(res.predicted_states[1:, Z]) >= 0.95 - 1e-6
    with pytest.raises(ValueError):
        c.set_state_bounds(np.zeros((3, 12)), np.zeros((3, 12)))
    with pytest.raises(ValueError):
        c.set_rotor_limits(np.full(4, 300.0), np.full(4, 200.0))


def test_non_finite_state_falls_back_to_shifted_plan_then_hover():
    c = Nmpc(NmpcConfig(horizon=3), P)
    good = c.step(0.0, hover_state((0, 0, 1)), window([1.0, 0.0, 1.0, 0.0], 3))
    assert good.status is SolveStatus.OK
    plan_w = c._plan.w.copy()  # the accepted plan's squared rotor speeds, (H, 4)
    bad_x = hover_state((0, 0, 1))
    bad_x[Z] = math.nan
    statuses = [c.step(0.1 * k, bad_x, window([1.0, 0.0, 1.0, 0.0], 3)) for k in range(1, 5)]
    kinds = [r.status for r in statuses]
    assert kinds == [SolveStatus.FALLBACK_SHIFTED, SolveStatus.FALLBACK_SHIFTED,
                     SolveStatus.FALLBACK_HOVER, SolveStatus.FALLBACK_HOVER]
    assert c.fallback_count == 4
    # The shifted plan: the inputs the good solve planned for steps 1 and 2.
    assert statuses[0].omega_rad_s == pytest.approx(np.sqrt(plan_w[1]), abs=1e-6)
    assert statuses[1].omega_rad_s == pytest.approx(np.sqrt(plan_w[2]), abs=1e-6)
    for r in statuses:
        assert np.all(np.isfinite(r.omega_rad_s))
        assert np.all(r.omega_rad_s >= P.omega_min) and np.all(r.omega_rad_s <= P.omega_max)
    assert statuses[-1].omega_rad_s == pytest.approx(np.full(4, P.hover_omega_rad_s))
    # A good estimate again: the controller recovers.
    assert c.step(0.5, hover_state((0, 0, 1)), window([1.0, 0.0, 1.0, 0.0], 3)).status is \
        SolveStatus.OK


def test_infeasible_state_bound_is_a_fallback_not_an_exception():
    c = Nmpc(NmpcConfig(horizon=3, max_iter=30), P)
    assert c.step(0.0, hover_state((0, 0, 1)), window([0, 0, 1, 0], 3)).status is SolveStatus.OK
    lo, hi = default_state_bounds(c.config)
    lo[:, Z] = 50.0  # unreachable within 0.3 s
    c.set_state_bounds(lo, hi)
    res = c.step(0.1, hover_state((0, 0, 1)), window([0, 0, 1, 0], 3))
    # solved again with the rotor limits alone: a command for this state, not an old plan's
    assert res.status is SolveStatus.FALLBACK_RELAXED and res.status.is_fallback
    assert "solver" in res.info["fallback_reason"] and "state bounds" in res.info["fallback_reason"]
    assert np.all(np.isfinite(res.omega_rad_s)) and np.all(res.omega_rad_s <= P.omega_max)
    assert res.omega_rad_s == pytest.approx(np.full(4, P.hover_omega_rad_s), rel=0.02)  # holds z = 1
    assert c.fallback_count == 1
    c.set_state_bounds(None, None)
    assert c.step(0.2, hover_state((0, 0, 1)), window([0, 0, 1, 0], 3)).status is SolveStatus.OK


def test_malformed_reference_is_a_fallback(nmpc):
    nmpc.reset()
    res = nmpc.step(0.0, hover_state((0, 0, 1)), np.zeros((3, 4)))
    assert res.status is SolveStatus.FALLBACK_HOVER


def test_parameter_layout_matches_the_packing():
    desc = build_problem(NmpcConfig(horizon=2), P)
    x0, ref, u_prev = np.arange(12.0), np.arange(12.0).reshape(3, 4) + 100, np.arange(5.0) + 200
    p = desc.pack_parameters(x0, ref, u_prev)
    sl = desc.p_slices
    assert p.size == desc.p.numel() == sl["bias"].stop
    assert np.array_equal(p[sl["x0"]], x0) and np.array_equal(p[sl["u_prev"]], u_prev)
    assert np.array_equal(p[sl["reference"]].reshape(3, 4), ref)
    assert np.array_equal(p[sl["weights"]], [10.0, 10.0, 10.0, 10.0, 0.1])
    assert np.array_equal(p[sl["bias"]], np.zeros(3))
    with pytest.raises(ValueError):
        desc.pack_parameters(x0, np.zeros((2, 4)), u_prev)


def test_acceleration_bias_enters_each_prediction_step_as_a_constant_force():
    cfg = NmpcConfig(horizon=2)
    desc = build_problem(cfg, P)
    states = np.tile(hover_state((0, 0, 1)), (3, 1))
    w = np.full((2, 4), P.hover_omega_rad_s**2)
    g = ca.Function("g", [desc.z, desc.p], [desc.g])
    u_prev = np.concatenate([P.mixer @ w[0], [0.0]])
    bias = np.array([1.0, -2.0, 0.5])
    p = desc.pack_parameters(states[0], np.zeros((3, 4)), u_prev, bias_m_s2=bias)
    r = np.asarray(g(desc.pack(states, w), p)).ravel()[desc.g_index]
    ts = cfg.ts_s
    for i in (1, 2):  # hover is an equilibrium, so the residual is minus the bias offset
        assert r[i][[9, 11, 7]] == pytest.approx(-ts * bias)
        assert r[i][[8, 10, 6]] == pytest.approx(-0.5 * ts**2 * bias)


def test_lower_level_returns_the_square_root_of_the_optimal_w_unsaturated(nmpc):
    nmpc.reset()
    res = nmpc.step(0.0, hover_state((0, 0, 1)), window([3.0, -3.0, 4.0, 1.0]))
    w0 = nmpc._plan.w[0]  # the optimal squared rotor speeds of the first step
    assert res.omega_rad_s == pytest.approx(np.sqrt(w0), abs=1e-6)
    assert not res.saturated


def test_lower_level_square_root_is_what_allocate_gives_for_w_in_the_box():
    """Twin check: Ω = √W (the NMPC's lower level) and allocate(M·W) agree to rounding for W
    anywhere in the rotor box, also with a degraded rotor's tighter box."""
    from nmpc_offboard.allocation import allocate

    rng = np.random.default_rng(3)
    for omega_max in (P.omega_max, np.array([400.0, 220.0, 400.0, 400.0])):
        lo2, hi2 = np.square(P.omega_min), np.square(omega_max)
        for _ in range(200):
            w = rng.uniform(lo2, hi2)
            alloc = allocate(P.mixer @ w, P, P.omega_min, omega_max)
            assert not alloc.saturated
            np.testing.assert_allclose(alloc.omega_rad_s, np.sqrt(w), rtol=1e-12, atol=1e-9)
