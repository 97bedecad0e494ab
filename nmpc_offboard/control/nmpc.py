"""The NMPC controller: Problem 1 re-solved every step, with its lower level and fallbacks.

:class:`Nmpc` implements :class:`~nmpc_offboard.control.interface.Controller`. The problem is described
once (:func:`~nmpc_offboard.control.ocp.build_problem`) and the backend built once; each step only
changes run-time values: the estimate x̂ (16e), the reference window, the previously applied ũ
(slew term (14b) and the held Ω_r, erratum 2), the per-step rotor limits (a fault declared
online) and the per-step state bounds (e.g. interval-tightened ones).

Lower level (§4.3, erratum 3): the optimiser's variables are W = Ω² inside the rotor box, so
the allocation (18) of ũ = M·W is Ω = √W, exact and never saturated.

State bounds are hard constraints of the NLP; when they make it infeasible (the estimate is
already beyond a tilt limit), the step is solved again without them (the rotor box alone is
always feasible), reported as :attr:`SolveStatus.FALLBACK_RELAXED` (counted as a fallback).

Failures never leave the vehicle without a command: a failed or non-finite solve applies the
next input of the last good plan (:attr:`SolveStatus.FALLBACK_SHIFTED`), and once that plan is
used up (or there is none) a hover command (:attr:`SolveStatus.FALLBACK_HOVER`); both are
counted in :attr:`Nmpc.fallback_count`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.control.ocp import (
    NBIAS,
    NREF,
    NmpcConfig,
    OcpDescription,
    build_problem,
    default_state_bounds,
    rotor_square_bounds,
)
from nmpc_offboard.control.solvers.base import BackendSolution
from nmpc_offboard.control.solvers.registry import make_backend
from nmpc_offboard.model import DX, DY, DZ, NX, PSI, hover_virtual_input, virtual_inputs
from nmpc_offboard.params import VehicleParams

__all__ = ["Nmpc", "NmpcConfig", "OcpDescription", "build_problem", "unwrap_reference"]

TWO_PI = 2.0 * math.pi
# A MAX_ITER iterate is used only if it satisfies the dynamics this well.
_MAX_ITER_RESIDUAL = 1e-6


@dataclass
class _Plan:
    """The last accepted solution and how many steps ago it was computed."""

    states: np.ndarray  # (H+1, 12)
    w: np.ndarray  # (H, 4)
    age: int = 0


def unwrap_reference(reference: np.ndarray, heading_rad: float) -> np.ndarray:
    """Shift the ψ column by a multiple of 2π so that its first row is nearest ``heading_rad``.

    The cost takes the ψ error as is (erratum 9): a reference of +179° seen from a heading of
    −179° must become −181°, not a 358° error. The shape of the window is kept.
    """
    ref = np.array(reference, dtype=float, copy=True)
    ref[:, 3] += TWO_PI * np.round((heading_rad - ref[0, 3]) / TWO_PI)
    return ref


class Nmpc:
    """Nonlinear MPC of the paper (Problem 1) with the exact virtual-input set."""

    name = "nmpc"

    def __init__(self, config: NmpcConfig | None = None, params: VehicleParams | None = None):
        self.config = NmpcConfig() if config is None else config
        self.params = VehicleParams() if params is None else params
        self._initial_params = self.params
        self._build()
        self._x_lo, self._x_hi = default_state_bounds(self.config)
        self.fallback_count = 0
        self.reset()

    @property
    def horizon(self) -> int:
        """H_p: the reference window has horizon + 1 rows."""
        return self.config.horizon

    @property
    def ts_s(self) -> float:
        return self.config.ts_s

    # ---- configuration at run time ------------------------------------------------------------
    def _build(self) -> None:
        self.description: OcpDescription = build_problem(self.config, self.params)
        self._backend = make_backend(self.description)
        self._w_lo, self._w_hi = rotor_square_bounds(self.params, self.config.horizon)
        self._buffers = _StepBuffers(self.description)
        self._mixer = self.params.mixer
        self._yaw_relaxed: tuple[tuple, bool] | None = None
        self._weights_cache: tuple[bool, np.ndarray] | None = None

    def reset(self) -> None:
        """Forget the plan, the multipliers, the applied input and any declared fault or rotor
        limit (a new flight: the parameters given at construction apply again). State bounds
        set with :meth:`set_state_bounds` are configuration and are kept."""
        if self.params != self._initial_params:
            self.set_params(self._initial_params)
        self._w_lo, self._w_hi = rotor_square_bounds(self.params, self.config.horizon)
        self._plan: _Plan | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._last_u = hover_virtual_input(self.params)
        self._bias = np.zeros(NBIAS)  # offset-free option: translational acceleration bias
        self._previous: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, x̂, ũ applied)
        self._step_input: tuple[float, np.ndarray] | None = None
        self.fallback_count = 0

    def set_params(self, params: VehicleParams) -> None:
        """Adopt new vehicle parameters; rotor limits only change bounds, anything else rebuilds."""
        if params == self.params:
            return
        rotor_only = params.replace(omega_min_rad_s=self.params.omega_min_rad_s,
                                    omega_max_rad_s=self.params.omega_max_rad_s) == self.params
        self.params = params
        if rotor_only:
            self._w_lo, self._w_hi = rotor_square_bounds(params, self.config.horizon)
        else:
            self._build()

    def set_rotor_limits(self, omega_min_rad_s: np.ndarray, omega_max_rad_s: np.ndarray) -> None:
        """Per-step rotor-speed limits, shape (4,) for all steps or (H_p, 4) step by step."""
        h = self.config.horizon
        lo = np.broadcast_to(np.asarray(omega_min_rad_s, dtype=float), (h, 4))
        hi = np.broadcast_to(np.asarray(omega_max_rad_s, dtype=float), (h, 4))
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo >= 0.0)
                and np.all(lo <= hi)):
            raise ValueError("rotor limits must be finite with 0 <= omega_min <= omega_max")
        self._w_lo, self._w_hi = np.square(lo), np.square(hi)

    def set_state_bounds(self, lo: np.ndarray | None, hi: np.ndarray | None) -> None:
        """Per-step bounds on the predicted states X_1..X_H, each (H_p, 12); None restores (7)."""
        if lo is None or hi is None:
            self._x_lo, self._x_hi = default_state_bounds(self.config)
            return
        shape = (self.config.horizon, NX)
        lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        if lo.shape != shape or hi.shape != shape:
            raise ValueError(f"state bounds must have shape {shape}, got {lo.shape}, {hi.shape}")
        self._x_lo, self._x_hi = lo.copy(), hi.copy()

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The untightened constraints (7) the true state should respect, each (12,)."""
        lo, hi = default_state_bounds(self.config)
        return lo[0], hi[0]

    # ---- the control step ---------------------------------------------------------------------
    def step(self, t_s: float, x_hat: np.ndarray, reference: np.ndarray,
             params: VehicleParams | None = None) -> ControlResult:
        """Solve Problem 1 at the estimate ``x_hat`` and return the first input (receding horizon)."""
        if params is not None:
            self.set_params(params)
        h = self.config.horizon
        self._step_input = None
        x_hat = np.asarray(x_hat, dtype=float).reshape(-1)
        reference = np.asarray(reference, dtype=float)
        if x_hat.shape != (NX,) or not np.isfinite(x_hat).all():
            return self._fallback("non-finite or malformed state estimate", 0.0)
        if reference.shape != (h + 1, NREF) or not np.isfinite(reference).all():
            return self._fallback(f"reference must be finite with shape {(h + 1, NREF)}", 0.0)
        self._step_input = (float(t_s), x_hat.copy())
        if self.config.offset_free:
            self._update_bias(float(t_s), x_hat)
        fused = self._fused_step(x_hat, reference)
        if fused is not None:
            return fused
        desc = self.description
        p = self._buffers.parameters(x_hat, reference, self._last_u, self._weights(), self._bias)
        lbz, ubz = self._buffers.bounds(self._w_lo, self._w_hi, self._x_lo, self._x_hi)
        z0, lam_x0, lam_g0 = self._initial_guess(x_hat)
        sol = self._backend.solve(p, lbz, ubz, z0, lam_x0, lam_g0)
        wall_ms = sol.wall_ms
        relaxed = ""
        if not self._acceptable(sol) and self._has_state_bounds():
            first = sol
            sol = self._solve_without_state_bounds(p, z0)
            wall_ms += sol.wall_ms
            if not self._acceptable(sol):
                return self._fallback(f"solver: {first.status}", wall_ms, first.iterations)
            relaxed = f"solver: {first.status} with the state bounds; solved without them"
            self.fallback_count += 1
        states, w = desc.unpack(sol.z)
        w = np.clip(w, self._w_lo, self._w_hi)  # interior-point iterates may touch bounds by ~1e-8
        self._plan = _Plan(states=states, w=w)
        self._lam_x, self._lam_g = sol.lam_x, sol.lam_g
        status = SolveStatus.OK if sol.success else SolveStatus.MAX_ITER
        info = {"fallback_reason": relaxed} if relaxed else {}
        if relaxed:
            status = SolveStatus.FALLBACK_RELAXED
        return self._command(w[0], status, wall_ms, sol.iterations, states,
                             {**info, "solver_status": sol.status, "cost": sol.cost,
                              "max_residual": sol.max_residual, "yaw_relaxed": self.yaw_relaxed,
                              "solver_cpu_ms": sol.cpu_ms}, plan_rad_s=np.sqrt(w))

    def _fused_step(self, x_hat: np.ndarray, reference: np.ndarray) -> ControlResult | None:
        """The ordinary step of a real-time-iteration backend as one compiled call
        (:mod:`~nmpc_offboard.control.solvers.fused`): the same warm start, QP and lower level
        as the step by parts, which runs instead whenever this returns None (no plan to shift,
        a reference jump, new bounds, a failed QP, a step to re-converge)."""
        step_fused = getattr(self._backend, "step_fused", None)
        plan = self._plan
        if (step_fused is None or plan is None or plan.age != 0 or not self.config.warm_start
                or self._lam_x is None or self._lam_g is None):
            return None
        psi_offset = TWO_PI * np.round((float(x_hat[PSI]) - reference[0, 3]) / TWO_PI)
        lbz, ubz = self._buffers.bounds(self._w_lo, self._w_hi, self._x_lo, self._x_hi)
        out = step_fused(x_hat, reference, float(psi_offset), self._last_u, self._weights(),
                         self._bias, plan.states, plan.w, self._lam_x, self._lam_g, lbz, ubz,
                         self._w_lo, self._w_hi)
        if out is None:
            return None
        self._plan = _Plan(states=out.states, w=out.w)
        self._lam_x, self._lam_g = out.lam_x, out.lam_g
        self._last_u = out.u_tilde
        self._previous = None if self._step_input is None else (*self._step_input, out.u_tilde)
        info = {"solver_status": "rti", "cost": out.cost, "max_residual": out.max_residual,
                "yaw_relaxed": self.yaw_relaxed, "solver_cpu_ms": 0.0}
        if self.config.offset_free:
            info["bias_m_s2"] = self._bias.tolist()
        info["fallback_count"] = self.fallback_count
        return ControlResult(omega_rad_s=out.omega, u_tilde=out.u_tilde, status=SolveStatus.OK,
                             solve_ms=out.wall_ms, iterations=1, predicted_states=out.states,
                             saturated=False, info=info, omega_plan_rad_s=out.omega_plan,
                             state_bounds=(self._x_lo, self._x_hi))

    @property
    def bias_m_s2(self) -> np.ndarray:
        """The estimated translational acceleration bias [a_x, a_y, a_z] (offset-free option)."""
        return self._bias.copy()

    def _update_bias(self, t_s: float, x_hat: np.ndarray) -> None:
        """Filter the one-step prediction error of the velocities into an acceleration bias.

        Skipped when the steps are not one Ts apart, and when the error exceeds the limit on any
        axis (a jump of the state, e.g. an impulse, is not a persistent disturbance).
        """
        if self._previous is None:
            return
        t_prev, x_prev, u_prev = self._previous
        ts = self.config.ts_s
        if abs((t_s - t_prev) - ts) > 0.01 * ts:
            return
        x_pred = np.asarray(self.description.discrete_model(x_prev, u_prev)).reshape(-1)
        accel = (x_hat[[DX, DY, DZ]] - x_pred[[DX, DY, DZ]]) / ts
        if np.all(np.abs(accel) <= self.config.bias_limit_m_s2):
            self._bias += self.config.bias_filter * (accel - self._bias)

    @property
    def yaw_relaxed(self) -> bool:
        """True when the rotor limits admit no torque-free hover (e.g. a rotor below the hover
        speed): the heading cannot be held, so λ_ψ is set to 0 rather than trading altitude
        for heading (DESIGN.md §5: relax the yaw reference, do not fail)."""
        key = (self._w_lo, self._w_hi, self.params)
        if self._yaw_relaxed is None or not _same_objects(self._yaw_relaxed[0], key):
            w_hover = self.params.hover_omega_rad_s**2
            relaxed = bool(np.any(self._w_hi[0] < w_hover) or np.any(self._w_lo[0] > w_hover))
            self._yaw_relaxed = (key, relaxed)  # the bounds are replaced, never changed in place
        return self._yaw_relaxed[1]

    def _weights(self) -> np.ndarray:
        relaxed = self.yaw_relaxed
        if self._weights_cache is None or self._weights_cache[0] != relaxed:
            weights = self.description.default_weights()
            if relaxed:
                weights[3] = 0.0
            self._weights_cache = (relaxed, weights)
        return self._weights_cache[1]

    def _solve_without_state_bounds(self, p: np.ndarray, z0: np.ndarray) -> BackendSolution:
        """Problem 1 with the rotor box alone, which is always feasible.

        Hard state bounds (a tilt limit, a floor) are infeasible from an estimate already beyond
        them (a gust, a late command): X_1 is nearly fixed by x̂. The tracking cost brings the
        vehicle back; replaying the last plan would apply inputs made for another state.
        """
        lbz, ubz = self.description.bounds(self._w_lo, self._w_hi, *_free_state_bounds(self._x_lo))
        return self._backend.solve(p, lbz, ubz, z0, None, None)

    def _has_state_bounds(self) -> bool:
        return bool(np.any(np.isfinite(self._x_lo)) or np.any(np.isfinite(self._x_hi)))

    def _acceptable(self, sol: BackendSolution) -> bool:
        if not (np.isfinite(sol.z).all() and math.isfinite(sol.cost)):
            return False
        if sol.success:
            return True
        return sol.hit_limit and sol.max_residual <= _MAX_ITER_RESIDUAL

    def _initial_guess(self, x_hat: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Shifted last plan (primal and dual) or, without one, hover at the estimate."""
        desc = self.description
        h = self.config.horizon
        if self._plan is None or not self.config.warm_start:
            states = np.tile(x_hat, (h + 1, 1))
            w = np.clip(np.full((h, 4), self.params.hover_omega_rad_s**2), self._w_lo, self._w_hi)
            return desc.pack(states, w), None, None
        warm = self._lam_x is not None and self._lam_g is not None and self._plan.age == 0
        if warm and h > 1:
            return self._buffers.shifted_guess(x_hat, self._plan.states, self._plan.w, self._w_lo,
                                               self._w_hi, self._lam_x, self._lam_g)
        shift = self._plan.age + 1
        states = _shift_rows(self._plan.states, shift)
        states[0] = x_hat
        w = np.clip(_shift_rows(self._plan.w, shift), self._w_lo, self._w_hi)
        z0 = desc.pack(states, w)
        if self._lam_x is None or self._lam_g is None or self._plan.age > 0:
            return z0, None, None
        lam_states, lam_w = desc.unpack(self._lam_x)
        lam_x0 = desc.pack(_shift_rows(lam_states, 1), _shift_rows(lam_w, 1))
        lam_g0 = _shift_rows(self._lam_g[desc.g_index], 1).reshape(-1)
        return z0, lam_x0, lam_g0

    def _fallback(self, reason: str, wall_ms: float, iterations: int = 0) -> ControlResult:
        """Next input of the last good plan, else hover; the multipliers are dropped."""
        self.fallback_count += 1
        self._lam_x = self._lam_g = None
        h = self.config.horizon
        plan = self._plan
        if plan is not None and plan.age + 1 < h:
            plan.age += 1
            w = np.clip(plan.w[plan.age], self._w_lo[0], self._w_hi[0])
            if np.all(np.isfinite(w)):
                return self._command(w, SolveStatus.FALLBACK_SHIFTED, wall_ms, iterations,
                                     None, {"fallback_reason": reason})
        self._plan = None
        w = np.clip(np.full(4, self.params.hover_omega_rad_s**2), self._w_lo[0], self._w_hi[0])
        return self._command(w, SolveStatus.FALLBACK_HOVER, wall_ms, iterations, None,
                             {"fallback_reason": reason})

    def _command(self, w0: np.ndarray, status: SolveStatus, wall_ms: float, iterations: int,
                 states: np.ndarray | None, info: dict, plan_rad_s: np.ndarray | None = None
                 ) -> ControlResult:
        """Lower level (§4.3, (18)): the rotor speeds for ũ = M·W, then ũ by (3); remember ũ
        for the next slew term.

        W is clipped into the rotor box, where (18) is exact and never saturates: Ω = √W. This
        is what :func:`~nmpc_offboard.allocation.allocate` returns for ũ = M·W up to rounding
        (it solves M·Ω² = ũ by its priority stages: the same Ω to about 1e-15 relative,
        tests/nmpc_offboard/control/test_nmpc.py), without its generality, which cost a
        tenth of the compiled step's time.
        """
        omega = np.sqrt(np.clip(w0, self._w_lo[0], self._w_hi[0]))
        u_tilde = virtual_inputs(omega, self.params)
        self._last_u = u_tilde
        # The (x̂, ũ) pair of this step for the next bias update; none after a bad estimate.
        self._previous = None if self._step_input is None else (*self._step_input, u_tilde)
        if self.config.offset_free:
            info["bias_m_s2"] = self._bias.tolist()
        info = dict(info, fallback_count=self.fallback_count)
        return ControlResult(omega_rad_s=omega, u_tilde=u_tilde, status=status, solve_ms=wall_ms,
                             iterations=iterations, predicted_states=states,
                             saturated=False, info=info, omega_plan_rad_s=plan_rad_s,
                             state_bounds=(self._x_lo, self._x_hi))


def _free_state_bounds(like: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """No bounds on the predicted states (the relaxed retry of :meth:`Nmpc.step`)."""
    return np.full_like(like, -np.inf), np.full_like(like, np.inf)


def _shift_rows(a: np.ndarray, shift: int) -> np.ndarray:
    """Drop the first ``shift`` rows and repeat the last one to keep the shape."""
    shift = min(shift, a.shape[0] - 1)
    return np.concatenate([a[shift:], np.repeat(a[-1:], shift, axis=0)], axis=0)


def _same_objects(a: tuple, b: tuple) -> bool:
    """The same objects (identity): cached values derived from arrays that are replaced, never
    changed in place, stay valid while the arrays do."""
    return len(a) == len(b) and all(x is y for x, y in zip(a, b, strict=True))


class _StepBuffers:
    """Preallocated run-time vectors of one description, filled in place every step.

    The backend reads p, the bounds and the initial guess once per step; building them with
    :meth:`OcpDescription.pack_parameters`, :meth:`OcpDescription.bounds` and fancy-indexed
    packing allocated some twenty arrays per step. The values written here are the same,
    element by element, as those methods give (the same operations in the same order), so the
    solves do not change by a bit. The bounds are rebuilt only when one of the arrays they come
    from is replaced (the controller replaces them, it never changes them in place).
    """

    def __init__(self, description: OcpDescription):
        d = description
        h = d.horizon
        self.description = d
        self.p = np.zeros(int(d.p.numel()))
        sl = d.p_slices
        self._x0, self._ref = self.p[sl["x0"]], self.p[sl["reference"]].reshape(h + 1, NREF)
        self._u_prev, self._weights = self.p[sl["u_prev"]], self.p[sl["weights"]]
        self._bias = self.p[sl["bias"]]
        stage = NX + 4
        # The z layout is [X_0, W_0, ..., X_{H-1}, W_{H-1}, X_H]: H stages of 16, then X_H.
        contiguous = (np.array_equal(d.x_index[:h].ravel() // stage, np.repeat(np.arange(h), NX))
                      and np.array_equal(d.g_index.ravel(), np.arange(d.n_g)))
        self.shift_in_place = contiguous and h > 1
        self.z0, self.lam_x0, self.lam_g0 = np.zeros(d.n_z), np.zeros(d.n_z), np.zeros(d.n_g)
        self._stages = [v[:h * stage].reshape(h, stage) for v in (self.z0, self.lam_x0)]
        self._bounds_key: tuple = ()
        self._bounds: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))

    def parameters(self, x_hat: np.ndarray, reference: np.ndarray, u_prev: np.ndarray,
                   weights: np.ndarray, bias: np.ndarray) -> np.ndarray:
        """p of :meth:`OcpDescription.pack_parameters` with the reference unwrapped
        (:func:`unwrap_reference`); inputs already checked finite and of the right shape."""
        self._x0[:] = x_hat
        ref = self._ref
        ref[:] = reference
        ref[:, 3] += TWO_PI * np.round((float(x_hat[PSI]) - ref[0, 3]) / TWO_PI)
        self._u_prev[:] = u_prev
        self._weights[:] = weights
        self._bias[:] = bias
        return self.p

    def bounds(self, w_lo: np.ndarray, w_hi: np.ndarray, x_lo: np.ndarray, x_hi: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """(lbz, ubz) of :meth:`OcpDescription.bounds`, read-only, rebuilt when an input array
        is replaced."""
        key = (w_lo, w_hi, x_lo, x_hi)
        if not _same_objects(self._bounds_key, key):
            lbz, ubz = self.description.bounds(w_lo, w_hi, x_lo, x_hi)
            lbz.flags.writeable = ubz.flags.writeable = False
            self._bounds_key, self._bounds = key, (lbz, ubz)
        return self._bounds

    def shifted_guess(self, x_hat: np.ndarray, states: np.ndarray, w: np.ndarray,
                      w_lo: np.ndarray, w_hi: np.ndarray, lam_x: np.ndarray, lam_g: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The last plan and its multipliers shifted by one step (the last stage repeated), X_0
        set to x̂ and W clipped to the box: :meth:`Nmpc._initial_guess` for a fresh plan, written
        by slices into the preallocated vectors."""
        if not self.shift_in_place:
            raise ValueError("the description's layout is not stage-contiguous")
        z_st, lam_st = self._stages
        h = z_st.shape[0]
        z_st[:-1, :NX] = states[1:h]
        z_st[-1, :NX] = states[h]
        z_st[0, :NX] = x_hat
        self.z0[h * (NX + 4):] = states[h]
        z_w = z_st[:, NX:]
        z_w[:-1] = w[1:]
        z_w[-1] = w[-1]
        np.clip(z_w, w_lo, w_hi, out=z_w)
        tail = h * (NX + 4)
        lam_st[:-1] = lam_x[NX + 4:tail].reshape(h - 1, NX + 4)
        lam_st[-1, :NX] = lam_x[tail:]
        lam_st[-1, NX:] = lam_x[tail - 4:tail]
        self.lam_x0[tail:] = lam_x[tail:]
        self.lam_g0[:-NX] = lam_g[NX:]
        self.lam_g0[-NX:] = lam_g[-NX:]
        return self.z0, self.lam_x0, self.lam_g0
