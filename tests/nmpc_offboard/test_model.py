"""The model (2)/(19) and (3): analytic checks, an independent twin and exact derivatives."""

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nmpc_offboard.model import (
    NX,
    continuous_dynamics,
    discrete_model_function,
    discrete_step,
    hover_state,
    nominal_dynamics_function,
    uncertain_dynamics_function,
    virtual_inputs,
)
from nmpc_offboard.params import VehicleParams

P = VehicleParams()


def hand_written_rhs(x, omega, ka=(0, 0, 0), w=(0, 0, 0)):
    """An independent evaluation of (19) straight from the paper, with erratum 6 (friction)."""
    phi, dphi, th, dth, psi, dpsi, z, dz, xx, dx, y, dy = x
    Ixx, Iyy, Izz, Jr, l = 7.5e-3, 7.5e-3, 1.3e-2, 6e-5, 0.23
    b, d, m, g = 3.13e-5, 7.5e-7, 0.65, 9.81
    o1, o2, o3, o4 = omega
    U1 = b * (o1**2 + o2**2 + o3**2 + o4**2)
    U2 = b * (o2**2 - o4**2)
    U3 = b * (-(o1**2) + o3**2)
    U4 = d * (-(o1**2) + o2**2 - o3**2 + o4**2)
    Or = -o1 + o2 - o3 + o4
    return np.array([
        dphi,
        dth * dpsi * (Iyy - Izz) / Ixx + dth * Jr / Ixx * Or + l / Ixx * U2 + w[0],
        dth,
        dphi * dpsi * (Izz - Ixx) / Iyy - dphi * Jr / Iyy * Or + l / Iyy * U3 + w[1],
        dpsi,
        dphi * dth * (Ixx - Iyy) / Izz + U4 / Izz + w[2],
        dz,
        -ka[2] * dz - g + math.cos(phi) * math.cos(th) * U1 / m,
        dx,
        -ka[0] * dx + (math.cos(phi) * math.sin(th) * math.cos(psi)
                       + math.sin(phi) * math.sin(psi)) * U1 / m,
        dy,
        -ka[1] * dy + (math.cos(phi) * math.sin(th) * math.sin(psi)
                       - math.sin(phi) * math.cos(psi)) * U1 / m,
    ])


def random_state(rng):
    x = rng.normal(size=NX)
    x[[0, 2]] = rng.uniform(-1.2, 1.2, size=2)
    x[4] = rng.uniform(-7, 7)
    return x


def test_hover_is_an_equilibrium():
    u = virtual_inputs(np.full(4, P.hover_omega_rad_s), P)
    assert np.allclose(continuous_dynamics(hover_state((1, 2, 3), 0.4), u, P), 0.0, atol=1e-12)


def test_numeric_dynamics_match_hand_written_twin():
    rng = np.random.default_rng(1)
    for _ in range(200):
        x = random_state(rng)
        omega = rng.uniform(0, 400, size=4)
        ka = rng.uniform(0, 5, size=3)
        w = rng.normal(size=3)
        got = continuous_dynamics(x, virtual_inputs(omega, P), P, ka, w)
        assert got == pytest.approx(hand_written_rhs(x, omega, ka, w), rel=1e-12, abs=1e-12)


def test_symbolic_dynamics_match_numeric():
    rng = np.random.default_rng(2)
    f = uncertain_dynamics_function(P)
    for _ in range(50):
        x = random_state(rng)
        u = virtual_inputs(rng.uniform(0, 400, size=4), P)
        ka, w, wind = rng.uniform(0, 5, 3), rng.normal(size=3), rng.normal(size=3)
        sym = np.asarray(f(x, u, ka, w, wind)).ravel()
        num = continuous_dynamics(x, u, P, ka, w, wind)
        assert sym == pytest.approx(num, rel=1e-12, abs=1e-12)


def test_symbolic_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", 5)
    jac = ca.Function("J", [xs, us], [ca.jacobian(continuous_dynamics(xs, us, P), ca.vertcat(xs, us))])
    for _ in range(20):
        x = random_state(rng)
        u = virtual_inputs(rng.uniform(100, 350, size=4), P)
        J = np.asarray(jac(x, u))
        z0 = np.concatenate([x, u])
        fd = np.zeros_like(J)
        for j in range(z0.size):
            h = 1e-6 * max(1.0, abs(z0[j]))
            zp, zm = z0.copy(), z0.copy()
            zp[j] += h
            zm[j] -= h
            fd[:, j] = (continuous_dynamics(zp[:NX], zp[NX:], P)
                        - continuous_dynamics(zm[:NX], zm[NX:], P)) / (2 * h)
        assert J == pytest.approx(fd, rel=1e-5, abs=1e-6)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0, 400), min_size=4, max_size=4))
def test_virtual_inputs_symbolic_equals_numeric(omega):
    w = ca.SX.sym("w", 4)
    f = ca.Function("u", [w], [virtual_inputs(w, P)])
    assert np.asarray(f(omega)).ravel() == pytest.approx(virtual_inputs(omega, P), abs=1e-9)


def test_rk4_converges_at_fourth_order_and_euler_at_first():
    f = nominal_dynamics_function(P)
    x0 = hover_state()
    x0[[1, 3, 5, 7, 9, 11]] = [0.5, -0.3, 0.2, 1.0, 0.5, -0.5]
    u = virtual_inputs(np.array([230.0, 240.0, 220.0, 215.0]), P)
    fn = lambda x, uu: np.asarray(f(x, uu)).ravel()  # noqa: E731
    ref = discrete_step(fn, x0, u, 0.4, "rk4", substeps=4000)
    err = {}
    for method in ("rk4", "euler"):
        e = [np.linalg.norm(discrete_step(fn, x0, u, 0.4, method, n) - ref) for n in (10, 20)]
        err[method] = e[0] / e[1]
    assert err["rk4"] == pytest.approx(16.0, rel=0.2)
    assert err["euler"] == pytest.approx(2.0, rel=0.2)


def test_discrete_model_function_is_rk4_by_default():
    F = discrete_model_function(P, 0.1)
    x0 = hover_state()
    x0[5] = 0.3
    u = virtual_inputs(np.full(4, 230.0), P)
    fn = lambda x, uu: continuous_dynamics(x, uu, P)  # noqa: E731
    assert np.asarray(F(x0, u)).ravel() == pytest.approx(discrete_step(fn, x0, u, 0.1), abs=1e-12)


def test_friction_opposes_velocity():
    x = hover_state()
    x[9] = 2.0  # moving east
    u = virtual_inputs(np.full(4, P.hover_omega_rad_s), P)
    xdot = continuous_dynamics(x, u, P, friction_per_s=(2.91, 2.91, 4.36))
    assert xdot[9] == pytest.approx(-2.91 * 2.0)
