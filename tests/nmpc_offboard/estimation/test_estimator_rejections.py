"""Tests of what the EKF (nmpc_offboard.estimation.ekf) refuses, and how it counts it: time
order, duplicates, bad values, jumps, outliers, junk, late measurements.

The simulated vehicle and its telemetry: :mod:`tests.nmpc_offboard.estimation.simulation`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nmpc_offboard.estimation.ekf import Estimator, EstimatorConfig, UpdateStatus
from tests.nmpc_offboard.estimation.simulation import (
    ANG,
    NOISE,
    POS,
    VEL,
    P,
    _assert_unchanged,
    _converged_flight,
    _measure,
    _simulate,
)


def test_out_of_order_and_duplicate_measurements_are_rejected_and_counted():
    est, x, t = _converged_flight()
    before = (est.state, est.covariance, est.time_s)
    pos = x[POS]
    assert est.update_position(t - 0.05, pos).status is UpdateStatus.OUT_OF_ORDER
    assert est.update_attitude(t - 0.001, x[ANG]).status is UpdateStatus.OUT_OF_ORDER
    assert est.update_position(t, pos).status is UpdateStatus.DUPLICATE
    assert est.update_velocity(t, x[VEL]).status is UpdateStatus.DUPLICATE
    _assert_unchanged(est, before)
    c = est.counters
    assert c["rejected.out_of_order"] == 2 and c["position.out_of_order"] == 1
    assert c["rejected.duplicate"] == 2 and c["rejected"] == 4
    # the same time with another kind is not a duplicate
    assert est.update_position(t + 0.02, pos).accepted
    assert est.update_velocity(t + 0.02, x[VEL]).accepted


@pytest.mark.parametrize(("call", "status"), [
    (lambda e, t: e.update_position(t, [np.nan, 0.0, 1.0]), UpdateStatus.NOT_FINITE),
    (lambda e, t: e.update_position(math.inf, [0.0, 0.0, 1.0]), UpdateStatus.NOT_FINITE),
    (lambda e, t: e.update_attitude(t, [0.0, 0.0, 0.0], [0.0, math.inf, 0.0]), UpdateStatus.NOT_FINITE),
    (lambda e, t: e.update_position(t, [0.0, 1.0]), UpdateStatus.WRONG_SHAPE),
    (lambda e, t: e.update_velocity(t, "fast"), UpdateStatus.WRONG_SHAPE),
    (lambda e, t: e.update_attitude(t, [0.0, 0.0, 0.0], [60.0, 0.0, 0.0]), UpdateStatus.IMPLAUSIBLE),
    (lambda e, t: e.update_attitude(t, [4.0, 0.0, 0.0]), UpdateStatus.IMPLAUSIBLE),
    (lambda e, t: e.update_velocity(t, [80.0, 0.0, 0.0]), UpdateStatus.IMPLAUSIBLE),
    (lambda e, t: e.update_position(t, [1e6, 0.0, 0.0]), UpdateStatus.IMPLAUSIBLE),
])
def test_bad_values_are_rejected_per_reason_without_changing_the_state(call, status):
    est, _x, t = _converged_flight(1.0)
    before = (est.state, est.covariance, est.time_s)
    result = call(est, t + 0.02)
    assert result.status is status and not result.accepted
    _assert_unchanged(est, before)
    assert est.counters[f"rejected.{status.value}"] == 1 and est.counters["rejected"] == 1


def test_an_implausible_sample_stamped_ahead_does_not_advance_the_clock():
    est, x, t = _converged_flight(1.0)
    assert est.update_position(t + 0.8, [1e6, 0.0, 0.0]).status is UpdateStatus.IMPLAUSIBLE
    assert est.update_attitude(t + 0.8, [4.0, 0.0, 0.0]).status is UpdateStatus.IMPLAUSIBLE
    # the genuine samples that follow are fused, and the estimate is judged at their time
    assert est.update_position(t + 0.02, x[POS]).accepted
    assert est.update_attitude(t + 0.02, x[ANG]).accepted
    assert est.healthy, est.health_reason


def test_a_position_jump_and_an_outlier_are_gated():
    est, x, t = _converged_flight()
    before = (est.state, est.covariance, est.time_s)
    pos = x[POS] + x[VEL] * 0.02
    r = est.update_position(t + 0.02, pos + np.array([8.0, 0.0, 0.0]))
    assert r.status is UpdateStatus.JUMP
    r = est.update_position(t + 0.04, pos + np.array([0.0, 0.0, 0.5]))  # 25 σ: inside the jump gate
    assert r.status is UpdateStatus.INNOVATION_GATE and r.nis > 100.0 and r.dof == 3
    _assert_unchanged(est, before)
    assert est.healthy, est.health_reason  # one outlier is not divergence
    assert est.counters["rejected.jump"] == 1 and est.counters["rejected.innovation_gate"] == 1


_JUNK = st.one_of(
    st.none(), st.text(max_size=3), st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=2)),
             max_size=5),
)


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(["attitude", "position", "velocity", "reduced"]), t=_JUNK, value=_JUNK)
def test_junk_telemetry_never_raises_and_never_corrupts_the_state(kind, t, value):
    est = Estimator(P)
    est.update_attitude(0.0, [0.0, 0.0, 0.5], [0.0, 0.0, 0.0])
    est.update_position(0.0, [0.0, 0.0, 1.0])
    call = {"attitude": est.update_attitude, "position": est.update_position,
            "velocity": est.update_velocity, "reduced": est.update_reduced}[kind]
    result = call(t, value)
    assert isinstance(result.status, UpdateStatus)
    assert np.all(np.isfinite(est.state)) and np.all(np.isfinite(est.covariance))


@pytest.mark.parametrize("tolerance_s", [0.0, 0.025])
def test_late_positions_are_rejected_or_carried_forward_as_configured(tolerance_s):
    """Positions arrive one sample late, after the next attitude and velocity."""
    ts, xs, us = _simulate(3.0, seed=61)
    est = Estimator(P, EstimatorConfig(late_tolerance_s=tolerance_s))
    rng = np.random.default_rng(62)
    errors = []
    for k in range(len(ts)):
        _measure(est, ts[k], xs[k], rng, kinds=("attitude", "velocity"), strict=k > 0)
        if k > 0:
            r = est.update_position(ts[k - 1], xs[k - 1, POS] + rng.normal(0.0, NOISE["pos"], 3))
            if k > 1:
                assert r.status is (UpdateStatus.FUSED if tolerance_s else UpdateStatus.OUT_OF_ORDER)
        errors.append(np.abs(est.state[POS] - xs[k, POS]).max())
        est.set_input(us[k], ts[k])
    c = est.counters
    if tolerance_s:
        assert c["late_carried_forward"] == len(ts) - 2 and c["rejected"] == 0
        assert max(errors[50:]) < 0.05 and est.healthy
    else:
        assert c["rejected.out_of_order"] == len(ts) - 1 and c["clock_resets"] == 0
        assert not est.healthy and "position" in est.health_reason

