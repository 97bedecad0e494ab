"""The linear MPC baseline: the model (2) linearised at hover, the NMPC's cost, one convex QP a step.

The model is linearised at hover and discretised exactly as the NMPC's prediction (the
Jacobians of the RK4 step (10a)), with the same cost (12)–(14) (squared errors, erratum 8),
horizon, period and the exact rotor set: it optimises w = Ω² in the per-rotor box
[Ω_min², Ω_max²] with U = M·w of (3), which is linear, so each step is one convex QP. The hover
point is taken at the current heading estimate (a family of hover linearisations scheduled on
ψ, the usual practice); ``linearise_at_heading=False`` keeps ψ = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from nmpc_offboard import model
from nmpc_offboard.control.baselines.common import (
    BOUND_TOL_REL,
    check_fields_positive,
    checked_inputs,
    hover_command,
)
from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.control.ocp import DU_SCALINGS, NmpcConfig, du_scale
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.model import NX, PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.params import VehicleParams

QP_SOLVERS: tuple[str, ...] = ("daqp", "qpoases", "osqp", "qrqp")


@dataclass(frozen=True)
class LinearMpcConfig:
    """Settings of :class:`LinearMpc` (defaults: the paper's, §5)."""

    ts_s: float = 0.1
    horizon: int = 10
    lambda_x: float = 10.0
    lambda_y: float = 10.0
    lambda_z: float = 10.0
    lambda_psi: float = 10.0
    lambda_du: float = 0.1
    max_angle_rad: float = math.pi / 2.0  # (1a)-(1b)
    du_scaling: str = "range"  # Δũ divided by the range of U1..U4 over the rotor box, as the NMPC
    qp_solver: str = "daqp"
    linearise_at_heading: bool = True

    def __post_init__(self) -> None:
        check_fields_positive(self, allow_zero=("lambda_x", "lambda_y", "lambda_z", "lambda_psi",
                                                 "lambda_du"))
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool) or self.horizon < 1:
            raise ParamsError("horizon", self.horizon, "an integer >= 1")
        if self.max_angle_rad > math.pi / 2.0:
            raise ParamsError("max_angle_rad", self.max_angle_rad, "a number in (0, pi/2] (1a)-(1b)")
        if self.du_scaling not in DU_SCALINGS:
            raise ParamsError("du_scaling", self.du_scaling, f"one of {', '.join(DU_SCALINGS)}")
        if self.qp_solver not in QP_SOLVERS:
            raise ParamsError("qp_solver", self.qp_solver, f"one of {', '.join(QP_SOLVERS)}")


def hover_linearisation(params: VehicleParams, ts_s: float) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """(A(ψ), B(ψ), x̄(ψ), ψ): Jacobians of the RK4 step (10a) at hover with heading ψ symbolic.

    Hover (φ = θ = 0, rates and velocities 0, U1 = mg) is an equilibrium at every position and
    heading, so x(k+1) − x̄ ≈ A (x(k) − x̄) + B (U(k) − ū) holds with x̄ at the origin. B keeps
    the U1..U4 columns: the Ω_r column is zero at hover (it multiplies φ̇ and θ̇ in (2a)-(2b)).
    """
    F = model.discrete_model_function(params, ts_s, "rk4")
    xs, us = ca.SX.sym("x", NX), ca.SX.sym("u", model.NU_VIRTUAL)
    x_next = F(xs, us)
    jac = ca.Function("hover_jacobians", [xs, us], [ca.jacobian(x_next, xs), ca.jacobian(x_next, us)])
    psi_lin = ca.SX.sym("psi_lin")
    x_bar = ca.vertcat(ca.SX.zeros(PSI), psi_lin, ca.SX.zeros(NX - PSI - 1))
    A, B = jac(x_bar, ca.DM(model.hover_virtual_input(params)))
    return A, B[:, :4], x_bar, psi_lin


def _qp_options(solver: str) -> dict:
    """Quiet, accurate settings per conic plugin; failures are a status, not an exception."""
    opts: dict = {"error_on_fail": False}
    if solver == "qpoases":
        opts["printLevel"] = "none"
    elif solver == "osqp":
        opts["osqp"] = {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 20000}
    elif solver == "qrqp":
        opts.update(print_iter=False, print_header=False)
    return opts


class LinearMpc:
    """Linear MPC on (2) linearised at hover; one QP in w = Ω² per step (see module doc)."""

    name = "lmpc"

    def __init__(self, params: VehicleParams, config: LinearMpcConfig | None = None):
        self.config = config or LinearMpcConfig()
        self._initial_params = params
        self._build(params)
        self.reset()

    @property
    def ts_s(self) -> float:
        return self.config.ts_s

    @property
    def horizon(self) -> int:
        return self.config.horizon

    def _use_params(self, params: VehicleParams) -> None:
        """New rotor limits take effect at once; any other change rebuilds the QP."""
        if params == self.params:
            return
        same_body = params.replace(omega_min_rad_s=self.params.omega_min_rad_s,
                                   omega_max_rad_s=self.params.omega_max_rad_s) == self.params
        if same_body:
            self.params = params
        else:
            self._build(params)

    def _build(self, params: VehicleParams) -> None:
        """Transcribe the QP once (condensed: the states are affine in w) and build its solver."""
        cfg, H = self.config, self.config.horizon
        self.params = params
        A, B, x_bar, psi_lin = hover_linearisation(params, cfg.ts_s)
        G = ca.DM(params.mixer)  # U1..U4 = M·w exactly (3)
        u_bar = model.hover_virtual_input(params)[:4]
        # The NMPC's slew scaling S (ocp.du_scale): Ω_r has no slew term in either controller.
        scale = ca.DM(1.0 / du_scale(NmpcConfig(du_scaling=cfg.du_scaling), params))
        w = ca.SX.sym("w", 4 * H)
        x0, ref, w_prev = ca.SX.sym("x0", NX), ca.SX.sym("ref", 4 * H), ca.SX.sym("w_prev", 4)
        lam = (cfg.lambda_x, cfg.lambda_y, cfg.lambda_z, cfg.lambda_psi)
        dx, cost, g, predicted = x0 - x_bar, 0, [], [x0]
        u_last = ca.mtimes(G, w_prev)
        for i in range(H):
            u_i = ca.mtimes(G, w[4 * i: 4 * i + 4])
            dx = ca.mtimes(A, dx) + ca.mtimes(B, u_i - u_bar)  # (10a) linearised
            xi = dx + x_bar
            predicted.append(xi)
            for a, idx in enumerate((X, Y, Z, PSI)):  # (12)-(13), squared errors
                cost += lam[a] * (xi[idx] - ref[4 * i + a]) ** 2
            cost += cfg.lambda_du * ca.sumsqr(scale * (u_i - u_last))  # (14), squared
            u_last = u_i
            g += [xi[PHI], xi[THETA]]  # (1a)-(1b) on x(k+1..k+H)
        p = ca.vertcat(x0, ref, w_prev, psi_lin)
        self._solver = ca.qpsol("lmpc", cfg.qp_solver, {"x": w, "f": cost, "g": ca.vertcat(*g), "p": p},
                                _qp_options(cfg.qp_solver))
        self._predict = ca.Function("predict", [w, p], [ca.horzcat(*predicted).T])
        self._lbg = -cfg.max_angle_rad * np.ones(2 * H)

    def reset(self) -> None:
        """Forget the warm start and the previous input; restore the construction parameters."""
        self._use_params(self._initial_params)
        self._w_prev = np.clip(np.full(4, self.params.hover_omega_rad_s**2),
                               self.params.omega_min**2, self.params.omega_max**2)
        self._plan: np.ndarray | None = None  # (H, 4) w of the last accepted solution
        self._plan_age = 0  # steps since that solution
        self.fallbacks = 0

    def step(self, t_s: float, x_hat: np.ndarray, reference: np.ndarray,
             params: VehicleParams | None = None) -> ControlResult:
        """Solve the QP at ``x_hat`` and apply the first w; fall back on a failed solve."""
        cfg, H = self.config, self.config.horizon
        if params is not None:
            self._use_params(params)
        p = self.params
        checked = checked_inputs(x_hat, reference, H + 1)
        if isinstance(checked, str):
            return self._fallback(checked, 0.0)
        x, ref = checked
        psi_lin = x[PSI] if cfg.linearise_at_heading else 0.0
        lo, hi = np.tile(p.omega_min**2, H), np.tile(p.omega_max**2, H)
        par = np.concatenate([x, ref[1:].reshape(-1), self._w_prev, [psi_lin]])
        w0 = np.tile(self._w_prev, H) if self._plan is None else np.concatenate(
            [self._plan[1:].reshape(-1), self._plan[-1]])
        sol = self._solver(x0=np.clip(w0, lo, hi), p=par, lbx=lo, ubx=hi, lbg=self._lbg,
                           ubg=-self._lbg)
        stats = self._solver.stats()
        solve_ms = 1e3 * float(stats.get("t_wall_total", 0.0))
        w_opt = np.asarray(sol["x"], dtype=float).reshape(-1)
        violation = float(np.max(np.maximum(lo - w_opt, w_opt - hi)))
        if not (bool(stats.get("success", False)) and np.all(np.isfinite(w_opt))):
            return self._fallback(f"qp: {stats.get('return_status', 'failed')}", solve_ms)
        if violation > BOUND_TOL_REL * float(np.max(hi)):  # a solver reporting success wrongly
            return self._fallback(f"qp solution leaves the rotor box by {violation:.3g}", solve_ms)
        plan = np.clip(w_opt, lo, hi).reshape(H, 4)
        self._plan, self._plan_age = plan, 0
        predicted = np.asarray(self._predict(plan.reshape(-1), par), dtype=float)
        info = {"qp_status": str(stats.get("return_status", "")), "qp_bound_violation": violation,
                "fallbacks": self.fallbacks}
        return self._command(plan[0], SolveStatus.OK, solve_ms, int(stats.get("iter_count", 0) or 0),
                             predicted, info)

    def _command(self, w: np.ndarray, status: SolveStatus, solve_ms: float, iterations: int,
                 predicted: np.ndarray | None, info: dict) -> ControlResult:
        p = self.params
        omega = np.clip(np.sqrt(np.maximum(w, 0.0)), p.omega_min, p.omega_max)
        self._w_prev = omega**2
        return ControlResult(omega_rad_s=omega, u_tilde=model.virtual_inputs(omega, p), status=status,
                             solve_ms=solve_ms, iterations=iterations, predicted_states=predicted,
                             saturated=False, info=info)

    def _fallback(self, reason: str, solve_ms: float) -> ControlResult:
        """The next input of the last good plan while it lasts (H steps), then hover."""
        self.fallbacks += 1
        info = {"fallback_reason": reason, "fallbacks": self.fallbacks}
        if self._plan is not None and self._plan_age + 1 < self.config.horizon:
            self._plan_age += 1
            return self._command(self._plan[self._plan_age], SolveStatus.FALLBACK_SHIFTED, solve_ms,
                                 0, None, info)
        self._plan = None
        result = hover_command(self.params, SolveStatus.FALLBACK_HOVER, reason, self.fallbacks)
        self._w_prev = result.omega_rad_s**2
        return result
