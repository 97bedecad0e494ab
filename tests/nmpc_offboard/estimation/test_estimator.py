"""Tests of the EKF (nmpc_offboard.estimation.ekf) against a simulated uncertain vehicle (19):
convergence, initialisation, the reduced set (20), heading, health, prediction, configuration.

The simulated vehicle and its telemetry: :mod:`tests.nmpc_offboard.estimation.simulation`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard import model as mdl
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.estimation.ekf import Estimator, EstimatorConfig, UpdateStatus
from nmpc_offboard.frames import wrap_to_pi
from tests.nmpc_offboard.estimation.simulation import (
    ANG,
    DT_S,
    NOISE,
    POS,
    RATES,
    RESISTANT_KA,
    VEL,
    P,
    _assert_unchanged,
    _converged_flight,
    _fly,
    _measure,
    _simulate,
)


# ---- convergence ----------------------------------------------------------------------------
@pytest.mark.parametrize("friction", [(0.0, 0.0, 0.0), RESISTANT_KA], ids=["noisy", "resistant"])
def test_full_set_converges_to_the_truth(friction):
    ts, xs, us = _simulate(6.0, seed=11, friction_per_s=friction)
    est = Estimator(P)
    est_x, _var, healthy = _fly(est, ts, xs, us, seed=12)
    after = ts > 1.0
    err = np.abs(est_x[after] - xs[after])
    err[:, mdl.PSI] = np.abs([wrap_to_pi(e) for e in est_x[after, mdl.PSI] - xs[after, mdl.PSI]])
    assert err[:, POS].max() < 0.05
    assert err[:, ANG].max() < 0.02
    assert err[:, VEL].max() < 0.15
    assert err[:, RATES].max() < 0.1
    assert all(np.array(healthy)[after]), est.health_reason
    c = est.counters
    assert c["rejected"] == 0
    assert c["attitude.fused"] + c["attitude.collected"] == len(ts)


def test_state_is_nan_and_unhealthy_until_attitude_and_position_arrive():
    est = Estimator(P)
    assert np.all(np.isnan(est.state)) and not est.healthy
    assert "not initialised" in est.health_reason
    r = est.update_attitude(1.0, [0.05, -0.02, 3.0], [0.1, 0.0, 0.2])
    assert r.status is UpdateStatus.COLLECTED and not est.initialised
    est.update_position(1.0, [1.0, 2.0, 3.0])
    assert est.initialised and est.time_s == 1.0
    x = est.state
    np.testing.assert_allclose(x[ANG], [0.05, -0.02, 3.0])
    np.testing.assert_allclose(x[RATES], [0.1, 0.0, 0.2])
    np.testing.assert_allclose(x[POS], [1.0, 2.0, 3.0])
    var = est.covariance_diagonal
    assert var[mdl.PHI] == pytest.approx(0.01**2) and var[mdl.X] == pytest.approx(0.02**2)
    assert var[mdl.DX] == pytest.approx(1.0)  # velocity not measured yet: the prior


def test_initialisation_ignores_a_stale_attitude():
    est = Estimator(P)
    est.update_attitude(0.0, [0.0, 0.0, 0.0])
    est.update_position(5.0, [0.0, 0.0, 1.0])  # the attitude is 5 s older: not used
    assert not est.initialised
    est.update_attitude(5.0, [0.0, 0.0, 1.0])
    assert est.initialised and est.state[mdl.PSI] == pytest.approx(1.0)


# ---- the reduced set (20) ---------------------------------------------------------------------
def test_paper20_tracks_velocity_and_yaw_rate_while_position_covariance_grows():
    ts, xs, us = _simulate(5.0, seed=21)
    cfg = EstimatorConfig(measurements="paper20", initial_state=tuple(xs[0]),
                          initial_std=(0.02, 0.05, 0.02, 0.05, 0.02, 0.05) + (0.05,) * 6)
    est = Estimator(P, cfg)
    est_x, est_var, healthy = _fly(est, ts, xs, us, seed=22)
    after = ts > 1.0
    assert np.abs(est_x[after][:, VEL] - xs[after][:, VEL]).max() < 0.15
    assert np.abs(est_x[after, mdl.DPSI] - xs[after, mdl.DPSI]).max() < 0.1
    for i in (mdl.X, mdl.Y, mdl.Z):  # unobservable under (20): the variance only grows
        assert np.all(np.diff(est_var[:, i]) > 0.0), mdl.STATE_NAMES[i]
        assert est_var[-1, i] > est_var[0, i] + 1e-4
    c = est.counters
    assert c["position.ignored"] == len(ts) and c["position.fused"] == 0
    assert c["rejected"] == 0
    assert all(np.array(healthy)[after]), est.health_reason


def test_paper20_accepts_the_four_vector_of_20():
    est = Estimator(P, EstimatorConfig(measurements="paper20"))
    assert est.update_reduced(0.0, [0.1, 0.0, 0.0, 0.2]).status is UpdateStatus.COLLECTED
    assert est.initialised
    np.testing.assert_allclose(est.state[[mdl.DX, mdl.DY, mdl.DZ, mdl.DPSI]], [0.1, 0.0, 0.0, 0.2])
    assert est.update_reduced(0.02, [0.1, 0.0, 0.0, 0.2]).status is UpdateStatus.FUSED
    assert est.update_attitude(0.04, [0.0, 0.0, 0.0]).status is UpdateStatus.IGNORED


# ---- heading continuity (erratum 9) ------------------------------------------------------------
def test_yaw_estimate_stays_continuous_through_several_turns():
    ts, xs, us = _simulate(8.0, seed=31, yaw_rate_rad_s=4.0)
    assert xs[-1, mdl.PSI] - xs[0, mdl.PSI] > 4 * 2 * math.pi  # more than four turns
    est = Estimator(P)
    est_x, _var, _h = _fly(est, ts, xs, us, seed=32)
    after = ts > 1.0
    # the estimate is the unwrapped heading itself, not a wrapped one
    assert np.abs(est_x[after, mdl.PSI] - xs[after, mdl.PSI]).max() < 0.02
    assert np.abs(np.diff(est_x[:, mdl.PSI])).max() < 4.0 * DT_S + 0.05
    assert est.counters["rejected"] == 0


# ---- health ----------------------------------------------------------------------------------------
def test_health_goes_false_when_measurements_stop_and_returns_when_they_resume():
    ts, xs, us = _simulate(3.0, seed=41)
    est = Estimator(P)
    rng = np.random.default_rng(42)
    for k in range(50):  # 1 s of telemetry
        _measure(est, ts[k], xs[k], rng)
        est.set_input(us[k], ts[k])
    assert est.healthy, est.health_reason
    gap_end = 85  # 0.7 s without telemetry (less than max_gap_s: no re-initialisation)
    for k in range(50, gap_end):
        e = est.predict_to(ts[k])
        est.set_input(us[k], ts[k])
    assert not e.healthy and "fused for" in e.reason
    assert not est.healthy
    _measure(est, ts[gap_end], xs[gap_end], rng)
    assert est.healthy, est.health_reason
    assert est.counters["gap_reinitialisations"] == 0


def test_a_long_gap_reinitialises_and_health_returns_after_settling():
    ts, xs, us = _simulate(4.0, seed=43)
    est = Estimator(P)
    rng = np.random.default_rng(44)
    for k in range(50):
        _measure(est, ts[k], xs[k], rng)
        est.set_input(us[k], ts[k])
    healthy = []
    for k in range(120, 200):  # 1.4 s later
        _measure(est, ts[k], xs[k], rng)
        healthy.append(est.healthy)
        est.set_input(us[k], ts[k])
    assert est.counters["gap_reinitialisations"] == 1 and est.counters["initialisations"] == 2
    assert not healthy[0] and healthy[-1]
    assert np.abs(est.state[POS] - xs[199, POS]).max() < 0.05


def test_health_goes_false_on_divergence_and_the_filter_recovers():
    ts, xs, us = _simulate(3.5, seed=45)
    est = Estimator(P)
    rng = np.random.default_rng(46)
    for k in range(100):
        _measure(est, ts[k], xs[k], rng)
        est.set_input(us[k], ts[k])
    assert est.healthy, est.health_reason
    shift = np.array([1.0, -0.5, 0.0])  # the vehicle's own position estimate was reset
    limit = est.config.max_consecutive_rejections
    statuses, reasons = [], []
    for k in range(100, len(ts)):
        _measure(est, ts[k], xs[k], rng, kinds=("attitude", "velocity"))
        pos = xs[k, POS] + shift + rng.normal(0.0, NOISE["pos"], 3)
        statuses.append(est.update_position(ts[k], pos).status)
        reasons.append(est.health_reason)
        est.set_input(us[k], ts[k])
    assert statuses[:limit] == [UpdateStatus.INNOVATION_GATE] * limit
    assert "diverging" in reasons[limit - 1]
    assert statuses[limit] is UpdateStatus.RECOVERED
    assert set(statuses[limit + 1:]) == {UpdateStatus.FUSED}
    assert reasons[-1] == "" and est.healthy
    assert est.counters["recoveries"] == 1
    np.testing.assert_allclose(est.state[POS], xs[-1, POS] + shift, atol=0.05)


def test_health_flags_inconsistent_innovations_and_clears_when_they_are_consistent_again():
    ts, xs, us = _simulate(6.0, seed=47)
    est = Estimator(P, EstimatorConfig(max_mean_nis=2.0))
    rng = np.random.default_rng(48)
    sigma = np.zeros(mdl.NX)
    sigma[ANG], sigma[RATES], sigma[POS], sigma[VEL] = (NOISE["angle"], NOISE["rate"], NOISE["pos"],
                                                        NOISE["vel"])
    reasons = []
    for k, t in enumerate(ts):
        noisy = 2.0 <= t < 4.0  # telemetry noise 1.8 times the configured σ (3.25 times R)
        _measure(est, t, xs[k] + (rng.normal(0.0, 1.5 * sigma) if noisy else 0.0), rng, strict=False)
        reasons.append(est.health_reason)
        est.set_input(us[k], t)
    at = {t: reasons[k] for k, t in enumerate(np.round(ts, 2))}
    assert at[1.98] == ""
    assert "innovations inconsistent" in at[3.98]
    assert at[5.98] == ""


def test_a_vehicle_clock_restart_reinitialises_the_filter():
    est, x, t = _converged_flight(1.0)
    n = est.config.clock_reset_after
    statuses = [est.update_position(0.01 * k, x[POS]).status for k in range(n)]
    assert statuses[:-1] == [UpdateStatus.OUT_OF_ORDER] * (n - 1)
    assert statuses[-1] is UpdateStatus.COLLECTED
    assert est.counters["clock_resets"] == 1 and not est.initialised
    est.update_attitude(0.01 * n, x[ANG])
    assert est.initialised and est.time_s == pytest.approx(0.01 * n)


# ---- prediction and inputs ---------------------------------------------------------------------
def test_predict_to_does_not_advance_the_filter_unless_asked():
    est, x, t = _converged_flight()
    e = est.predict_to(t + 0.05)
    assert e.predicted_s == pytest.approx(0.05) and est.time_s == t
    assert est.update_position(t + 0.02, x[POS]).accepted  # older than t + 0.05
    est.predict_to(t + 0.1, commit=True)
    assert est.time_s == pytest.approx(t + 0.1)
    assert est.update_position(t + 0.08, x[POS]).status is UpdateStatus.OUT_OF_ORDER
    far = est.predict_to(t + 10.0)
    assert far.predicted_s == pytest.approx(est.config.max_prediction_s) and not far.healthy


def test_prediction_follows_the_input_history_like_the_model():
    est = Estimator(P)
    x0 = mdl.hover_state((0.0, 0.0, 1.0), 0.5)
    est.reset(x0, np.full(mdl.NX, 1e-4), t_s=0.0)
    u_a = mdl.hover_virtual_input(P) + np.array([0.5, 0.01, -0.01, 0.002, 0.0])
    u_b = mdl.hover_virtual_input(P) + np.array([-0.3, -0.02, 0.0, 0.0, 0.0])
    est.set_input(u_a, 0.0)
    est.set_input(u_b, 0.07)
    e = est.predict_to(0.15)
    f = lambda xx, uu: mdl.continuous_dynamics(xx, uu, P)  # noqa: E731
    x = mdl.discrete_step(f, x0, u_a, 0.07, "rk4", 4)  # steps ≤ max_step_s = 0.02
    x = mdl.discrete_step(f, x, u_b, 0.08, "rk4", 4)
    np.testing.assert_allclose(e.state, x, rtol=1e-9, atol=1e-12)


# ---- public interface and errors ---------------------------------------------------------------
def test_the_public_names_import_from_the_ekf_module():
    from nmpc_offboard.estimation import ekf

    assert sorted(ekf.__all__) == ["Estimate", "Estimator", "EstimatorConfig", "Health", "KINDS",
                                   "UpdateResult", "UpdateStatus", "process_model_function"]
    assert all(hasattr(ekf, name) for name in ekf.__all__)


@pytest.mark.parametrize(("field", "value"), [
    ("measurements", "some"), ("max_step_s", -0.01), ("position_std_m", math.nan),
    ("gate_probability", 1.0), ("max_consecutive_rejections", 0), ("nis_window", 2.5),
    ("initial_std", (1.0,) * 11), ("initial_state", (0.0,) * 11 + (math.inf,)),
    ("inner_loop", "position"), ("inner_loop", None), ("rate_time_constant_s", 0.0),
    ("rate_time_constant_s", math.inf), ("attitude_gains_per_s", (6.5, 6.5)),
    ("attitude_gains_per_s", (6.5, 0.0, 2.8)), ("attitude_gains_per_s", "abc"),
])
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ParamsError) as info:
        EstimatorConfig(**{field: value})
    assert field in str(info.value)


def test_programming_errors_raise_clear_errors():
    est = Estimator(P)
    with pytest.raises(ParamsError, match="u_tilde"):
        est.set_input([1.0, 2.0])
    with pytest.raises(ParamsError, match="u_tilde"):
        est.set_input([np.nan] * 5)
    with pytest.raises(ParamsError, match="P0"):
        est.reset(np.zeros(mdl.NX), -np.eye(mdl.NX))
    with pytest.raises(ParamsError, match="t_s"):
        est.predict_to(math.nan)
    with pytest.raises(ParamsError, match="u_tilde"):
        est.set_input("hover")
    with pytest.raises(ParamsError, match="std_m"):
        est.update_position(0.0, [0.0, 0.0, 0.0], std_m=-1.0)
    with pytest.raises(ParamsError, match="std_m_s"):
        est.update_velocity(0.0, [0.0, 0.0, 0.0], std_m_s="small")


def test_a_failed_reset_leaves_the_filter_as_it_was():
    est, _x, t = _converged_flight(1.0)
    before = (est.state, est.covariance, est.time_s)
    with pytest.raises(ParamsError, match="x0"):
        est.reset([0.0] * 11)
    with pytest.raises(ParamsError, match="P0"):
        est.reset(np.zeros(mdl.NX), "diagonal")
    assert est.initialised
    _assert_unchanged(est, before)
    est.reset()
    assert not est.initialised and "not initialised" in est.health_reason


def test_a_reset_to_a_state_without_a_time_starts_at_the_next_measurement():
    est = Estimator()
    x0 = mdl.hover_state([1.0, 2.0, 3.0], 0.2)
    est.reset(x0)
    assert est.initialised and est.time_s is None
    r = est.update_position(5.0, [1.0, 2.0, 3.0])
    assert r.status is UpdateStatus.FUSED and est.time_s == pytest.approx(5.0)
    np.testing.assert_allclose(est.state[[mdl.X, mdl.Y, mdl.Z]], [1.0, 2.0, 3.0], atol=1e-6)
    assert np.isfinite(est.predict_to(5.1).state).all()

def test_a_gated_update_and_an_uncommitted_prediction_leave_x_and_P_bit_identical():
    est, x, t = _converged_flight()
    before = (est.state, est.covariance, est.time_s)
    est.predict_to(t + 0.05)
    _assert_unchanged(est, before)
    r = est.update_velocity(t + 0.02, x[VEL] + 5.0)
    assert r.status is UpdateStatus.INNOVATION_GATE
    _assert_unchanged(est, before)
    est.predict_to(t + 0.05)
    _assert_unchanged(est, before)
