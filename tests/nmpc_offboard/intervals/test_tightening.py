"""Prediction-error margins are sound against the uncertain model (19); bounds are tightened."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.errors import InfeasibleError, ParamsError
from nmpc_offboard.intervals.tightening import (
    ModelErrorBounds,
    StateConstraints,
    lipschitz_matrix,
    prediction_error_margins,
    tighten_bounds,
)
from nmpc_offboard.model import (
    DPHI,
    DPSI,
    DTHETA,
    DX,
    DY,
    DZ,
    NX,
    PHI,
    PSI,
    THETA,
    Z,
    continuous_dynamics,
    discrete_model_function,
    rk4_step,
)
from nmpc_offboard.params import VehicleParams

P = VehicleParams()
DT_S, HORIZON, FINE_S = 0.1, 10, 0.002
RATES = [DPHI, DTHETA, DPSI]
E0 = np.array([0.01, 0.02] * 3 + [0.02, 0.05] * 3)
KA_MAX = np.array([2.91, 2.91, 4.36])  # the resistant scenario of §5 (x, y, z)
BOUNDS = ModelErrorBounds(
    friction_max_per_s=KA_MAX, disturbance_max_rad_s2=0.5, initial_error=E0,
    rate_max_rad_s=1.5, tilt_max_rad=0.6, speed_max_m_s=2.0, omega_r_max_rad_s=300.0,
    thrust_max_n=9.0,
)
F_NOMINAL = discrete_model_function(P, DT_S, "rk4")


def _run(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True (19) with random friction/disturbances (RK4, 2 ms) vs the nominal discrete model."""
    rng = np.random.default_rng(seed)
    x0 = np.zeros(NX)
    x0[[PHI, THETA, PSI]] = rng.uniform(-0.06, 0.06, 3)
    x0[RATES] = rng.uniform(-0.2, 0.2, 3)
    x0[[DZ, DX, DY]] = rng.uniform(-0.3, 0.3, 3)
    x0[[Z, 8, 10]] = rng.uniform(-1.0, 1.0, 3)
    u_seq = np.column_stack([
        P.hover_thrust_n * rng.uniform(0.95, 1.05, HORIZON),
        rng.uniform(-0.01, 0.01, (HORIZON, 2)),  # U2, U3 (N)
        rng.uniform(-0.002, 0.002, HORIZON),  # U4 (N·m)
        rng.uniform(-100.0, 100.0, HORIZON),  # Ω_r (rad/s)
    ])
    ka = rng.uniform(0.0, 1.0, 3) * KA_MAX
    x_true = x0 + rng.uniform(-1.0, 1.0, NX) * E0
    x_nom = x0.copy()
    errors, true_path, nom_path = [], [x_true], [x_nom]
    n_fine = round(DT_S / FINE_S)
    for u in u_seq:
        for _ in range(n_fine):  # disturbance piecewise constant per fine step, worst-case size
            w = rng.choice([-0.5, 0.5], 3) * rng.uniform(0.5, 1.0)
            x_true = rk4_step(lambda x, uu, w=w: continuous_dynamics(x, uu, P, ka, w), x_true, u,
                              FINE_S)
            true_path.append(x_true)
        x_nom = np.asarray(F_NOMINAL(x_nom, u)).ravel()
        nom_path.append(x_nom)
        errors.append(np.abs(x_true - x_nom))
    return np.array(errors), np.array(true_path), np.array(nom_path)


def test_margins_enclose_the_true_prediction_error_for_many_seeds():
    margins = prediction_error_margins(P, BOUNDS, DT_S, HORIZON)
    assert margins.shape == (HORIZON, NX)
    worst_ratio = 0.0
    for seed in range(25):
        err, true_path, nom_path = _run(seed)
        # The nominal envelope assumed by BOUNDS held (otherwise the test would prove nothing);
        # it is checked at the samples only, hence the 10 % headroom.
        assert np.max(np.abs(nom_path[:, RATES])) <= 1.5 * 0.9
        assert np.max(np.abs(nom_path[:, [PHI, THETA]])) <= 0.6 * 0.9
        assert np.max(np.abs(nom_path[:, [DX, DY, DZ]])) <= 2.0 * 0.9
        assert np.all(np.isfinite(true_path))
        assert np.all(err <= margins), f"seed {seed}: {np.argwhere(err > margins)}"
        worst_ratio = max(worst_ratio, float(np.max(err / margins)))
    assert worst_ratio > 0.01  # the margins are not vacuous


def test_no_uncertainty_no_margin_and_margins_grow():
    zero = prediction_error_margins(P, ModelErrorBounds(), DT_S, 5)
    assert np.all(zero < 1e-9)
    m = prediction_error_margins(P, BOUNDS, DT_S, HORIZON)
    assert np.all(np.diff(m, axis=0) >= 0.0)
    # A pure yaw disturbance (a5 = 0 for Ixx = Iyy) integrates twice: ψ margin = ω t²/2.
    # With no rates and no Ω_r in the envelope, the attitude axes decouple.
    yaw_only = ModelErrorBounds(disturbance_max_rad_s2=(0.0, 0.0, 0.4), rate_max_rad_s=0.0,
                                omega_r_max_rad_s=0.0)
    m = prediction_error_margins(P, yaw_only, DT_S, 10)
    assert m[-1, PSI] == pytest.approx(0.5 * 0.4 * 1.0**2, rel=1e-6)
    assert m[-1, DPSI] == pytest.approx(0.4 * 1.0, rel=1e-6)
    assert m[-1, Z] < 1e-9 and m[-1, PHI] < 1e-9 and m[-1, 8] > 0.0  # ψ tilts thrust in x, y


def test_friction_only_bounds_the_velocity_error_linearly():
    b = ModelErrorBounds(friction_max_per_s=(0.0, 0.0, 2.0), speed_max_m_s=(0.0, 0.0, 1.0))
    m = prediction_error_margins(P, b, DT_S, 10)
    assert m[-1, DZ] == pytest.approx(2.0 * 1.0 * 1.0, rel=1e-6)  # K·v·t
    assert m[-1, Z] == pytest.approx(0.5 * 2.0 * 1.0, rel=1e-6)


def test_lipschitz_matrix_is_non_negative_and_uses_the_envelope():
    L = lipschitz_matrix(P, BOUNDS)
    assert np.all(L >= 0.0)
    assert L[DZ, PHI] == pytest.approx(9.0 / P.mass_kg * math.sin(0.6))
    assert L[DX, PSI] == pytest.approx(9.0 / P.mass_kg)
    assert L[DPHI, DTHETA] == pytest.approx(abs(P.a1) * 1.5 + abs(P.a2) * 300.0)


def test_bad_bounds_are_rejected():
    with pytest.raises(ParamsError):
        ModelErrorBounds(friction_max_per_s=(-1.0, 0.0, 0.0))
    with pytest.raises(ParamsError):
        ModelErrorBounds(initial_error=[0.1] * 5)
    with pytest.raises(ParamsError):
        ModelErrorBounds(disturbance_max_rad_s2=float("nan"))
    with pytest.raises(ParamsError):
        prediction_error_margins(P, BOUNDS, 0.0, 10)
    with pytest.raises(ParamsError):
        prediction_error_margins(P, BOUNDS, 0.1, 0)


def test_state_constraints_base_bounds():
    none = StateConstraints()
    assert not none.is_active
    lo, hi = none.base_bounds()
    assert lo[PHI] == -math.pi / 2 and hi[THETA] == math.pi / 2  # (1a)-(1b)
    assert np.all(np.isinf(np.delete(lo, [PHI, THETA])))  # heading, rates, positions free
    c = StateConstraints(z_floor_m=0.5, geofence_enu_m=((-5, 5), (-4, 4), (0.0, 10.0)),
                         max_tilt_rad=0.3)
    assert c.is_active
    lo, hi = c.base_bounds()
    assert (lo[Z], hi[Z], lo[8], hi[10], hi[PHI], lo[THETA]) == (0.5, 10.0, -5.0, 4.0, 0.3, -0.3)
    assert np.isinf(hi[PSI]) and np.isinf(lo[DZ])
    for bad in ({"max_tilt_rad": 2.0}, {"z_floor_m": float("nan")},
                {"geofence_enu_m": ((1, 0), (0, 1), (0, 1))}):
        with pytest.raises(ParamsError):
            StateConstraints(**bad)


def test_tighten_bounds_shrinks_finite_bounds_by_the_margins():
    c = StateConstraints(z_floor_m=0.0, max_tilt_rad=0.4)
    b = ModelErrorBounds(disturbance_max_rad_s2=0.3, rate_max_rad_s=1.0, omega_r_max_rad_s=100.0,
                         tilt_max_rad=0.5)
    m = prediction_error_margins(P, b, DT_S, HORIZON)
    assert np.all(m[:, PHI] < 0.4)  # the tilt range is not used up
    lo, hi = c.tightened(m)
    assert lo.shape == hi.shape == (HORIZON, NX)
    np.testing.assert_allclose(lo[:, Z], m[:, Z])
    np.testing.assert_allclose(hi[:, PHI], 0.4 - m[:, PHI])
    assert np.all(np.isinf(hi[:, Z])) and np.all(np.isinf(lo[:, PSI]))


def test_tighten_bounds_when_the_margin_eats_the_range():
    lower, upper = np.full(NX, -np.inf), np.full(NX, np.inf)
    lower[Z], upper[Z] = 0.0, 1.0
    m = np.zeros((3, NX))
    m[:, Z] = [0.1, 0.4, 0.7]
    lo, hi = tighten_bounds(lower, upper, m)
    assert lo[2, Z] == hi[2, Z] == 0.5 and (lo[1, Z], hi[1, Z]) == (0.4, 0.6)
    with pytest.raises(InfeasibleError, match="'z' at step 3"):
        tighten_bounds(lower, upper, m, on_empty="raise")


def test_input_envelope_from_the_contractor():
    from nmpc_offboard.intervals.tightening import input_envelope

    mg = P.hover_thrust_n
    thrust, omega_r = input_envelope(P, [0.8 * mg, -0.05, -0.05, -0.005], [1.2 * mg, 0.05, 0.05,
                                                                            0.005])
    assert thrust == pytest.approx(1.2 * mg, rel=1e-6)
    assert 5.0 < omega_r < 40.0  # vs 2·Ω_max = 800 without the input box
    with pytest.raises(InfeasibleError):
        input_envelope(P, [30.0, 0, 0, 0], [31.0, 0, 0, 0])


def test_an_error_that_escapes_every_envelope_gets_an_infinite_margin():
    m = prediction_error_margins(P, ModelErrorBounds(disturbance_max_rad_s2=50.0), DT_S, 10)
    assert np.all(np.isfinite(m[0])) and np.all(np.isinf(m[-1]))
    lower, upper = StateConstraints(z_floor_m=0.0, geofence_enu_m=((-1, 1), (-1, 1), (0, 2))
                                    ).base_bounds()
    lo, hi = tighten_bounds(lower, upper, m)
    assert lo[-1, Z] == hi[-1, Z] == 1.0  # collapsed to the middle of the fence
    assert np.isneginf(lo[-1, PSI]) and np.isposinf(hi[-1, DZ])  # unbounded stays unbounded


def test_yaw_margin_is_reached_by_the_worst_case_disturbance():
    """A constant worst-case ψ̈ disturbance and an aligned initial error meet the margin."""
    w_max, e0 = 0.5, np.zeros(NX)
    e0[PSI], e0[DPSI] = 0.01, 0.02
    b = ModelErrorBounds(disturbance_max_rad_s2=(0.0, 0.0, w_max), initial_error=e0)
    m = prediction_error_margins(P, b, DT_S, HORIZON)
    u = np.array([P.hover_thrust_n, 0.0, 0.0, 0.0, 0.0])
    x_true, x_nom = e0.copy(), np.zeros(NX)
    for i in range(HORIZON):
        for _ in range(round(DT_S / FINE_S)):
            x_true = rk4_step(lambda x, uu: continuous_dynamics(x, uu, P, None, (0, 0, w_max)),
                              x_true, u, FINE_S)
        x_nom = np.asarray(F_NOMINAL(x_nom, u)).ravel()
        err = np.abs(x_true - x_nom)
        assert np.all(err <= m[i])
        assert err[PSI] >= (1 - 1e-6) * m[i, PSI] and err[DPSI] >= (1 - 1e-6) * m[i, DPSI]
