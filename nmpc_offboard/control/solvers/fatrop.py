"""fatrop on the stage-wise form of Problem 1, with capped iterations (DESIGN.md §8).

fatrop is an interior-point method that exploits the optimal-control structure (a Riccati
recursion per iteration, like HPIPM, but on the full NLP with exact Hessians). It needs a
stage-wise Lagrangian, so it solves the augmented layout of :mod:`.layout` (previous input in
the state). Its default tolerance stalls on hard steps, so the iteration count is capped
(``max_iter``); a capped iterate that satisfies the dynamics is still usable
(:class:`~nmpc_offboard.control.interface.SolveStatus` ``MAX_ITER``), the controller decides.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from nmpc_offboard.control.ocp import OcpDescription
from nmpc_offboard.control.solvers.base import BackendSolution
from nmpc_offboard.control.solvers.layout import StagewiseLayout, build_layout, stage_dynamics

DEFAULT_MAX_ITER = 30
_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _stagewise_nlp(layout: StagewiseLayout) -> tuple[dict, ca.Function]:
    """NLP in V: the description's cost rewritten stage-wise, the augmented dynamics as gaps."""
    d = layout.description
    h, ws = d.horizon, layout.w_scale
    v = ca.SX.sym("v", layout.n_v)
    p = d.p
    hess_v, hess_z, b_z = layout.cost_terms()(p)
    c0 = ca.substitute(d.cost, d.z, ca.DM.zeros(d.n_z))
    b_v = layout.gradient_v(ca.SX(d.n_z, d.n_z), b_z, ca.SX.zeros(d.n_z))
    cost = 0.5 * ca.mtimes([v.T, hess_v, v]) + ca.dot(b_v, v) + c0
    phi = stage_dynamics(d)
    x_of = [v[int(layout.v_x[i, 0]):int(layout.v_x[i, -1]) + 1] for i in range(h + 1)]
    p_of = [v[int(layout.v_p[i, 0]):int(layout.v_p[i, -1]) + 1] for i in range(h + 1)]
    s_of = [v[int(layout.v_s[i, 0]):int(layout.v_s[i, -1]) + 1] for i in range(h)]
    g = [x_of[0] - p[d.p_slices["x0"]], p_of[0]]  # stage-0 path constraints: (16e), P_0 = 0
    for i in range(h):
        # fatrop's structure detection wants the gaps exactly as x_{k+1} - F(x_k, u_k).
        g.append(ca.vertcat(x_of[i + 1], p_of[i + 1])
                 - ca.vertcat(phi(x_of[i], ws * s_of[i], p), s_of[i]))  # (16b)
    nlp = {"x": v, "p": p, "f": cost, "g": ca.vertcat(*g)}
    return nlp, ca.Function("cost_z", [d.z, d.p], [d.cost])


class FatropBackend:
    """A :class:`~nmpc_offboard.control.solvers.base.Backend` solving the stage-wise NLP with fatrop."""

    def __init__(self, description: OcpDescription, max_iter: int = DEFAULT_MAX_ITER):
        self.description = description
        self.layout = build_layout(description)
        nlp, self._cost = _stagewise_nlp(self.layout)
        cfg = description.config
        self._iter_cap = min(int(max_iter), cfg.max_iter)
        opts = {
            "structure_detection": "auto",
            "equality": [True] * int(nlp["g"].numel()),
            "print_time": False,
            "record_time": True,
            "error_on_fail": False,
            "fatrop": {"print_level": 0, "max_iter": self._iter_cap,
                       "tol": cfg.tol, "mu_init": 1e-2},
        }
        self._solver = ca.nlpsol("nmpc_fatrop", "fatrop", nlp, opts)
        self._n_g = int(nlp["g"].numel())
        free = np.zeros(self.layout.n_v, dtype=bool)
        free[self.layout.v_p.ravel()] = True
        free[self.layout.v_x[0]] = True
        self._free = free

    def solve(self, p: np.ndarray, lbz: np.ndarray, ubz: np.ndarray, z0: np.ndarray,
              lam_x0: np.ndarray | None, lam_g0: np.ndarray | None) -> BackendSolution:
        lay = self.layout
        lbv, ubv = lay.to_v(np.asarray(lbz, float)), lay.to_v(np.asarray(ubz, float))
        lbv[self._free], ubv[self._free] = -np.inf, np.inf
        v0 = lay.to_v(np.asarray(z0, float))
        v0[lay.v_p[0]] = 0.0
        zeros = np.zeros(self._n_g)
        out = self._solver(x0=v0, p=p, lbx=lbv, ubx=ubv, lbg=zeros, ubg=zeros)
        stats = self._solver.stats()
        status = str(stats.get("return_status", stats.get("unified_return_status", "unknown")))
        success = bool(stats.get("success", False)) or status in _SUCCESS
        z = lay.to_z(np.asarray(out["x"]).reshape(-1))
        g = np.asarray(out["g"]).reshape(-1)
        iterations = int(stats.get("iter_count", 0))
        return BackendSolution(
            z=z, lam_x=np.zeros(self.description.n_z), lam_g=np.zeros(self.description.n_g),
            success=success, hit_limit=not success and iterations >= self._iter_cap,
            status=status, iterations=iterations,
            cost=float(self._cost(z, p)),
            max_residual=float(np.max(np.abs(g))) if g.size else 0.0,
            wall_ms=1e3 * float(stats.get("t_wall_total", 0.0)))

