"""Tests of the process model (nmpc_offboard.estimation.process): the CasADi Jacobian, the process
noise and the input history.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from hypothesis import given, settings
from hypothesis import strategies as st

from nmpc_offboard import model as mdl
from nmpc_offboard.estimation.process import InputHistory, ProcessNoise, process_model_function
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
