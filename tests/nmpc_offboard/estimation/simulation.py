"""A simulated uncertain vehicle (19) and its telemetry, shared by the EKF's test files.

The truth is (19) with angular-acceleration noise ω (σ² = 0.05, held per 20 ms sample) and, in
one test, the resistant scenario's friction, flown by a small attitude/altitude feedback law whose
commands the estimator is told (known inputs). Measurements are taken at 50 Hz with seeded noise,
in the paper's frames, yaw wrapped to (−π, π] as telemetry reports it.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from nmpc_offboard import model as mdl
from nmpc_offboard.estimation.ekf import Estimator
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


def _assert_unchanged(est: Estimator, before: tuple[np.ndarray, np.ndarray, float]) -> None:
    np.testing.assert_array_equal(est.state, before[0])
    np.testing.assert_array_equal(est.covariance, before[1])
    assert est.time_s == before[2]
