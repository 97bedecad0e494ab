"""The controllers the paper argues against: a linear MPC at hover and a cascaded PID.

Both implement :class:`nmpc_offboard.control.interface.Controller`, run at the same period as the NMPC and
command rotor speeds directly, so the comparison (``bench/compare_controllers.py``) isolates the
control law:

* :class:`LinearMpc` — the model (2) linearised at hover and discretised exactly as the NMPC's
  prediction (the Jacobians of the RK4 step (10a)), the same cost (12)–(14) (squared errors,
  erratum 8), horizon, period and the exact rotor set: it optimises w = Ω² in the per-rotor box
  [Ω_min², Ω_max²] with U = M·w of (3), which is linear, so each step is one convex QP. The
  hover point is taken at the current heading estimate (a family of hover linearisations
  scheduled on ψ, the usual practice); ``linearise_at_heading=False`` keeps ψ = 0.
* :class:`CascadedPid` — position PID (with the reference's velocity and acceleration as
  feed-forward) → thrust vector → roll/pitch setpoints with a tilt limit → attitude P → Euler-rate
  P → torques, then the lower level Ω = √(M⁻¹U) of (18)/erratum 3 with the saturation priority of
  :func:`nmpc_offboard.allocation.allocate` (thrust, then roll/pitch, then yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np

from nmpc_offboard import model
from nmpc_offboard.allocation import allocate
from nmpc_offboard.control.interface import Controller, ControlResult, SolveStatus
from nmpc_offboard.control.nmpc import unwrap_reference
from nmpc_offboard.control.ocp import DU_SCALINGS, NmpcConfig, du_scale
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.model import DPHI, DPSI, DTHETA, DX, DY, DZ, NX, PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.params import VehicleParams

QP_SOLVERS: tuple[str, ...] = ("daqp", "qpoases", "osqp", "qrqp")
BASELINES: tuple[str, ...] = ("lmpc", "pid")
_BOUND_TOL_REL = 1e-6  # accepted QP bound violation, relative to max Ω_max²


def _check_positive(name: str, value: object, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0.0 or (value == 0.0 and not allow_zero):
        raise ParamsError(name, value, "a finite number >= 0" if allow_zero else "a finite number > 0")


def _check_fields_positive(config: object, allow_zero: tuple[str, ...] = ()) -> None:
    for f in fields(config):  # type: ignore[arg-type]
        value = getattr(config, f.name)
        if isinstance(value, float) or (isinstance(value, int) and not isinstance(value, bool)):
            _check_positive(f.name, value, allow_zero=f.name in allow_zero)


def checked_inputs(x_hat: np.ndarray, reference: np.ndarray, rows: int
                   ) -> tuple[np.ndarray, np.ndarray] | str:
    """(x̂, reference window with ψ unwrapped next to ψ̂), or the reason they are unusable.

    A bad estimate or reference on the control path is a fallback, not an exception (as in the
    NMPC). The window keeps its first ``rows`` rows; heading is shifted by whole turns only
    (erratum 9, :func:`nmpc_offboard.control.nmpc.unwrap_reference`).
    """
    x = np.asarray(x_hat, dtype=float).reshape(-1)
    ref = np.asarray(reference, dtype=float)
    if x.shape != (NX,) or not np.all(np.isfinite(x)):
        return "non-finite or malformed state estimate"
    if ref.ndim != 2 or ref.shape[1] != 4 or ref.shape[0] < rows or not np.all(np.isfinite(ref)):
        return f"reference must be finite with at least {rows} rows of x, y, z, psi"
    return x, unwrap_reference(ref[:rows], float(x[PSI]))


def _hover_command(params: VehicleParams, status: SolveStatus, reason: str, fallbacks: int
                   ) -> ControlResult:
    alloc = allocate(model.hover_virtual_input(params)[:4], params)
    omega = np.array(alloc.omega_rad_s)
    return ControlResult(omega_rad_s=omega, u_tilde=model.virtual_inputs(omega, params), status=status,
                         solve_ms=0.0, saturated=alloc.saturated,
                         info={"fallback_reason": reason, "fallbacks": fallbacks})


# ---- linear MPC ------------------------------------------------------------------------------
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
        _check_fields_positive(self, allow_zero=("lambda_x", "lambda_y", "lambda_z", "lambda_psi",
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
        if violation > _BOUND_TOL_REL * float(np.max(hi)):  # a solver reporting success wrongly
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
        result = _hover_command(self.params, SolveStatus.FALLBACK_HOVER, reason, self.fallbacks)
        self._w_prev = result.omega_rad_s**2
        return result


# ---- cascaded PID ----------------------------------------------------------------------------
def pd_gains_for_pole(pole: float, ts_s: float) -> tuple[float, float]:
    """(k_p, k_d) putting both poles of a double integrator under a zero-order hold at ``pole``.

    With a = −k_p·e − k_d·ė held over Ts, the closed loop has the characteristic polynomial
    z² + (k_p Ts²/2 + k_d Ts − 2) z + (k_p Ts²/2 − k_d Ts + 1); matching (z − pole)² gives
    k_p = (1 − pole)²/Ts² and k_d = (1 − pole)(3 + pole)/(2 Ts). pole = 0 is dead-beat.
    """
    if not 0.0 <= pole < 1.0:
        raise ParamsError("pole", pole, "a number in [0, 1)")
    return (1.0 - pole) ** 2 / ts_s**2, (1.0 - pole) * (3.0 + pole) / (2.0 * ts_s)


@dataclass(frozen=True)
class PidConfig:
    """Gains of :class:`CascadedPid` (SI units; continuous-time gains tuned for Ts = 0.1 s).

    The attitude loop is α = k_rate·(k_att·(angle_sp − angle) − rate), a PD (k_p = k_att·k_rate,
    k_d = k_rate). The defaults are :meth:`from_poles` with attitude pole 0 (dead-beat at the
    NMPC's 0.1 s period), position xy 0.7, z 0.5, yaw 0.4, and a 55° tilt limit. They were chosen
    by a grid search over poles and tilt limit on the paper mission and the fast figure-eight
    (with and without friction), keeping only gains whose linearised closed loop at hover is
    well damped (spectral radius ≈ 0.81, damping ≈ 0.3) and that stay stable with 30 % inertia
    and 10 % mass error. Faster xy poles (0.55–0.65) tracked the missions up to 15 % better
    but ring for seconds after a perturbation (spectral radius 0.86–0.96), so they were not
    taken; a free search over raw gains did better still on the missions but crashed with model
    error.
    """

    ts_s: float = 0.1
    kp_xy_per_s2: float = 9.0
    kd_xy_per_s: float = 5.55
    ki_xy_per_s3: float = 0.3
    kp_z_per_s2: float = 25.0
    kd_z_per_s: float = 8.75
    ki_z_per_s3: float = 0.5
    integral_limit_m_s2: float = 2.0  # anti-windup: cap on the integral's acceleration
    max_tilt_rad: float = math.radians(55.0)
    k_att_per_s: float = 100.0 / 15.0
    k_rate_per_s: float = 15.0
    k_yaw_per_s: float = 36.0 / 10.2
    k_yaw_rate_per_s: float = 10.2
    feedforward: bool = True  # reference velocity/acceleration from the window

    def __post_init__(self) -> None:
        _check_fields_positive(self, allow_zero=("ki_xy_per_s3", "ki_z_per_s3", "integral_limit_m_s2",
                                                 "kd_xy_per_s", "kd_z_per_s"))
        if self.max_tilt_rad >= math.pi / 2.0:
            raise ParamsError("max_tilt_rad", self.max_tilt_rad, "a number in (0, pi/2)")

    @classmethod
    def for_period(cls, ts_s: float, **others: object) -> PidConfig:
        """The defaults moved to another period with the same continuous-time closed-loop poles.

        A discrete pole p at 0.1 s is the continuous rate −ln(p)/0.1, i.e. p^(Ts/0.1) at Ts; the
        dead-beat attitude pole has no such rate, so below 0.1 s the attitude loop gets a double
        pole at 36 rad/s (rate-loop gain ≈ 55 rad/s at 100 Hz, typical of small multirotors).
        """
        _check_positive("ts_s", ts_s)
        if ts_s >= 0.1:
            return cls(ts_s=ts_s, **others)  # type: ignore[arg-type]
        ratio = ts_s / 0.1
        return cls.from_poles(attitude=math.exp(-36.0 * ts_s), xy=0.7**ratio, z=0.5**ratio,
                              yaw=0.4**ratio, ts_s=ts_s, **others)

    @classmethod
    def from_poles(cls, attitude: float = 0.0, xy: float = 0.7, z: float = 0.5, yaw: float = 0.4,
                   ts_s: float = 0.1, **others: object) -> PidConfig:
        """Gains from discrete pole locations at period ``ts_s`` (see :func:`pd_gains_for_pole`)."""
        kp_a, kd_a = pd_gains_for_pole(attitude, ts_s)
        kp_xy, kd_xy = pd_gains_for_pole(xy, ts_s)
        kp_z, kd_z = pd_gains_for_pole(z, ts_s)
        kp_y, kd_y = pd_gains_for_pole(yaw, ts_s)
        return cls(ts_s=ts_s, kp_xy_per_s2=kp_xy, kd_xy_per_s=kd_xy, kp_z_per_s2=kp_z, kd_z_per_s=kd_z,
                   k_att_per_s=kp_a / kd_a, k_rate_per_s=kd_a, k_yaw_per_s=kp_y / kd_y,
                   k_yaw_rate_per_s=kd_y, **others)  # type: ignore[arg-type]


class CascadedPid:
    """Position PID → thrust and roll/pitch setpoints → attitude/rate loops → torques → rotors."""

    name = "pid"
    horizon = 2  # reference rows used: the present and two more for the feed-forward

    def __init__(self, params: VehicleParams, config: PidConfig | None = None):
        self._initial_params = params
        self.config = config or PidConfig()
        self.reset()

    @property
    def ts_s(self) -> float:
        return self.config.ts_s

    def reset(self) -> None:
        """Clear the integrators; restore the construction parameters."""
        self.params = self._initial_params
        self._integral_m_s = np.zeros(3)  # ∫ position error dt
        self.fallbacks = 0

    def step(self, t_s: float, x_hat: np.ndarray, reference: np.ndarray,
             params: VehicleParams | None = None) -> ControlResult:
        """One period of the cascade; never leaves the rotor bounds (saturating allocation)."""
        if params is not None:
            self.params = params
        p = self.params
        rows = 3 if np.ndim(reference) == 2 and np.shape(reference)[0] >= 3 else 1
        checked = checked_inputs(x_hat, reference, rows)
        if isinstance(checked, str):
            self.fallbacks += 1
            return _hover_command(p, SolveStatus.FALLBACK_HOVER, checked, self.fallbacks)
        x, ref = checked
        acc_des, yaw_rate_ff = self._outer_loop(x, ref)
        u14, tilt_sp = self._inner_loop(x, ref[0, 3], yaw_rate_ff, acc_des)
        alloc = allocate(u14, p)  # (18) with thrust > roll/pitch > yaw priority
        omega = np.array(alloc.omega_rad_s)
        return ControlResult(omega_rad_s=omega, u_tilde=model.virtual_inputs(omega, p),
                             status=SolveStatus.OK, solve_ms=0.0, saturated=alloc.saturated,
                             info={"roll_sp_rad": tilt_sp[0], "pitch_sp_rad": tilt_sp[1],
                                   "given_up": list(alloc.given_up)})

    def _outer_loop(self, x: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, float]:
        """Desired world acceleration (ENU) from the position PID plus feed-forward."""
        cfg = self.config
        pos, vel = x[[X, Y, Z]], x[[DX, DY, DZ]]
        v_ff, a_ff, yaw_rate_ff = np.zeros(3), np.zeros(3), 0.0
        if cfg.feedforward and ref.shape[0] >= 3:
            v_ff = (ref[1, :3] - ref[0, :3]) / cfg.ts_s
            a_ff = (ref[2, :3] - 2.0 * ref[1, :3] + ref[0, :3]) / cfg.ts_s**2
            yaw_rate_ff = (ref[1, 3] - ref[0, 3]) / cfg.ts_s
        err = ref[0, :3] - pos
        kp = np.array([cfg.kp_xy_per_s2, cfg.kp_xy_per_s2, cfg.kp_z_per_s2])
        kd = np.array([cfg.kd_xy_per_s, cfg.kd_xy_per_s, cfg.kd_z_per_s])
        ki = np.array([cfg.ki_xy_per_s3, cfg.ki_xy_per_s3, cfg.ki_z_per_s3])
        self._integral_m_s += err * cfg.ts_s
        cap = cfg.integral_limit_m_s2 / np.maximum(ki, 1e-12)
        self._integral_m_s = np.clip(self._integral_m_s, -cap, cap)
        return kp * err + kd * (v_ff - vel) + ki * self._integral_m_s + a_ff, yaw_rate_ff

    def _inner_loop(self, x: np.ndarray, psi_ref: float, yaw_rate_ff: float,
                    acc_des: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
        """Thrust vector → (U1, roll/pitch setpoints) → Euler-rate loops → U2..U4 of (2a)-(2c)."""
        p, cfg = self.params, self.config
        g = p.gravity_m_s2
        force = p.mass_kg * (acc_des + np.array([0.0, 0.0, g]))
        force[2] = max(force[2], 0.1 * p.mass_kg * g)  # keep the thrust axis pointing up
        horiz_max = force[2] * math.tan(cfg.max_tilt_rad)
        horiz = math.hypot(force[0], force[1])
        if horiz > horiz_max:
            force[:2] *= horiz_max / horiz
        n = force / np.linalg.norm(force)
        cpsi, spsi = math.cos(x[PSI]), math.sin(x[PSI])
        n_x, n_y = cpsi * n[0] + spsi * n[1], -spsi * n[0] + cpsi * n[1]  # R_z(−ψ)·n
        roll_sp = math.asin(float(np.clip(-n_y, -1.0, 1.0)))  # body z = [cφsθ, −sφ, cφcθ] (2e)-(2f)
        pitch_sp = math.atan2(n_x, n[2])
        phi, theta = x[PHI], x[THETA]
        body_z = np.array([math.cos(phi) * math.sin(theta) * cpsi + math.sin(phi) * spsi,
                           math.cos(phi) * math.sin(theta) * spsi - math.sin(phi) * cpsi,
                           math.cos(phi) * math.cos(theta)])
        u1 = max(float(force @ body_z), 0.0)  # the part of the demanded force the rotors can give now
        alpha_phi = cfg.k_rate_per_s * (cfg.k_att_per_s * (roll_sp - phi) - x[DPHI])
        alpha_theta = cfg.k_rate_per_s * (cfg.k_att_per_s * (pitch_sp - theta) - x[DTHETA])
        yaw_rate_sp = cfg.k_yaw_per_s * (psi_ref - x[PSI]) + yaw_rate_ff
        alpha_psi = cfg.k_yaw_rate_per_s * (yaw_rate_sp - x[DPSI])
        u14 = np.array([u1, alpha_phi / p.b1, alpha_theta / p.b2, alpha_psi / p.b3])  # (2a)-(2c)
        return u14, (roll_sp, pitch_sp)


def make_baseline(name: str, params: VehicleParams, ts_s: float = 0.1, horizon: int = 10) -> Controller:
    """The baseline controller ``name`` ("lmpc" or "pid") with default settings at period ts_s."""
    if name == "lmpc":
        return LinearMpc(params, LinearMpcConfig(ts_s=ts_s, horizon=horizon))
    if name == "pid":
        return CascadedPid(params, PidConfig.for_period(ts_s))
    raise ParamsError("controller", name, f"one of {', '.join(BASELINES)}")
