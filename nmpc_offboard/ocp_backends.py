"""Solver backends for the transcribed Problem 1 (:class:`~nmpc_offboard.ocp.OcpDescription`).

A backend is built once from a description and then solves it for new run-time values
(parameters, bounds, warm start) every control step. It imports the description, never the
reverse, so another backend (a real-time iteration on HPIPM, generated C) plugs in by adding a
class with the same ``solve`` signature and an entry in :data:`BACKEND_FACTORIES`.

Non-convergence is reported in :class:`BackendSolution` (``success``, ``status``), never raised:
the controller decides what to fall back to.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import casadi as ca
import numpy as np

from nmpc_offboard.ocp import OcpDescription

# IPOPT return statuses whose iterate is a solution.
_IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_IPOPT_MAX_ITER = ("Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded",
                   "Maximum_WallTime_Exceeded")


@dataclass(frozen=True)
class BackendSolution:
    """What a backend returns for one solve.

    Attributes
    ----------
    z, lam_x, lam_g : primal solution and multipliers of the simple bounds and of g.
    success : the solver reports a solution (to its tolerance).
    hit_limit : stopped at an iteration or time cap (the iterate may still be usable).
    status : the solver's own status text.
    iterations : solver iterations.
    cost : objective at z.
    max_residual : largest |g| at z (dynamics / initial-state violation).
    wall_ms : wall time of the solve as the solver measured it (ms).
    cpu_ms : CPU time of the solve (ms); unlike wall time it does not grow when other processes
        share the core, so it is the better figure on a busy machine.
    """

    z: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    success: bool
    hit_limit: bool
    status: str
    iterations: int
    cost: float
    max_residual: float
    wall_ms: float = 0.0
    cpu_ms: float = 0.0


class Backend(Protocol):
    """Solves one transcribed problem repeatedly."""

    def solve(self, p: np.ndarray, lbz: np.ndarray, ubz: np.ndarray, z0: np.ndarray,
              lam_x0: np.ndarray | None, lam_g0: np.ndarray | None) -> BackendSolution:
        ...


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


def _rti(qp: str, compiled: bool) -> Callable[[OcpDescription], Backend]:
    """Real-time iteration backends (nmpc_offboard.backends.rti), imported when chosen."""

    def make(description: OcpDescription) -> Backend:
        from nmpc_offboard.backends.rti import RtiBackend, RtiOptions

        return RtiBackend(description, RtiOptions(qp=qp, compiled=compiled))

    return make


def _fatrop(description: OcpDescription) -> Backend:
    from nmpc_offboard.backends.fatrop import FatropBackend

    return FatropBackend(description)


def _opti_cold(description: OcpDescription) -> Backend:
    from nmpc_offboard.backends.opti import OptiColdBackend

    return OptiColdBackend(description)


BACKEND_FACTORIES: dict[str, Callable[[OcpDescription], Backend]] = {
    "ipopt": IpoptBackend,
    "rti": _rti("hpipm", compiled=False),  # HPIPM, interpreted CasADi
    "rti-c": _rti("auto", compiled=True),  # generated C: condensed for short H_p, else HPIPM
    "rti-hpipm-c": _rti("hpipm", compiled=True),  # HPIPM, generated C (cached)
    "rti-dense": _rti("condensed", compiled=False),  # condensed + daqp, interpreted
    "rti-dense-c": _rti("condensed", compiled=True),  # condensed + daqp, generated C
    "fatrop": _fatrop,
    "opti-cold": _opti_cold,  # paper-style baseline: Opti + IPOPT, cold start every step
}


def make_backend(description: OcpDescription) -> Backend:
    """The backend named by ``description.config.backend``, built for this description."""
    return BACKEND_FACTORIES[description.config.backend](description)
