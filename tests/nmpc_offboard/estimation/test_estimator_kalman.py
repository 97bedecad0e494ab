"""Tests of the EKF algebra (nmpc_offboard.estimation.kalman): twins of filterpy's EKF and SciPy's χ²."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from nmpc_offboard import model as mdl
from nmpc_offboard.estimation.kalman import ModelEkf, chi2_quantile, covariance_problem
from nmpc_offboard.estimation.process import process_model_function
from nmpc_offboard.params import VehicleParams

P = VehicleParams()
SELECTIONS = [(mdl.X, mdl.Y, mdl.Z), (mdl.DX, mdl.DY, mdl.DZ), (mdl.DPSI,),
              (mdl.PHI, mdl.THETA, mdl.PSI, mdl.DPHI, mdl.DTHETA, mdl.DPSI),
              (mdl.DX, mdl.DY, mdl.DZ, mdl.DPSI)]


def _random_covariance(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(0.0, 0.3, (mdl.NX, mdl.NX))
    return A @ A.T + np.diag(rng.uniform(1e-4, 1.0, mdl.NX))


def _filterpy(x: np.ndarray, cov: np.ndarray) -> ExtendedKalmanFilter:
    f = ExtendedKalmanFilter(dim_x=mdl.NX, dim_z=1)
    f.x, f.P = x.copy(), cov.copy()
    return f


@pytest.fixture(scope="module")
def ekf() -> ModelEkf:
    return ModelEkf(process_model_function(P))


@pytest.mark.parametrize("idx", SELECTIONS)
def test_selection_update_matches_filterpys_joseph_update(ekf: ModelEkf, idx: tuple[int, ...]):
    rng = np.random.default_rng(len(idx))
    H = np.eye(mdl.NX)[list(idx)]
    for _ in range(5):
        x, cov = rng.normal(0.0, 1.0, mdl.NX), _random_covariance(rng)
        z, r = rng.normal(0.0, 1.0, len(idx)), rng.uniform(1e-4, 0.5, len(idx))
        ref = _filterpy(x, cov)
        ref.update(z, HJacobian=lambda _x: H, Hx=lambda xx: H @ xx, R=np.diag(r))
        ekf.x, ekf.P = x.copy(), cov.copy()
        nis = ekf.update_selected(idx, z, r)
        np.testing.assert_allclose(ekf.x, ref.x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ekf.P, ref.P, rtol=1e-9, atol=1e-12)
        assert nis == pytest.approx(float(ref.mahalanobis) ** 2, rel=1e-9)
        np.testing.assert_array_equal(ekf.P, ekf.P.T)  # exactly symmetric


def test_prediction_matches_filterpys_predict_with_the_model_jacobian(ekf: ModelEkf):
    rng = np.random.default_rng(7)
    fn = process_model_function(P)
    for dt in (0.004, 0.02, 0.1):
        x = mdl.hover_state((0.0, 0.0, 1.0), 0.3) + rng.normal(0.0, 0.1, mdl.NX)
        u = mdl.hover_virtual_input(P) + rng.normal(0.0, [0.5, 0.02, 0.02, 0.005, 10.0])
        cov, Q = _random_covariance(rng), np.diag(rng.uniform(0.0, 1e-3, mdl.NX))
        x_next, A = (v.full() for v in fn(x, u, dt))
        ref = _filterpy(x, cov)
        ref.F, ref.Q = A, Q
        ref.predict()  # P = F P Fᵀ + Q (its x prediction is F·x: the model's is compared below)
        ekf.x, ekf.P = x.copy(), cov.copy()
        ekf.predict_over(dt, u, Q)
        np.testing.assert_allclose(ekf.x, x_next.ravel(), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ekf.P, ref.P, rtol=1e-10, atol=1e-14)


def test_non_positive_definite_innovation_covariance_changes_nothing(ekf: ModelEkf):
    x = np.arange(mdl.NX, dtype=float)
    cov = np.eye(mdl.NX)
    cov[mdl.X, mdl.X] = -5.0  # S = P_xx + r < 0: the factorisation fails
    ekf.x, ekf.P = x.copy(), cov.copy()
    assert ekf.update_selected((mdl.X, mdl.Y, mdl.Z), np.zeros(3), np.full(3, 0.1)) == math.inf
    np.testing.assert_array_equal(ekf.x, x)
    np.testing.assert_array_equal(ekf.P, cov)


@pytest.mark.parametrize("dof", range(1, 13))
def test_chi2_quantile_is_scipys(dof: int):
    for p in (1e-6, 0.05, 0.5, 0.9, 0.99, 0.9999, 0.99999999):
        assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-10)


@pytest.mark.parametrize(("p", "dof"), [(0.0, 3), (1.0, 3), (math.nan, 3), (0.5, 0)])
def test_chi2_quantile_refuses_impossible_arguments(p: float, dof: int):
    with pytest.raises(ValueError):
        chi2_quantile(p, dof)


def test_covariance_problem_names_what_is_wrong():
    rng = np.random.default_rng(3)
    good = _random_covariance(rng)
    bounded = list(range(mdl.NX))
    assert covariance_problem(good, bounded, 1e6) == ""
    bad = good.copy()
    bad[2, 5] = np.nan
    assert covariance_problem(bad, bounded, 1e6) == "covariance not finite"
    bad = good.copy()
    bad[2, 5] += 1e-3
    assert covariance_problem(bad, bounded, 1e6) == "covariance not symmetric"
    w, V = np.linalg.eigh(good)
    for lam_min, verdict in ((-1e-3, "covariance not positive semi-definite"), (-1e-12, ""), (0.0, "")):
        w2 = w.copy()
        w2[0] = lam_min
        indefinite = V @ np.diag(w2) @ V.T
        indefinite = 0.5 * (indefinite + indefinite.T)
        assert covariance_problem(indefinite, bounded, 1e6) == verdict, lam_min
    trace = float(np.trace(good))
    assert covariance_problem(good, bounded, 0.5 * trace).startswith("covariance trace")
    assert covariance_problem(good, [0], 0.5 * trace) == ""  # only the bounded states count


def test_predict_and_update_replace_x_and_P_and_never_write_into_them(ekf: ModelEkf):
    """The estimator's snapshots hold x̂ and P by reference (no copies): ModelEkf must hand out
    new arrays on every step and leave the ones it held as they were."""
    rng = np.random.default_rng(11)
    ekf.x = mdl.hover_state((0.0, 0.0, 1.0), 0.3) + rng.normal(0.0, 0.01, mdl.NX)
    ekf.P = _random_covariance(rng)
    u = mdl.hover_virtual_input(P)
    Q = np.diag(rng.uniform(1e-6, 1e-4, mdl.NX))
    for idx in SELECTIONS:
        x_held, P_held = ekf.x, ekf.P
        x_copy, P_copy = x_held.copy(), P_held.copy()
        ekf.predict_over(0.02, u, Q)
        assert ekf.x is not x_held and ekf.P is not P_held
        np.testing.assert_array_equal(x_held, x_copy)
        np.testing.assert_array_equal(P_held, P_copy)
        x_held, P_held = ekf.x, ekf.P
        x_mid, P_mid = x_held.copy(), P_held.copy()
        ekf.update_selected(idx, x_held[list(idx)] + 0.01, np.full(len(idx), 1e-2))
        assert ekf.x is not x_held and ekf.P is not P_held
        np.testing.assert_array_equal(x_held, x_mid)
        np.testing.assert_array_equal(P_held, P_mid)
        assert ekf.P.flags.c_contiguous
