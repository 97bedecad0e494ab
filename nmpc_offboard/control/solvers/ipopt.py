"""IPOPT (through CasADi ``nlpsol``) on the transcribed Problem 1: the reference backend."""

from __future__ import annotations

import casadi as ca
import numpy as np

from nmpc_offboard.control.ocp import OcpDescription
from nmpc_offboard.control.solvers.base import BackendSolution

# IPOPT return statuses whose iterate is a solution.
_IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_IPOPT_MAX_ITER = ("Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded",
                   "Maximum_WallTime_Exceeded")


class IpoptBackend:
    """Interior point (IPOPT via CasADi ``nlpsol``) with exact Hessians and primal-dual warm
    start: the reference backend of DESIGN.md §8 (≈ 2 ms per step at H_p = 10)."""

    def __init__(self, description: OcpDescription):
        cfg = description.config
        self.description = description
        opts = {
            "print_time": False,
            "record_time": True,
            "error_on_fail": False,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "max_iter": cfg.max_iter,
                "tol": cfg.tol,
                "acceptable_tol": max(cfg.tol * 100.0, 1e-4),
                "acceptable_iter": 5,
                "warm_start_init_point": "yes",
                "warm_start_bound_push": 1e-8,
                "warm_start_bound_frac": 1e-8,
                "warm_start_slack_bound_push": 1e-8,
                "warm_start_slack_bound_frac": 1e-8,
                "warm_start_mult_bound_push": 1e-8,
                "mu_init": 1e-3,
                "mu_strategy": "adaptive",
            },
        }
        if cfg.max_cpu_s is not None:
            opts["ipopt"]["max_cpu_time"] = float(cfg.max_cpu_s)
        nlp = {"x": description.z, "p": description.p, "f": description.cost, "g": description.g}
        self._solver = ca.nlpsol("nmpc_ipopt", "ipopt", nlp, opts)
        self._zeros_g = np.zeros(description.n_g)

    def solve(self, p: np.ndarray, lbz: np.ndarray, ubz: np.ndarray, z0: np.ndarray,
              lam_x0: np.ndarray | None, lam_g0: np.ndarray | None) -> BackendSolution:
        args = {"x0": z0, "p": p, "lbx": lbz, "ubx": ubz, "lbg": self._zeros_g,
                "ubg": self._zeros_g}
        if lam_x0 is not None and lam_g0 is not None:
            args["lam_x0"] = lam_x0
            args["lam_g0"] = lam_g0
        out = self._solver(**args)
        stats = self._solver.stats()
        status = str(stats.get("return_status", "unknown"))
        g = np.asarray(out["g"]).reshape(-1)
        return BackendSolution(
            z=np.asarray(out["x"]).reshape(-1),
            lam_x=np.asarray(out["lam_x"]).reshape(-1),
            lam_g=np.asarray(out["lam_g"]).reshape(-1),
            success=status in _IPOPT_SUCCESS,
            hit_limit=status in _IPOPT_MAX_ITER,
            status=status,
            iterations=int(stats.get("iter_count", 0)),
            cost=float(out["f"]),
            max_residual=float(np.max(np.abs(g))) if g.size else 0.0,
            wall_ms=1e3 * float(stats.get("t_wall_total", 0.0)),
            cpu_ms=1e3 * float(stats.get("t_proc_total", 0.0)),
        )
