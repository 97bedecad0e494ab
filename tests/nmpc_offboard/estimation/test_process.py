"""Tests of the process model (nmpc_offboard.estimation.process): the CasADi Jacobian, the process
noise, the input history, and the models of the vehicle's rate loop.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from hypothesis import given, settings
from hypothesis import strategies as st

from nmpc_offboard import model as mdl
from nmpc_offboard.estimation.config import EstimatorConfig
from nmpc_offboard.estimation.ekf import Estimator
from nmpc_offboard.estimation.process import (
    InputHistory,
    ProcessNoise,
    process_model,
    process_model_function,
)
from nmpc_offboard.frames import body_rates_from_euler_rates
from nmpc_offboard.params import VehicleParams

P = VehicleParams()


def test_casadi_jacobian_matches_finite_differences():
    fn = process_model_function(P)
    rng = np.random.default_rng(51)
    f = lambda xx, uu: mdl.continuous_dynamics(xx, uu, P)  # noqa: E731
    for dt in (0.005, 0.02, 0.1):
        x = rng.normal(0.0, 0.5, mdl.NX)
        u = mdl.hover_virtual_input(P) + rng.normal(0.0, [1.0, 0.05, 0.05, 0.01, 20.0])
        x_next, A = (v.full() for v in fn(x, u, dt))
        np.testing.assert_allclose(x_next.ravel(), mdl.discrete_step(f, x, u, dt, "rk4"), rtol=1e-12)
        h = 1e-6
        step = lambda xx: mdl.discrete_step(f, xx, u, dt)  # noqa: B023, E731
        fd = np.column_stack([(step(x + h * e) - step(x - h * e)) / (2 * h) for e in np.eye(mdl.NX)])
        np.testing.assert_allclose(A, fd, rtol=1e-6, atol=1e-8)


def test_process_noise_is_filterpys_discrete_white_noise_per_axis_pair():
    noise = ProcessNoise(angular_accel_var_rad2_s4=0.05, linear_accel_var_m2_s4=0.7)
    pairs = [(mdl.PHI, mdl.DPHI, 0.05), (mdl.THETA, mdl.DTHETA, 0.05), (mdl.PSI, mdl.DPSI, 0.05),
             (mdl.Z, mdl.DZ, 0.7), (mdl.X, mdl.DX, 0.7), (mdl.Y, mdl.DY, 0.7)]
    for dt in (0.004, 0.02, 0.13):
        expected = np.zeros((mdl.NX, mdl.NX))
        for i, j, var in pairs:
            expected[np.ix_((i, j), (i, j))] = Q_discrete_white_noise(dim=2, dt=dt, var=var)
        np.testing.assert_allclose(noise(dt), expected, rtol=1e-12, atol=0.0)


def test_input_history_is_bounded_without_measurements():
    h = InputHistory(np.zeros(5))
    for k in range(1000):
        h.set(np.full(5, float(k)), 0.02 * k)
    assert len(h) <= 256
    u, change = h.at(0.02 * 999 + 0.001)
    assert u[0] == 999.0 and change == math.inf
    u, change = h.at(0.02 * 900 + 0.001)
    assert u[0] == 900.0 and change == pytest.approx(0.02 * 901)

def _prune_reference(entries: list[float], t_s: float) -> list[float]:
    """InputHistory.prune's rule, written out without its shortcut."""
    eps = 1e-9
    keep = [k for k, t in enumerate(entries) if t <= t_s + eps]
    if not keep:
        return entries
    first = keep[-1]
    if first > 0 and entries[first] >= t_s - eps:
        first -= 1
    return entries[first:]


@settings(max_examples=200, deadline=None)
@given(starts=st.lists(st.one_of(st.floats(0.0, 1.0), st.sampled_from([0.5, 0.5 + 4e-10, 0.5 + 1.5e-9])),
                       max_size=6, unique=True),
       t_s=st.one_of(st.floats(-0.1, 1.1), st.sampled_from([0.0, 0.5, 1.0])),
       jitter=st.sampled_from([0.0, 5e-10, -5e-10, 1.2e-9]))
def test_input_pruning_keeps_what_the_full_rule_keeps(starts, t_s, jitter):
    h = InputHistory(np.zeros(5))
    for t in sorted(starts):
        h.set(np.full(5, t), t)
    before = [e[0] for e in h._entries]
    h.prune(t_s + jitter)
    assert [e[0] for e in h._entries] == _prune_reference(before, t_s + jitter)


def test_process_noise_is_the_same_array_values_whether_cached_or_not():
    noise = ProcessNoise(angular_accel_var_rad2_s4=0.05, linear_accel_var_m2_s4=0.7)
    dts = [0.02 * (k + 1) - 0.02 * k for k in range(200)] + [0.001 * k for k in range(1, 150)]
    first = {dt: noise(dt).copy() for dt in dts}  # more step lengths than the cache keeps
    for dt in reversed(dts):
        fresh = ProcessNoise(angular_accel_var_rad2_s4=0.05, linear_accel_var_m2_s4=0.7)(dt)
        np.testing.assert_array_equal(noise(dt), fresh)
        np.testing.assert_array_equal(first[dt], fresh)


# ---- the process model of each inner loop ------------------------------------------------------------
def _body_rates(x: np.ndarray) -> np.ndarray:
    return body_rates_from_euler_rates(x[mdl.PHI], x[mdl.THETA], x[[mdl.DPHI, mdl.DTHETA, mdl.DPSI]])


def _tilted_spinning_state(rng: np.random.Generator) -> np.ndarray:
    x = rng.normal(0.0, 0.5, mdl.NX)
    x[[mdl.PHI, mdl.THETA]] = rng.uniform(-0.6, 0.6, 2)  # away from gimbal lock
    return x


@pytest.mark.parametrize("inner_loop", ["rates", "hold", "attitude"])
def test_the_rate_loop_models_jacobian_matches_finite_differences(inner_loop):
    step = process_model(P, 1, inner_loop, 0.07).step
    rng = np.random.default_rng(52)
    for dt in (0.005, 0.02, 0.1):
        x = _tilted_spinning_state(rng)
        u = np.array([P.hover_thrust_n + rng.normal(0.0, 1.0), *rng.normal(0.0, 1.0, 3), 0.0])
        if inner_loop == "attitude":  # a target near the state, the feedback on
            u = np.concatenate([u[:4], x[[mdl.PHI, mdl.THETA, mdl.PSI]] + rng.normal(0.0, 0.3, 3), [1.0]])
        A = step(x, u, dt)[1].full()
        h = 1e-6
        nxt = lambda xx: step(xx, u, dt)[0].full().ravel()  # noqa: B023, E731
        fd = np.column_stack([(nxt(x + h * e) - nxt(x - h * e)) / (2 * h) for e in np.eye(mdl.NX)])
        np.testing.assert_allclose(A, fd, rtol=1e-6, atol=1e-8)


def test_the_body_rates_follow_the_command_as_a_first_order_lag():
    tau = 0.05
    step = process_model(P, 1, "rates", tau).step
    x = _tilted_spinning_state(np.random.default_rng(53))
    command = np.array([0.8, -0.5, 0.3])
    u = np.array([P.hover_thrust_n, *command, 0.0])
    w0 = _body_rates(x)
    for k in range(1, 11):  # ten time constants in steps of τ/10
        for _ in range(10):
            x = step(x, u, tau / 10)[0].full().ravel()
        expected = command + (w0 - command) * math.exp(-k)  # ω̇ = (ω_c − ω)/τ, in the body frame
        np.testing.assert_allclose(_body_rates(x), expected, atol=2e-6)
    np.testing.assert_allclose(_body_rates(x), command, atol=1e-4)


@pytest.mark.parametrize("inner_loop", ["rates", "hold"])
def test_the_rate_loop_models_translate_as_2_under_the_commanded_thrust(inner_loop):
    x = _tilted_spinning_state(np.random.default_rng(54))
    thrust = 1.3 * P.hover_thrust_n
    xdot = process_model(P, 1, inner_loop, 0.07).derivative(x, np.array([thrust, 0.4, 0.1, -0.2, 0.0]))
    nominal = mdl.continuous_dynamics(x, [thrust, 0.0, 0.0, 0.0, 0.0], P)  # (2)
    kinematic_and_translational = [mdl.PHI, mdl.THETA, mdl.PSI, *range(mdl.Z, mdl.NX)]
    np.testing.assert_allclose(xdot[kinematic_and_translational], nominal[kinematic_and_translational],
                               rtol=1e-12, atol=1e-12)
    if inner_loop == "hold":  # no rotational input: the Euler rates are held
        np.testing.assert_array_equal(xdot[[mdl.DPHI, mdl.DTHETA, mdl.DPSI]], 0.0)


def test_the_rotors_model_is_the_nominal_model_2():
    model = process_model(P, 1, "rotors", 0.07)
    rng = np.random.default_rng(55)
    x, u = rng.normal(0.0, 0.5, mdl.NX), mdl.hover_virtual_input(P) + rng.normal(0.0, 0.1, 5)
    for got, nominal in zip(model.step(x, u, 0.02), process_model_function(P)(x, u, 0.02), strict=True):
        np.testing.assert_array_equal(got.full(), nominal.full())
    np.testing.assert_array_equal(model.derivative(x, u), mdl.continuous_dynamics(x, u, P))


def test_an_unknown_inner_loop_is_refused():
    with pytest.raises(ValueError, match="inner loop"):
        process_model(P, 1, "position", 0.07)


def test_a_switching_time_uncertainty_uses_the_rate_loop_models_dynamics():
    def run(std_s: float) -> Estimator:
        est = Estimator(P, EstimatorConfig(inner_loop="rates", rate_time_constant_s=0.05))
        est.reset(mdl.hover_state((0.0, 0.0, 1.0)), np.full(mdl.NX, 1e-4), t_s=0.0)
        est.set_input([P.hover_thrust_n, 0.0, 0.5, 0.0, 0.0], 0.01, timing_std_s=std_s)  # a pitch rate
        est.predict_to(0.02, commit=True)
        return est

    plain, uncertain = run(0.0), run(0.005)
    grown = uncertain.covariance[mdl.DTHETA, mdl.DTHETA] - plain.covariance[mdl.DTHETA, mdl.DTHETA]
    thdd = 0.5 / 0.05  # level and at rest: θ̈ = (q_c − q)/τ
    decay = math.exp(-0.01 / 0.05)  # the rate error then decays toward the command for 0.01 s
    assert grown == pytest.approx((0.005 * thdd * decay) ** 2, rel=0.01)


def _level_at_rest(yaw_rad: float = 0.4) -> np.ndarray:
    return mdl.hover_state((0.0, 0.0, 1.0), yaw_rad)


@pytest.mark.parametrize(("axis", "gain_per_s"), [(0, 6.5), (1, 6.5), (2, 2.8)])
def test_the_attitude_loop_commands_the_rate_of_px4s_attitude_error(axis, gain_per_s):
    tau, offset = 0.05, 0.3
    model = process_model(P, 1, "attitude", tau)
    x = _level_at_rest(yaw_rad=0.0)
    target = np.zeros(3)
    target[axis] = offset
    xdot = model.derivative(x, np.array([P.hover_thrust_n, 0.0, 0.0, 0.0, *target, 1.0]))
    expected = np.zeros(3)  # level and at rest: η̈ = ω_c/τ, ω_c = K·2·sin(offset/2) about the axis
    expected[axis] = gain_per_s * 2.0 * math.sin(offset / 2.0) / tau
    np.testing.assert_allclose(xdot[[mdl.DPHI, mdl.DTHETA, mdl.DPSI]], expected, rtol=1e-12, atol=1e-12)


def test_without_a_target_the_attitude_loop_flies_the_feed_forward_rates():
    x = _tilted_spinning_state(np.random.default_rng(56))
    ff = [P.hover_thrust_n, 0.4, -0.3, 0.2]
    attitude = process_model(P, 1, "attitude", 0.05).derivative(x, np.array([*ff, 1.0, -1.0, 2.0, 0.0]))
    rates = process_model(P, 1, "rates", 0.05).derivative(x, np.array([*ff, 0.0]))
    np.testing.assert_allclose(attitude, rates, rtol=1e-12, atol=1e-12)


def test_the_attitude_loops_error_is_the_same_for_a_heading_a_turn_away():
    model = process_model(P, 1, "attitude", 0.05)
    x = _level_at_rest(yaw_rad=0.4)
    u = np.array([P.hover_thrust_n, 0.0, 0.0, 0.0, 0.1, 0.0, 0.4, 1.0])
    turned = u.copy()
    turned[6] += 2.0 * math.pi
    np.testing.assert_allclose(model.derivative(x, turned), model.derivative(x, u), atol=1e-12)


def test_the_attitude_loop_brings_the_vehicle_to_its_target():
    step = process_model(P, 1, "attitude", 0.05).step
    x = _level_at_rest(yaw_rad=0.4)
    target = np.array([0.2, -0.15, 1.0])
    u = np.array([P.hover_thrust_n, 0.0, 0.0, 0.0, *target, 1.0])
    for _ in range(300):  # 3 s, slowest pole ≈ 1/K_yaw = 0.36 s
        x = step(x, u, 0.01)[0].full().ravel()
    np.testing.assert_allclose(x[[mdl.PHI, mdl.THETA, mdl.PSI]], target, atol=1e-3)
    np.testing.assert_allclose(_body_rates(x), 0.0, atol=1e-2)
