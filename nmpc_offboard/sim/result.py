"""What a closed-loop run records: the time series of one flight and the statistics a summary
reports (tracking errors, bound violations, solve times), apart from how the run is flown
(:mod:`nmpc_offboard.sim.closed_loop`) so plots, the benchmark and the ground-truth tracking of
the demo read the same record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nmpc_offboard.control.interface import SolveStatus
from nmpc_offboard.model import PHI, PSI, THETA, X, Y, Z

TimedFault = tuple[float, int, float]  # (t_s, rotor 1..4, remaining fraction of Ω_max)
ROTOR_TOLERANCE_RAD_S = 1e-6
STATE_TOLERANCE = 1e-9
AXES = ("x", "y", "z", "psi")


@dataclass
class SimulationResult:
    """Time series of one closed-loop run (row k is control step k at t = k·Ts).

    x holds the true state the controller saw at step k (after any impulse); omega the rotor
    speeds applied (clipped to what the motors can do); omega_min/omega_max the true limits.
    fine_t/fine_x are the plant's sub-step samples (for bound checks and plots). solve_ms is
    the wall time of each ``controller.step`` call measured by the loop (solver plus Python
    overhead); reported_ms is what the controller itself reported (e.g. IPOPT's wall time);
    solver_cpu_ms the solver's CPU time where the controller reports ``info["solver_cpu_ms"]``.
    """

    scenario: str
    controller: str
    ts_s: float
    seed: int
    t: np.ndarray
    x: np.ndarray
    reference: np.ndarray
    omega: np.ndarray
    omega_commanded: np.ndarray
    omega_min: np.ndarray
    omega_max: np.ndarray
    u_tilde: np.ndarray
    solve_ms: np.ndarray
    status: list[str]
    fine_t: np.ndarray
    fine_x: np.ndarray
    state_lo: np.ndarray
    state_hi: np.ndarray
    reported_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    iterations: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    solver_cpu_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    impulses: tuple[tuple[int, float], ...] = ()
    faults: tuple[TimedFault, ...] = ()
    diverged: bool = False

    @property
    def steps(self) -> int:
        return int(self.t.size)

    def tracking_errors(self) -> np.ndarray:
        """(N, 4) errors state − reference for x, y, z, ψ (ψ modulo 2π, in [−π, π))."""
        err = self.x[:, [X, Y, Z, PSI]] - self.reference
        err[:, 3] = (err[:, 3] + math.pi) % (2.0 * math.pi) - math.pi
        return err

    def rotor_bound_violations(self) -> int:
        """Steps whose *commanded* rotor speeds left the true rotor box."""
        c = self.omega_commanded
        bad = (c < self.omega_min - ROTOR_TOLERANCE_RAD_S) | (c > self.omega_max + ROTOR_TOLERANCE_RAD_S)
        return int(np.count_nonzero(np.any(bad | ~np.isfinite(c), axis=1)))

    def state_bound_violations(self) -> int:
        """Plant sub-step samples outside the untightened state constraints (7)."""
        if self.fine_x.size == 0:
            return 0
        bad = ((self.fine_x < self.state_lo - STATE_TOLERANCE)
               | (self.fine_x > self.state_hi + STATE_TOLERANCE) | ~np.isfinite(self.fine_x))
        return int(np.count_nonzero(np.any(bad, axis=1)))

    def summary(self) -> dict:
        """The statistics of a run, JSON-serialisable (no NaN: missing values are None)."""
        err = self.tracking_errors()
        finite = np.all(np.isfinite(err), axis=1)
        e = err[finite]
        rmse = {a: _num(np.sqrt(np.mean(e[:, i] ** 2))) if e.size else None
                for i, a in enumerate(AXES)}
        max_abs = {a: _num(np.max(np.abs(e[:, i]))) if e.size else None for i, a in enumerate(AXES)}
        pos = e[:, :3]
        ms = self.solve_ms
        statuses = {s: self.status.count(s) for s in sorted(set(self.status))}
        fallbacks = sum(n for s, n in statuses.items() if SolveStatus(s).is_fallback)
        return {
            "scenario": self.scenario,
            "controller": self.controller,
            "steps": self.steps,
            "ts_s": self.ts_s,
            "duration_s": self.steps * self.ts_s,
            "seed": self.seed,
            "rmse": rmse,
            "rmse_pos": _num(np.sqrt(np.mean(np.sum(pos**2, axis=1)))) if pos.size else None,
            "max_abs_error": max_abs,
            "rotor_bound_violations": self.rotor_bound_violations(),
            "state_bound_violations": self.state_bound_violations(),
            "fallbacks": fallbacks,
            "status_counts": statuses,
            "solve_ms": {
                "median": _num(np.median(ms)) if ms.size else None,
                "p90": _num(np.percentile(ms, 90)) if ms.size else None,
                "p99": _num(np.percentile(ms, 99)) if ms.size else None,
                "max": _num(np.max(ms)) if ms.size else None,
            },
            "controller_reported_ms_median": _num(np.median(self.reported_ms))
            if self.reported_ms.size else None,
            "solver_cpu_ms_median": _num(np.median(self.solver_cpu_ms))
            if self.solver_cpu_ms.size else None,
            "iterations_mean": _num(np.mean(self.iterations)) if self.iterations.size else None,
            "min_z_m": _num(np.min(self.fine_x[:, Z])) if self.fine_x.size else None,
            "max_tilt_rad": _num(np.max(np.abs(self.fine_x[:, [PHI, THETA]])))
            if self.fine_x.size else None,
            "faults": [list(f) for f in self.faults],
            "diverged": self.diverged,
        }


def _num(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None
