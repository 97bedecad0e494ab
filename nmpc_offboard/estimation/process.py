"""The estimator's process model: the dynamics of each inner loop, its noise, the applied inputs.

:func:`process_model` gives, per inner loop of the vehicle (what it does with our command,
:data:`~nmpc_offboard.estimation.config.INNER_LOOPS`), the one CasADi Function of RK4 over
(x, ũ, dt) with its exact Jacobian (:mod:`nmpc_offboard.estimation.kalman` builds the EKF's
prediction on it) and the model's derivative ẋ; :class:`ProcessNoise` is Q for any dt;
:class:`InputHistory` remembers which input was applied when, so a prediction across a command
change uses each input over its own interval.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from nmpc_offboard.estimation.config import INNER_LOOPS
from nmpc_offboard.estimation.kalman import ModelEkf
from nmpc_offboard.frames import euler_rate_matrix, quaternion_wxyz_from_euler_zyx_symbolic
from nmpc_offboard.model import (
    DPHI,
    DPSI,
    DTHETA,
    DX,
    DY,
    DZ,
    NU_VIRTUAL,
    NX,
    PHI,
    PSI,
    THETA,
    X,
    Y,
    Z,
    continuous_dynamics,
    discrete_step,
    hover_virtual_input,
)
from nmpc_offboard.params import VehicleParams

TIME_EPS_S = 1e-9
_Q_CACHE_SIZE = 64  # distinct step lengths remembered by ProcessNoise
MAX_INPUT_HISTORY = 256  # 5 s of 50 Hz commands, well beyond max_gap_s
# Pairs (angle or position, its rate) in the state order (5a), for the process noise blocks.
_PAIRS = ((PHI, DPHI), (THETA, DTHETA), (PSI, DPSI), (Z, DZ), (X, DX), (Y, DY))


Dynamics = Callable[[np.ndarray, np.ndarray], np.ndarray]  # ẋ = f(x, ũ) on NumPy values
PX4_ATTITUDE_GAINS_PER_S = (6.5, 6.5, 2.8)  # MC_ROLL_P, MC_PITCH_P, MC_YAW_P defaults
# ũ of each inner loop's model: the virtual inputs (9) behind the rotors, the thrust and rates
# (padded to the same length) behind a rate loop, and the attitude target after them.
INPUT_SIZES = {"rotors": NU_VIRTUAL, "rates": NU_VIRTUAL, "hold": NU_VIRTUAL, "attitude": 8}


@dataclass(frozen=True)
class ProcessModel:
    """The process model of one inner loop.

    Attributes
    ----------
    inner_loop : which one (:data:`~nmpc_offboard.estimation.config.INNER_LOOPS`).
    step : CasADi ``F(x[12], u[nu], dt) -> (x_next[12], A[12x12])``: RK4 of the model, with
        ``A = ∂x_next/∂x`` exact (algorithmic differentiation of the integrator) for any dt, so
        one Function serves the irregular intervals between measurements.
    derivative : ẋ = f(x, ũ) on NumPy values (the covariance of an uncertain switching time,
        a late measurement carried forward).
    hover_input : ũ of a hover (U1 = mg, nothing else; no attitude target): the input before
        the first command.
    """

    inner_loop: str
    step: ca.Function
    derivative: Dynamics
    hover_input: np.ndarray

    @property
    def nu(self) -> int:
        """The length of ũ."""
        return len(self.hover_input)


def inner_loop_dynamics(x: ca.SX, u: ca.SX, params: VehicleParams, inner_loop: str,
                        rate_time_constant_s: float,
                        attitude_gains_per_s: tuple[float, float, float] = PX4_ATTITUDE_GAINS_PER_S
                        ) -> ca.SX:
    """ẋ of the process model of ``inner_loop``, on CasADi symbols (exact Jacobians).

    ``"rotors"``: the nominal model (2), ũ = [U1..U4, Ω_r] of the rotor speeds (3).
    ``"rates"``: ũ = [U1, p_c, q_c, r_c, 0], the collective thrust (N) and the body rates FLU
    (rad/s) commanded to the vehicle's own rate loop. Translation is that of (2) with U1 along
    the body z axis of the estimated attitude; rotation is the rate loop as a first-order response
    of the body rates ω = W(φ, θ)·η̇ toward the command, ω̇ = (ω_c − ω)/τ, written in the
    Euler-rate states (5a): η̈ = W⁻¹·(ω̇ − Ẇ·η̇). Neither the torques nor the inertia enter:
    the vehicle's controller, not our allocation, turns the rates into rotor speeds.
    ``"hold"``: ũ as for ``"rates"``, rotation without input (η̈ = 0: the rates a random walk
    driven by the angular process noise, the attitude telemetry carrying the rotation).
    ``"attitude"``: ũ = [U1, p_ff, q_ff, r_ff, φ_sp, θ_sp, ψ_sp, k]: an attitude target (ZYX
    Euler angles, ENU/FLU) with feed-forward body rates, to the vehicle's attitude loop, whose
    rate command is PX4's, ω_c = ω_ff + k·K ⊙ e with e = 2·sgn(w)·(x, y, z) of the error
    quaternion q⁻¹ ⊗ q_sp (body frame) and K ``attitude_gains_per_s``; then the rate loop as for
    ``"rates"``. k = 1 with a target, 0 without (a hover fallback or the ground substitute:
    the feed-forward rates alone). PX4's yaw-weight blending of the error is not modelled.
    """
    _check_inner_loop(inner_loop)
    if inner_loop == "rotors":
        return continuous_dynamics(x, u, params)
    xdot = continuous_dynamics(x, ca.vertcat(u[0], 0.0, 0.0, 0.0, 0.0), params)  # (2d-f)
    rows = [xdot[i] for i in range(NX)]
    if inner_loop == "hold":
        eta_ddot = ca.SX.zeros(3)
    else:
        omega_c = u[1:4]
        if inner_loop == "attitude":
            omega_c = omega_c + u[7] * _attitude_error(x, u[4:7]) * ca.DM(attitude_gains_per_s)
        eta_ddot = _rate_response(rate_time_constant_s)(x, omega_c)
    rows[DPHI], rows[DTHETA], rows[DPSI] = eta_ddot[0], eta_ddot[1], eta_ddot[2]
    return ca.vertcat(*rows)


def _check_inner_loop(inner_loop: str) -> None:
    if inner_loop not in INNER_LOOPS:
        raise ValueError(f"unknown inner loop {inner_loop!r}; choose one of {INNER_LOOPS}")


def _attitude_error(x: ca.SX, target_rad: ca.SX) -> ca.SX:
    """PX4's attitude error (body frame, rad): 2·sgn(w)·vec(q⁻¹ ⊗ q_sp), the rotation from the
    state's attitude to the target, about its shortest axis."""
    q = quaternion_wxyz_from_euler_zyx_symbolic(x[PHI], x[THETA], x[PSI])
    t = quaternion_wxyz_from_euler_zyx_symbolic(target_rad[0], target_rad[1], target_rad[2])
    w = q[0] * t[0] + q[1] * t[1] + q[2] * t[2] + q[3] * t[3]  # (q⁻¹ ⊗ t).w
    v = q[0] * t[1:4] - t[0] * q[1:4] - ca.cross(q[1:4], t[1:4])  # (q⁻¹ ⊗ t).xyz
    return 2.0 * ca.if_else(w >= 0.0, 1.0, -1.0) * v


@functools.lru_cache(maxsize=16)
def _rate_response(rate_time_constant_s: float) -> ca.Function:
    """CasADi ``g(x[12], ω_c[3]) -> η̈[3]`` of the rate loop's first-order response (see
    :func:`inner_loop_dynamics`). A Function of its own symbols, so Ẇ·η̇ comes from algorithmic
    differentiation of W(φ, θ)·η̇ along (φ̇, θ̇) (an RK4 stage's state is an expression, which
    CasADi does not differentiate with respect to)."""
    x = ca.SX.sym("x", NX)
    omega_c = ca.SX.sym("omega_c", 3)
    W = euler_rate_matrix(x[PHI], x[THETA])
    omega = ca.mtimes(W, ca.vertcat(x[DPHI], x[DTHETA], x[DPSI]))
    w_dot_eta_dot = ca.jtimes(omega, ca.vertcat(x[PHI], x[THETA]), ca.vertcat(x[DPHI], x[DTHETA]))
    omega_dot = (omega_c - omega) / rate_time_constant_s
    return ca.Function("rate_response", [x, omega_c], [ca.solve(W, omega_dot - w_dot_eta_dot)])


@functools.lru_cache(maxsize=16)
def process_model(params: VehicleParams, substeps: int = 1, inner_loop: str = "rotors",
                  rate_time_constant_s: float = 1.0,
                  attitude_gains_per_s: tuple[float, float, float] = PX4_ATTITUDE_GAINS_PER_S
                  ) -> ProcessModel:
    """The process model of ``inner_loop`` (``rate_time_constant_s``: τ of the rate loop,
    ``attitude_gains_per_s``: K of the attitude loop; see :func:`inner_loop_dynamics`)."""
    _check_inner_loop(inner_loop)
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", INPUT_SIZES[inner_loop])
    dt = ca.SX.sym("dt")
    f = functools.partial(inner_loop_dynamics, params=params, inner_loop=inner_loop,
                          rate_time_constant_s=rate_time_constant_s,
                          attitude_gains_per_s=attitude_gains_per_s)
    x_next = discrete_step(f, x, u, dt, "rk4", substeps)
    step = ca.Function("ekf_process", [x, u, dt], [x_next, ca.densify(ca.jacobian(x_next, x))],
                       ["x", "u", "dt"], ["x_next", "A"], {"cse": True})
    hover = np.zeros(INPUT_SIZES[inner_loop])
    hover[:NU_VIRTUAL] = hover_virtual_input(params)  # U1 = mg, no torques or rates, no target
    if inner_loop == "rotors":
        derivative: Dynamics = functools.partial(continuous_dynamics, params=params)
    else:
        fn = ca.Function("ekf_derivative", [x, u], [f(x, u)])
        derivative = lambda xv, uv: np.asarray(fn(xv, uv), dtype=float).ravel()  # noqa: E731
    return ProcessModel(inner_loop, step, derivative, hover)


def process_model_function(params: VehicleParams, substeps: int = 1) -> ca.Function:
    """CasADi ``F(x[12], u[5], dt) -> (x_next[12], A[12x12])``: RK4 of the nominal model (2)
    (the ``"rotors"`` :class:`ProcessModel`'s ``step``)."""
    return process_model(params, substeps).step


class ProcessNoise:
    """Q for a step of dt: per (angle, rate) and (position, velocity) pair, an acceleration white
    noise held over the step — filterpy's ``Q_discrete_white_noise(2, dt, var)`` block
    [[dt⁴/4, dt³/2], [dt³/2, dt²]]·var. Assembled from precomputed masks because dt changes from
    one measurement to the next (filterpy's own assembly costs ~100 µs a call)."""

    def __init__(self, angular_accel_var_rad2_s4: float, linear_accel_var_m2_s4: float) -> None:
        a, lin = angular_accel_var_rad2_s4, linear_accel_var_m2_s4
        self._masks = (np.zeros((NX, NX)), np.zeros((NX, NX)), np.zeros((NX, NX)))
        for (i, j), var in zip(_PAIRS, (a, a, a, lin, lin, lin), strict=True):
            self._masks[0][i, i] = var
            self._masks[1][i, j] = self._masks[1][j, i] = var
            self._masks[2][j, j] = var
        self._cache: dict[float, np.ndarray] = {}

    def __call__(self, dt_s: float) -> np.ndarray:
        """Q for ``dt_s`` (shared: not to be written into). The intervals between telemetry
        stamps repeat a few values (to the last bit), so the recent ones are kept."""
        Q = self._cache.get(dt_s)
        if Q is None:
            d2 = dt_s * dt_s
            Q = (0.25 * d2 * d2) * self._masks[0] + (0.5 * d2 * dt_s) * self._masks[1] \
                + d2 * self._masks[2]
            if len(self._cache) >= _Q_CACHE_SIZE:
                self._cache.clear()
            self._cache[dt_s] = Q
        return Q


class InputHistory:
    """The virtual inputs ũ applied, each held from its start time (vehicle clock) on, with the
    uncertainty (standard deviation, s) of that start time: 0 when it is known."""

    def __init__(self, u_initial: np.ndarray) -> None:
        self._entries: list[tuple[float, np.ndarray, float]] = [
            (-math.inf, np.array(u_initial, float), 0.0)]

    def __len__(self) -> int:
        return len(self._entries)

    def set(self, u: np.ndarray, t_from: float, timing_std_s: float = 0.0) -> None:
        """Apply ``u`` from ``t_from``; a later schedule is superseded."""
        self._entries = [e for e in self._entries if e[0] < t_from] + [(t_from, u.copy(),
                                                                         float(timing_std_s))]
        del self._entries[:-MAX_INPUT_HISTORY]

    def at(self, t: float) -> tuple[np.ndarray, float]:
        """The input held at ``t`` and the time it next changes (inf if none is scheduled)."""
        current, change = self._entries[0][1], math.inf
        for k, (t_from, u, _std) in enumerate(self._entries):
            if t_from <= t + TIME_EPS_S:
                current = u
                change = self._entries[k + 1][0] if k + 1 < len(self._entries) else math.inf
        return current, change

    def timing_std_at(self, t_change: float) -> float:
        """The start-time uncertainty of the input that begins at ``t_change`` (0 if none does)."""
        for t_from, _u, std in self._entries:
            if abs(t_from - t_change) <= TIME_EPS_S:
                return std
        return 0.0

    def prune(self, t_s: float) -> None:
        """Forget inputs superseded before ``t_s`` (the filter never predicts from before it)."""
        entries = self._entries  # start times strictly increase
        if len(entries) < 2 or entries[1][0] > t_s + TIME_EPS_S:
            return  # only the first entry is held at t_s: nothing is superseded (the usual case)
        keep = [k for k, e in enumerate(self._entries) if e[0] <= t_s + TIME_EPS_S]
        if keep:
            first = keep[-1]
            if first > 0 and self._entries[first][0] >= t_s - TIME_EPS_S:
                first -= 1  # an input starting right at t_s: its predecessor gives the change
            self._entries = self._entries[first:]

    def restart(self) -> None:
        """The clock restarted: keep only the last input, held from the beginning of time."""
        self._entries = [(-math.inf, self._entries[-1][1], 0.0)]


def propagate(ekf: ModelEkf, inputs: InputHistory, noise: ProcessNoise, dynamics: Dynamics,
              t_from: float, t_to: float, max_step_s: float) -> None:
    """Advance ``ekf`` (x̂, P at ``t_from``) to ``t_to`` through the input history, in RK4
    steps ≤ ``max_step_s`` that end where an input changes; at each change whose time is
    uncertain, P grows by :func:`switching_uncertainty` (``dynamics``: the process model's ẋ)."""
    t = t_from
    if t < t_to - TIME_EPS_S:
        switching_uncertainty(ekf, inputs, dynamics, t)  # a change right at t_from has not acted yet
    while t < t_to - TIME_EPS_S:
        u, t_change = inputs.at(t)
        seg_end = min(t_to, t_change)
        n = max(1, math.ceil((seg_end - t) / max_step_s - 1e-6))
        h = (seg_end - t) / n
        for _ in range(n):
            ekf.predict_over(h, u, noise(h))
        t = seg_end
        if t_change < t_to - TIME_EPS_S:
            switching_uncertainty(ekf, inputs, dynamics, t_change)


def switching_uncertainty(ekf: ModelEkf, inputs: InputHistory, dynamics: Dynamics,
                          t_change: float) -> None:
    """P += σ_t²·ΔfΔfᵀ where an input whose start time is uncertain by σ_t begins (Δf: the
    change of the process model's derivative ``dynamics`` it makes); applied once, when the
    prediction leaves ``t_change``."""
    std = inputs.timing_std_at(t_change)
    if std <= 0.0:
        return
    u_new = inputs.at(t_change)[0]
    u_old = inputs.at(t_change - 2.0 * TIME_EPS_S)[0]
    df = (np.asarray(dynamics(ekf.x, u_new), dtype=float)
          - np.asarray(dynamics(ekf.x, u_old), dtype=float))
    if np.all(np.isfinite(df)):
        ekf.P = ekf.P + (std * std) * np.outer(df, df)
