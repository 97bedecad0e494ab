"""Tests of the EKF (nmpc_offboard.estimation.ekf) against a simulated uncertain vehicle (19).

The truth is (19) with angular-acceleration noise ω (σ² = 0.05, held per 20 ms sample) and, in
one test, the resistant scenario's friction, flown by a small attitude/altitude feedback law whose
commands the estimator is told (known inputs). Measurements are taken at 50 Hz with seeded noise,
in the paper's frames, yaw wrapped to (−π, π] as telemetry reports it.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from hypothesis import given, settings
from hypothesis import strategies as st

from nmpc_offboard import model as mdl
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.estimation.ekf import Estimator, EstimatorConfig, UpdateStatus, process_model_function
from nmpc_offboard.estimation.process import InputHistory, ProcessNoise
from nmpc_offboard.frames import wrap_to_pi
from nmpc_offboard.params import VehicleParams

P = VehicleParams()
DT_S = 0.02  # 50 Hz telemetry and control
NOISE = {"angle": 0.01, "rate": 0.02, "pos": 0.02, "vel": 0.05}
RESISTANT_KA = (2.91, 2.91, 4.36)  # K_a^x, K_a^y, K_a^z of §5
POS, VEL = [mdl.X, mdl.Y, mdl.Z], [mdl.DX, mdl.DY, mdl.DZ]
ANG, RATES = [mdl.PHI, mdl.THETA, mdl.PSI], [mdl.DPHI, mdl.DTHETA, mdl.DPSI]


def _truth_step_function() -> ca.Function:
    """x(t+DT) of the uncertain model (19): 10 RK4 substeps, ω and ũ held over the sample."""
    x, u = ca.SX.sym("x", mdl.NX), ca.SX.sym("u", mdl.NU_VIRTUAL)
    ka, w = ca.SX.sym("ka", 3), ca.SX.sym("w", 3)
    f = lambda xx, uu: mdl.continuous_dynamics(xx, uu, P, ka, w, None)  # noqa: E731
    return ca.Function("truth", [x, u, ka, w], [mdl.discrete_step(f, x, u, DT_S, "rk4", 10)])


TRUTH_STEP = _truth_step_function()


def _command(x: np.ndarray, t_s: float, yaw_rate_rad_s: float) -> np.ndarray:
    """A hover at 1 m with roll/pitch sweeps and a yaw rate, through the rotor limits (3)."""
    phi_ref, theta_ref = 0.2 * math.sin(2.0 * t_s), 0.15 * math.sin(1.5 * t_s)
    u1 = P.mass_kg * (P.gravity_m_s2 + 4.0 * (1.0 - x[mdl.Z]) - 3.0 * x[mdl.DZ])
    u1 /= math.cos(x[mdl.PHI]) * math.cos(x[mdl.THETA])
    u2 = (40.0 * (phi_ref - x[mdl.PHI]) - 10.0 * x[mdl.DPHI]) / P.b1
    u3 = (40.0 * (theta_ref - x[mdl.THETA]) - 10.0 * x[mdl.DTHETA]) / P.b2
    u4 = 5.0 * (yaw_rate_rad_s - x[mdl.DPSI]) / P.b3
    w2 = np.clip(mdl.omega_squared_from_forces([u1, u2, u3, u4], P), 0.0, P.omega_max**2)
    return mdl.virtual_inputs(np.sqrt(w2), P)


def _simulate(duration_s: float, seed: int, yaw_rate_rad_s: float = 0.5,
              friction_per_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
              x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, true states at those times and the inputs applied from each of them."""
    rng = np.random.default_rng(seed)
    n = round(duration_s / DT_S)
    ts = np.arange(n) * DT_S
    xs, us = np.zeros((n, mdl.NX)), np.zeros((n, mdl.NU_VIRTUAL))
    x = mdl.hover_state((0.3, -0.2, 1.0), 3.0) if x0 is None else x0.copy()
    for k in range(n):
        xs[k] = x
        us[k] = _command(x, ts[k], yaw_rate_rad_s)
        w = rng.normal(0.0, math.sqrt(0.05), 3)  # (19a-c), erratum 7
        x = TRUTH_STEP(x, us[k], friction_per_s, w).full().ravel()
    return ts, xs, us


def _measure(est: Estimator, t_s: float, x: np.ndarray, rng: np.random.Generator,
             kinds: tuple[str, ...] = ("attitude", "position", "velocity"), strict: bool = True) -> None:
    """Noisy measurements of ``x``; with ``strict``, attitude and velocity must be accepted."""
    results = []
    if "attitude" in kinds:
        angles = x[ANG] + rng.normal(0.0, NOISE["angle"], 3)
        angles[2] = wrap_to_pi(angles[2])  # telemetry reports (−π, π]
        rates = x[RATES] + rng.normal(0.0, NOISE["rate"], 3)
        results.append(est.update_attitude(t_s, angles, rates))
    if "position" in kinds:
        est.update_position(t_s, x[POS] + rng.normal(0.0, NOISE["pos"], 3))
    if "velocity" in kinds:
        results.append(est.update_velocity(t_s, x[VEL] + rng.normal(0.0, NOISE["vel"], 3)))
    assert not strict or all(r.accepted for r in results), results


def _fly(est: Estimator, ts: np.ndarray, xs: np.ndarray, us: np.ndarray, seed: int,
         kinds: tuple[str, ...] = ("attitude", "position", "velocity")
         ) -> tuple[np.ndarray, np.ndarray, list[bool]]:
    """Feed the measurements, take x̂ at each control instant, apply the command."""
    rng = np.random.default_rng(seed)
    est_x, est_var, healthy = [], [], []
    for k, t in enumerate(ts):
        _measure(est, float(t), xs[k], rng, kinds)
        e = est.predict_to(float(t))
        est_x.append(e.state)
        est_var.append(e.covariance_diagonal)
        healthy.append(e.healthy)
        est.set_input(us[k], float(t))
    return np.array(est_x), np.array(est_var), healthy


def _converged_flight(duration_s: float = 2.0, seed: int = 3) -> tuple[Estimator, np.ndarray, float]:
    ts, xs, us = _simulate(duration_s, seed)
    est = Estimator(P)
    _fly(est, ts, xs, us, seed + 1)
    return est, xs[-1], float(ts[-1])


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


# ---- rejections ---------------------------------------------------------------------------------
def _assert_unchanged(est: Estimator, before: tuple[np.ndarray, np.ndarray, float]) -> None:
    np.testing.assert_array_equal(est.state, before[0])
    np.testing.assert_array_equal(est.covariance, before[1])
    assert est.time_s == before[2]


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


# ---- configuration and programming errors -------------------------------------------------------
@pytest.mark.parametrize(("field", "value"), [
    ("measurements", "some"), ("max_step_s", -0.01), ("position_std_m", math.nan),
    ("gate_probability", 1.0), ("max_consecutive_rejections", 0), ("nis_window", 2.5),
    ("initial_std", (1.0,) * 11), ("initial_state", (0.0,) * 11 + (math.inf,)),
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
