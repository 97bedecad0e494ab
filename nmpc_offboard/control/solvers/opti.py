"""The paper-style baseline: CasADi Opti + IPOPT, cold start every step (DESIGN.md §8, row 1).

This is how the paper's kind of implementation solves Problem 1: the problem stated with Opti
(MX expressions), IPOPT with default settings, and every step started from hover at the
estimate with no multipliers. It is the yardstick the benchmark's speed-ups are measured
against, so it solves the very same description (cost, dynamics, bounds) as every other
backend; only the modelling layer and the warm start differ.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from nmpc_offboard.control.ocp import OcpDescription
from nmpc_offboard.control.solvers.base import BackendSolution

_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_MAX_ITER = ("Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded")


class OptiColdBackend:
    """A :class:`~nmpc_offboard.control.solvers.base.Backend`: Opti + IPOPT, cold start each solve."""

    def __init__(self, description: OcpDescription):
        d = self.description = description
        cost_fn = ca.Function("cost", [d.z, d.p], [d.cost])
        g_fn = ca.Function("g", [d.z, d.p], [d.g])
        opti = ca.Opti()
        self._z = opti.variable(d.n_z)
        self._p = opti.parameter(int(d.p.numel()))
        # Bounds as Opti constraints, as an Opti user writes them: on the entries that are
        # bounded in the default configuration (rotor speeds, roll and pitch, the z floor);
        # their values are parameters, so a fault's new Ω_max still applies.
        from nmpc_offboard.control.ocp import default_state_bounds, rotor_square_bounds

        w_lo, w_hi = rotor_square_bounds(d.params, d.horizon)
        x_lo, x_hi = default_state_bounds(d.config)
        lbz, ubz = d.bounds(w_lo, w_hi, x_lo, x_hi)
        self._bounded = np.flatnonzero(np.isfinite(lbz) | np.isfinite(ubz))
        n_b = int(self._bounded.size)
        self._lbz = opti.parameter(n_b)
        self._ubz = opti.parameter(n_b)
        opti.minimize(cost_fn(self._z, self._p))
        opti.subject_to(g_fn(self._z, self._p) == 0)
        opti.subject_to(opti.bounded(self._lbz, self._z[self._bounded.tolist()], self._ubz))
        opti.solver("ipopt", {"print_time": False, "record_time": True},
                    {"print_level": 0, "sb": "yes", "max_iter": description.config.max_iter,
                     "tol": description.config.tol})
        self._opti = opti
        self._g_fn = g_fn
        self._cost_fn = cost_fn

    def solve(self, p: np.ndarray, lbz: np.ndarray, ubz: np.ndarray, z0: np.ndarray,
              lam_x0: np.ndarray | None, lam_g0: np.ndarray | None) -> BackendSolution:
        d, opti = self.description, self._opti
        opti.set_value(self._p, p)
        opti.set_value(self._lbz, np.clip(lbz[self._bounded], -1e19, 1e19))
        opti.set_value(self._ubz, np.clip(ubz[self._bounded], -1e19, 1e19))
        x_hat = p[d.p_slices["x0"]]
        states = np.tile(x_hat, (d.horizon + 1, 1))
        w = np.clip(np.full((d.horizon, 4), d.params.hover_omega_rad_s**2), lbz[d.w_index],
                    ubz[d.w_index])
        opti.set_initial(self._z, d.pack(states, w))  # cold: hover at the estimate, no duals
        try:
            sol = opti.solve()
            stats = sol.stats()
            z = np.asarray(sol.value(self._z)).reshape(-1)
        except RuntimeError:
            stats = opti.stats()
            z = np.asarray(opti.debug.value(self._z)).reshape(-1)
        status = str(stats.get("return_status", "unknown"))
        g = np.asarray(self._g_fn(z, p)).reshape(-1)
        return BackendSolution(
            z=z, lam_x=np.zeros(d.n_z), lam_g=np.zeros(d.n_g),
            success=status in _SUCCESS, hit_limit=status in _MAX_ITER, status=status,
            iterations=int(stats.get("iter_count", 0)), cost=float(self._cost_fn(z, p)),
            max_residual=float(np.max(np.abs(g))) if g.size else 0.0,
            wall_ms=1e3 * float(stats.get("t_wall_total", 0.0)))
