"""Cost of the EKF's calls (nmpc_offboard.estimation.ekf), in µs, on a simulated 50 Hz flight.

Run from the repository root: ``python bench/estimator_bench.py [--steps N]``. Prints the median
and 95th percentile of each public call and a breakdown of one predict + update: the CasADi
process-model evaluation, the EKF's predict and update (:class:`ModelEkf`), and the estimator's
bookkeeping.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from nmpc_offboard import model as mdl
from nmpc_offboard.estimation.ekf import Estimator, process_model_function
from nmpc_offboard.estimation.process import ProcessNoise
from nmpc_offboard.frames import wrap_to_pi
from nmpc_offboard.params import VehicleParams

DT_S = 0.02


def _timed(samples: dict[str, list[float]], name: str, fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    samples.setdefault(name, []).append((time.perf_counter() - t0) * 1e6)
    return out


def _command(x: np.ndarray, t_s: float, p: VehicleParams) -> np.ndarray:
    """Attitude/altitude feedback with roll and pitch sweeps and a slow yaw rate."""
    u1 = p.mass_kg * (p.gravity_m_s2 + 4.0 * (1.0 - x[mdl.Z]) - 3.0 * x[mdl.DZ])
    u1 /= math.cos(x[mdl.PHI]) * math.cos(x[mdl.THETA])
    u2 = (40.0 * (0.2 * math.sin(2.0 * t_s) - x[mdl.PHI]) - 10.0 * x[mdl.DPHI]) / p.b1
    u3 = (40.0 * (0.15 * math.sin(1.5 * t_s) - x[mdl.THETA]) - 10.0 * x[mdl.DTHETA]) / p.b2
    u4 = 5.0 * (0.5 - x[mdl.DPSI]) / p.b3
    w2 = np.clip(mdl.omega_squared_from_forces([u1, u2, u3, u4], p), 0.0, p.omega_max**2)
    return mdl.virtual_inputs(np.sqrt(w2), p)


def flight(steps: int, seed: int) -> dict[str, list[float]]:
    params = VehicleParams()
    rng = np.random.default_rng(seed)
    f = mdl.nominal_dynamics_function(params)
    est = Estimator(params)
    x = mdl.hover_state((0.0, 0.0, 1.0), 3.0)
    u = mdl.hover_virtual_input(params)
    samples: dict[str, list[float]] = {}
    for k in range(steps):
        t = k * DT_S
        ang = x[[mdl.PHI, mdl.THETA, mdl.PSI]] + rng.normal(0, 0.01, 3)
        ang[2] = wrap_to_pi(ang[2])
        rates = x[[mdl.DPHI, mdl.DTHETA, mdl.DPSI]] + rng.normal(0, 0.02, 3)
        # the first update of a sample predicts over 20 ms; the others are at dt = 0
        _timed(samples, "update_attitude (predict 20 ms + 6-dof update)", est.update_attitude, t, ang, rates)
        _timed(samples, "update_position (3-dof update)", est.update_position, t,
               x[[mdl.X, mdl.Y, mdl.Z]] + rng.normal(0, 0.02, 3))
        _timed(samples, "update_velocity (3-dof update)", est.update_velocity, t,
               x[[mdl.DX, mdl.DY, mdl.DZ]] + rng.normal(0, 0.05, 3))
        _timed(samples, "predict_to (+10 ms, not committed, with health)", est.predict_to, t + 0.01)
        _timed(samples, "health_at", est.health_at, t + 0.01)
        u = _command(x, t, params)
        est.set_input(u, t)
        for _ in range(4):
            x = np.asarray(mdl.rk4_step(lambda xx, uu: f(xx, uu).full().ravel(), x, u, DT_S / 4))
    rejected = est.counters["rejected"]
    if rejected:
        raise RuntimeError(f"benchmark flight rejected {rejected} measurements: {est.counters}")
    return samples


def breakdown(n: int) -> dict[str, float]:
    params = VehicleParams()
    est = Estimator(params)
    est.update_attitude(0.0, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    est.update_position(0.0, [0.0, 0.0, 1.0])
    ekf = est._ekf  # the ModelEkf, timed directly
    fn = process_model_function(params)
    u = mdl.hover_virtual_input(params)
    Q = ProcessNoise(0.05, 1.0)(DT_S)
    r_var = np.full(3, 4e-4)
    z = np.array([0.0, 0.0, 1.0])
    r6 = np.full(6, 1e-4)
    z6 = np.zeros(6)
    out = {}

    def per_call(fn_, *args):
        t0 = time.perf_counter()
        for _ in range(n):
            fn_(*args)
        return (time.perf_counter() - t0) / n * 1e6

    out["CasADi F(x,u,dt) plain call (DM conversion)"] = per_call(fn, ekf.x, u, DT_S)
    out["CasADi F(x,u,dt) through its buffer"] = per_call(ekf._predict.eval)
    out["ModelEkf predict incl. buffer eval"] = per_call(ekf.predict_over, DT_S, u, Q)
    out["ModelEkf update (3-dof)"] = per_call(ekf.update_selected, (mdl.X, mdl.Y, mdl.Z), z, r_var)
    out["ModelEkf update (6-dof)"] = per_call(ekf.update_selected, (mdl.PHI, mdl.THETA, mdl.PSI, mdl.DPHI,
                                                                   mdl.DTHETA, mdl.DPSI), z6, r6)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    samples = flight(args.steps, args.seed)
    print(f"{'call':55s} {'median µs':>10s} {'p95 µs':>10s}")
    for name, values in samples.items():
        v = np.array(values[10:])
        print(f"{name:55s} {np.median(v):10.1f} {np.percentile(v, 95):10.1f}")
    print()
    for name, us in breakdown(3000).items():
        print(f"{name:55s} {us:10.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
