"""The estimator's process model: the nominal dynamics (2), its noise, and the applied inputs.

:func:`process_model_function` is the one CasADi Function of RK4 over (x, ũ, dt) with its exact
Jacobian (:mod:`nmpc_offboard.estimation.kalman` builds the EKF's prediction on it); :class:`ProcessNoise`
is Q for any dt; :class:`InputHistory` remembers which virtual input was applied when, so a
prediction across a command change uses each input over its own interval.
"""

from __future__ import annotations

import functools
import math

import casadi as ca
import numpy as np

from nmpc_offboard.estimation.kalman import ModelEkf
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
)
from nmpc_offboard.params import VehicleParams

TIME_EPS_S = 1e-9
_Q_CACHE_SIZE = 64  # distinct step lengths remembered by ProcessNoise
MAX_INPUT_HISTORY = 256  # 5 s of 50 Hz commands, well beyond max_gap_s
# Pairs (angle or position, its rate) in the state order (5a), for the process noise blocks.
_PAIRS = ((PHI, DPHI), (THETA, DTHETA), (PSI, DPSI), (Z, DZ), (X, DX), (Y, DY))


@functools.lru_cache(maxsize=16)
def process_model_function(params: VehicleParams, substeps: int = 1) -> ca.Function:
    """CasADi ``F(x[12], u[5], dt) -> (x_next[12], A[12x12])``: RK4 of the nominal model (2).

    ``A = ∂x_next/∂x`` is exact (algorithmic differentiation of the integrator), for any dt, so
    one Function serves the irregular intervals between measurements.
    """
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU_VIRTUAL)
    dt = ca.SX.sym("dt")
    x_next = discrete_step(lambda xx, uu: continuous_dynamics(xx, uu, params), x, u, dt, "rk4",
                           substeps)
    return ca.Function("ekf_process", [x, u, dt], [x_next, ca.densify(ca.jacobian(x_next, x))],
                       ["x", "u", "dt"], ["x_next", "A"], {"cse": True})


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


def propagate(ekf: ModelEkf, inputs: InputHistory, noise: ProcessNoise, params: VehicleParams,
              t_from: float, t_to: float, max_step_s: float) -> None:
    """Advance ``ekf`` (x̂, P at ``t_from``) to ``t_to`` through the input history, in RK4
    steps ≤ ``max_step_s`` that end where an input changes; at each change whose time is
    uncertain, P grows by :func:`switching_uncertainty`."""
    t = t_from
    if t < t_to - TIME_EPS_S:
        switching_uncertainty(ekf, inputs, params, t)  # a change right at t_from has not acted yet
    while t < t_to - TIME_EPS_S:
        u, t_change = inputs.at(t)
        seg_end = min(t_to, t_change)
        n = max(1, math.ceil((seg_end - t) / max_step_s - 1e-6))
        h = (seg_end - t) / n
        for _ in range(n):
            ekf.predict_over(h, u, noise(h))
        t = seg_end
        if t_change < t_to - TIME_EPS_S:
            switching_uncertainty(ekf, inputs, params, t_change)


def switching_uncertainty(ekf: ModelEkf, inputs: InputHistory, params: VehicleParams,
                          t_change: float) -> None:
    """P += σ_t²·ΔfΔfᵀ where an input whose start time is uncertain by σ_t begins (Δf: the
    change of the model's derivative it makes); applied once, when the prediction leaves
    ``t_change``."""
    std = inputs.timing_std_at(t_change)
    if std <= 0.0:
        return
    u_new = inputs.at(t_change)[0]
    u_old = inputs.at(t_change - 2.0 * TIME_EPS_S)[0]
    df = (np.asarray(continuous_dynamics(ekf.x, u_new, params), dtype=float)
          - np.asarray(continuous_dynamics(ekf.x, u_old, params), dtype=float))
    if np.all(np.isfinite(df)):
        ekf.P = ekf.P + (std * std) * np.outer(df, df)
