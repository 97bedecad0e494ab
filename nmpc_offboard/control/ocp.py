"""Problem 1 of the paper, transcribed once into a parametric NLP (multiple shooting, CasADi SX).

This module only *describes* the optimal-control problem: decision variables, parameters, cost,
constraints and how run-time values map onto them. Solving is the job of a backend
(:mod:`nmpc_offboard.control.solvers.registry`), so that faster backends (a real-time iteration, generated C)
consume the same description (acados' "describe once, build once, solve every tick").

Formulation (DESIGN.md §4, §5):

- Decision variables, interleaved per stage: ``z = [X0, W0, X1, W1, ..., X_{H-1}, W_{H-1}, X_H]``
  with X_i the state (5a) and ``W_i = Ω²`` the squared rotor speeds of step i. The virtual inputs
  are ``ũ_i = [M·W_i, Ω_r]`` (3): optimising W inside the per-rotor box
  ``[Ω_min², Ω_max²]`` is the *exact* feasible set of ``U1..U4`` (the polytope of §5), not the
  bounding box of (11b)/(16d).
- Ω_r, which is not independent of the rotor speeds (erratum 2), is held over one prediction at
  its last applied value (a parameter); J_r is tiny, so the gyroscopic error is negligible.
- Constraints: ``X0 = x̂`` (16e) and ``X_{i+1} = F(X_i, ũ_i)`` (16b, erratum 4) as equalities;
  the state bounds (7)/(16c) on X_1..X_H and the rotor bounds on W_0..W_{H-1} as *simple bounds*
  of the NLP, supplied at every solve, so a fault (new Ω_max) or tightened state bounds take
  effect at the next step without rebuilding.
- Cost (12)-(14) with squared errors (erratum 8):
  ``Σ_{i=1..H} λ_x e_x² + λ_y e_y² + λ_z e_z² + λ_ψ e_ψ²  +  λ_Δu Σ_{j=0..H-1} ‖S⁻¹ Δũ_j‖²``
  where Δũ_0 = ũ_0 − ũ(k−1) uses the previously applied input (14b). Ω_r is held, so its
  increments are zero. S = diag(range of U1..U4 over the nominal rotor box) makes the slew term
  dimensionless (U1 and U2, U3 are in N, U4 in N·m; the paper does not say how it scales them).
  ``du_scaling="none"`` gives the unscaled paper form. The ψ error is taken as is: the caller
  unwraps the reference near the current heading (erratum 9).
- Parameters p (layout: :attr:`OcpDescription.p_slices`): x̂, the reference window (H+1)×4,
  the previous applied ũ, the weights λ (run-time, so one can be relaxed), and a translational
  acceleration bias added to every prediction step (zero unless the offset-free option of the
  controller estimates it; not in the paper).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.model import (
    DISCRETISATIONS,
    DX,
    DY,
    DZ,
    NX,
    PHI,
    PSI,
    THETA,
    X,
    Y,
    Z,
    discrete_model_function,
)
from nmpc_offboard.params import VehicleParams

NW = 4  # squared rotor speeds per stage
NREF = 4  # reference columns [x, y, z, ψ]
NU_PREV = 5  # previous applied ũ = [U1..U4, Ω_r]
NWEIGHTS = 5  # λ_x, λ_y, λ_z, λ_ψ, λ_Δu
NBIAS = 3  # translational acceleration bias [a_x, a_y, a_z] (m/s²) of the offset-free option
# ipopt: reference; rti*: real-time iteration (nmpc_offboard.control.solvers; "-c": generated C,
# cached, interpreted fallback without a compiler; rti-c picks the QP form by horizon);
# fatrop; opti-cold: the paper-style baseline of the benchmark (Opti + IPOPT, cold start).
BACKENDS: tuple[str, ...] = ("ipopt", "rti", "rti-c", "rti-hpipm-c", "rti-dense", "rti-dense-c",
                             "fatrop", "opti-cold")
# What flying (`fly`, `demo`) uses unless told otherwise: the fastest backend that meets the
# tracking bound of 0.1 % of converged IPOPT's RMSE (`nmpc-offboard bench`, docs/performance.md).
# NmpcConfig's own default stays "ipopt", the reference.
FLY_BACKEND = "rti-c"
DU_SCALINGS: tuple[str, ...] = ("range", "none")
ANGLE_BOUND_RAD = math.pi / 2  # (1a)-(1b)


@dataclass(frozen=True)
class NmpcConfig:
    """Settings of the NMPC (Problem 1). Defaults are the paper's §5.2 values.

    Attributes
    ----------
    ts_s : sampling time Ts (s), also the prediction step.
    horizon : prediction horizon H_p (steps).
    discretisation : "rk4" (default; DESIGN.md §8) or "euler" (the paper's (6a)).
    substeps : integration steps per Ts inside the prediction.
    lambda_x, lambda_y, lambda_z, lambda_psi : tracking weights of (12) (1/m², 1/rad²).
    lambda_du : slew weight λ_Δu of (12)/(14).
    du_scaling : "range" (Δũ divided by each component's range) or "none" (raw SI units).
    max_tilt_rad : optional limit on |φ| and |θ| (a box on the Euler angles), tighter than the
        ±π/2 of (1a)-(1b); None keeps ±π/2.
    z_floor_m : optional floor z ≥ z_floor on the predicted states; None for no floor.
    backend : solver backend name (see BACKENDS).
    max_iter : solver iteration cap per step.
    tol : solver convergence tolerance.
    max_cpu_s : per-solve CPU-time cap handed to the solver (s); None for no cap.
    warm_start : start each solve from the shifted previous primal and dual solution (default);
        False starts every solve from hover at the estimate (the paper-style cold start).
    offset_free : estimate a constant translational acceleration bias from the one-step
        prediction error and add it to the prediction (not in the paper; off by default). It
        removes the lag and offsets that unmodelled drag or wind cause.
    bias_filter : first-order filter gain (0, 1] of the bias estimate per step.
    bias_limit_m_s2 : largest bias magnitude per axis; a one-step error beyond it is taken as a
        jump of the state (an impulse), not as a persistent disturbance, and ignored.
    """

    ts_s: float = 0.1
    horizon: int = 10
    discretisation: str = "rk4"
    substeps: int = 1
    lambda_x: float = 10.0
    lambda_y: float = 10.0
    lambda_z: float = 10.0
    lambda_psi: float = 10.0
    lambda_du: float = 0.1
    du_scaling: str = "range"
    max_tilt_rad: float | None = None
    z_floor_m: float | None = None
    backend: str = "ipopt"
    max_iter: int = 100
    tol: float = 1e-6
    max_cpu_s: float | None = None
    warm_start: bool = True
    offset_free: bool = False
    bias_filter: float = 0.3
    bias_limit_m_s2: float = 3.0

    def __post_init__(self) -> None:
        _check_positive("ts_s", self.ts_s)
        for name in ("horizon", "substeps", "max_iter"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ParamsError(name, value, "an integer >= 1")
        if self.discretisation not in DISCRETISATIONS:
            raise ParamsError("discretisation", self.discretisation, f"one of {DISCRETISATIONS}")
        for name in ("lambda_x", "lambda_y", "lambda_z", "lambda_psi", "lambda_du"):
            value = getattr(self, name)
            if not _finite(value) or value < 0.0:
                raise ParamsError(name, value, "a finite number >= 0")
        if self.du_scaling not in DU_SCALINGS:
            raise ParamsError("du_scaling", self.du_scaling, f"one of {DU_SCALINGS}")
        if self.max_tilt_rad is not None and (
            not _finite(self.max_tilt_rad) or not 0.0 < self.max_tilt_rad <= ANGLE_BOUND_RAD
        ):
            raise ParamsError("max_tilt_rad", self.max_tilt_rad, "a number in (0, π/2] rad or None")
        if self.z_floor_m is not None and not _finite(self.z_floor_m):
            raise ParamsError("z_floor_m", self.z_floor_m, "a finite number (m) or None")
        if self.backend not in BACKENDS:
            raise ParamsError("backend", self.backend, f"one of {BACKENDS}")
        _check_positive("tol", self.tol)
        if self.max_cpu_s is not None:
            _check_positive("max_cpu_s", self.max_cpu_s)
        for name in ("warm_start", "offset_free"):
            if not isinstance(getattr(self, name), bool):
                raise ParamsError(name, getattr(self, name), "True or False")
        if not _finite(self.bias_filter) or not 0.0 < self.bias_filter <= 1.0:
            raise ParamsError("bias_filter", self.bias_filter, "a number in (0, 1]")
        _check_positive("bias_limit_m_s2", self.bias_limit_m_s2)

    @property
    def tilt_bound_rad(self) -> float:
        """The bound on |φ| and |θ| actually imposed."""
        return ANGLE_BOUND_RAD if self.max_tilt_rad is None else float(self.max_tilt_rad)


def default_state_bounds(config: NmpcConfig) -> tuple[np.ndarray, np.ndarray]:
    """The untightened state bounds (7) for X_1..X_H, each of shape (H_p, 12).

    Roll and pitch within ±π/2 (1a)-(1b) or the tilt limit; heading unbounded (erratum 9);
    the floor on z if configured; everything else free.
    """
    lo = np.full((config.horizon, NX), -np.inf)
    hi = np.full((config.horizon, NX), np.inf)
    for i in (PHI, THETA):
        lo[:, i], hi[:, i] = -config.tilt_bound_rad, config.tilt_bound_rad
    if config.z_floor_m is not None:
        lo[:, Z] = config.z_floor_m
    return lo, hi


def rotor_square_bounds(params: VehicleParams, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-step bounds [Ω_min², Ω_max²] on W, each of shape (H_p, 4)."""
    return (np.tile(np.square(params.omega_min), (horizon, 1)),
            np.tile(np.square(params.omega_max), (horizon, 1)))


def du_scale(config: NmpcConfig, params: VehicleParams) -> np.ndarray:
    """S of the slew term: the range of U1..U4 over the nominal rotor box, or ones."""
    if config.du_scaling == "none":
        return np.ones(NW)
    m = params.mixer
    lo, hi = np.square(params.omega_min), np.square(params.omega_max)
    # Range of a linear function over a box: Σ |m_ij| (hi_j − lo_j).
    scale = np.abs(m) @ (hi - lo)
    return np.where(scale > 0.0, scale, 1.0)


@dataclass(frozen=True)
class OcpDescription:
    """The symbolic problem and the maps from run-time values to its vectors.

    Attributes
    ----------
    z, p : decision-variable and parameter symbols (CasADi SX columns).
    cost : scalar objective; g : equality-constraint residuals (lbg = ubg = 0).
    x_index : (H+1, 12) positions of X_i in z; w_index : (H, 4) positions of W_i in z.
    g_index : (H+1, 12) positions of the residual blocks (initial state, then dynamics) in g.
    discrete_model : F(x, ũ) → x_next used in the prediction.
    du_scale : S of the slew term (4,).
    """

    config: NmpcConfig
    params: VehicleParams
    z: ca.SX
    p: ca.SX
    cost: ca.SX
    g: ca.SX
    x_index: np.ndarray
    w_index: np.ndarray
    g_index: np.ndarray
    discrete_model: ca.Function
    du_scale: np.ndarray = field(repr=False)

    @property
    def horizon(self) -> int:
        return self.config.horizon

    @property
    def n_z(self) -> int:
        return int(self.z.numel())

    @property
    def n_g(self) -> int:
        return int(self.g.numel())

    @property
    def p_slices(self) -> dict[str, slice]:
        """Where each run-time value sits in p (the layout of :meth:`pack_parameters`)."""
        sizes = (("x0", NX), ("reference", (self.horizon + 1) * NREF), ("u_prev", NU_PREV),
                 ("weights", NWEIGHTS), ("bias", NBIAS))
        out, start = {}, 0
        for name, size in sizes:
            out[name] = slice(start, start + size)
            start += size
        return out

    def default_weights(self) -> np.ndarray:
        """[λ_x, λ_y, λ_z, λ_ψ, λ_Δu] of the configuration."""
        c = self.config
        return np.array([c.lambda_x, c.lambda_y, c.lambda_z, c.lambda_psi, c.lambda_du])

    def pack_parameters(self, x0: np.ndarray, reference: np.ndarray, u_prev: np.ndarray,
                        weights: np.ndarray | None = None, bias_m_s2: np.ndarray | None = None
                        ) -> np.ndarray:
        """p = [x̂ (12), reference (H+1)×4, previous applied ũ (5), weights (5), bias (3)].

        The weights are run-time values so that a controller can relax one (e.g. λ_ψ when a
        degraded rotor cannot hold the heading) without rebuilding; default: the config's.
        """
        h = self.horizon
        x0 = np.asarray(x0, dtype=float).reshape(NX)
        ref = np.asarray(reference, dtype=float)
        if ref.shape != (h + 1, NREF):
            raise ValueError(f"reference must have shape {(h + 1, NREF)}, got {ref.shape}")
        u_prev = np.asarray(u_prev, dtype=float).reshape(NU_PREV)
        w = self.default_weights() if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (NWEIGHTS,) or not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise ValueError(f"weights must be {NWEIGHTS} finite values >= 0, got {w}")
        bias = np.zeros(NBIAS) if bias_m_s2 is None else np.asarray(bias_m_s2, dtype=float)
        if bias.shape != (NBIAS,) or not np.all(np.isfinite(bias)):
            raise ValueError(f"bias must be {NBIAS} finite values, got {bias}")
        return np.concatenate([x0, ref.reshape(-1), u_prev, w, bias])

    def bounds(self, w_lo: np.ndarray, w_hi: np.ndarray, x_lo: np.ndarray, x_hi: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Simple bounds (lbz, ubz): W_i in [w_lo_i, w_hi_i], X_i (i ≥ 1) in [x_lo, x_hi].

        X_0 is left free: it is pinned by (16e), and bounding it would make the problem
        infeasible whenever the estimate is already outside the bounds.
        """
        lbz = np.full(self.n_z, -np.inf)
        ubz = np.full(self.n_z, np.inf)
        lbz[self.w_index] = w_lo
        ubz[self.w_index] = w_hi
        lbz[self.x_index[1:]] = x_lo
        ubz[self.x_index[1:]] = x_hi
        return lbz, ubz

    def pack(self, states: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Decision vector from states (H+1, 12) and squared rotor speeds (H, 4)."""
        z = np.empty(self.n_z)
        z[self.x_index] = states
        z[self.w_index] = w
        return z

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(states (H+1, 12), W (H, 4)) from a decision vector."""
        z = np.asarray(z, dtype=float).reshape(-1)
        return z[self.x_index], z[self.w_index]


def build_problem(config: NmpcConfig, params: VehicleParams) -> OcpDescription:
    """Transcribe Problem 1 (16) by multiple shooting into a parametric NLP."""
    h = config.horizon
    mixer = ca.DM(params.mixer)
    scale = du_scale(config, params)
    inv_scale = ca.DM(1.0 / scale)
    F = discrete_model_function(params, config.ts_s, config.discretisation, config.substeps)

    xs = [ca.SX.sym(f"X{i}", NX) for i in range(h + 1)]
    ws = [ca.SX.sym(f"W{i}", NW) for i in range(h)]
    p_x0 = ca.SX.sym("x0", NX)
    p_ref = ca.SX.sym("ref", (h + 1) * NREF)
    p_uprev = ca.SX.sym("u_prev", NU_PREV)
    p_weights = ca.SX.sym("weights", NWEIGHTS)
    p_bias = ca.SX.sym("bias", NBIAS)
    omega_r = p_uprev[4]  # erratum 2: Ω_r held at its last applied value

    weights = [p_weights[j] for j in range(4)]
    lambda_du = p_weights[4]
    tracked = (X, Y, Z, PSI)
    cost = ca.SX(0)
    residuals = [xs[0] - p_x0]  # (16e)
    u_before = p_uprev[0:4]
    # A constant acceleration bias a over one step shifts position by a·Ts²/2, velocity by a·Ts.
    ts = config.ts_s
    offset = ca.SX.zeros(NX)
    for axis, (pos, vel) in enumerate(((X, DX), (Y, DY), (Z, DZ))):
        offset[pos] = 0.5 * ts**2 * p_bias[axis]
        offset[vel] = ts * p_bias[axis]
    for i in range(h):
        u14 = ca.mtimes(mixer, ws[i])
        residuals.append(xs[i + 1] - F(xs[i], ca.vertcat(u14, omega_r)) - offset)  # (16b)
        du = (u14 - u_before) * inv_scale  # (14b)
        cost += lambda_du * ca.sumsqr(du)  # (14a), squared
        u_before = u14
        ref_row = p_ref[(i + 1) * NREF:(i + 2) * NREF]
        for lam, idx, col in zip(weights, tracked, range(NREF), strict=True):
            cost += lam * (xs[i + 1][idx] - ref_row[col]) ** 2  # (12)-(13), squared

    z_parts: list[ca.SX] = []
    for i in range(h):
        z_parts += [xs[i], ws[i]]
    z_parts.append(xs[h])
    stage = NX + NW
    x_index = np.array([[i * stage + j for j in range(NX)] for i in range(h + 1)])
    w_index = np.array([[i * stage + NX + j for j in range(NW)] for i in range(h)])
    g_index = np.arange((h + 1) * NX).reshape(h + 1, NX)
    return OcpDescription(
        config=config,
        params=params,
        z=ca.vertcat(*z_parts),
        p=ca.vertcat(p_x0, p_ref, p_uprev, p_weights, p_bias),
        cost=cost,
        g=ca.vertcat(*residuals),
        x_index=x_index,
        w_index=w_index,
        g_index=g_index,
        discrete_model=F,
        du_scale=scale,
    )


def _finite(value: object) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(float(value)))


def _check_positive(name: str, value: object) -> None:
    if not _finite(value) or float(value) <= 0.0:  # type: ignore[arg-type]
        raise ParamsError(name, value, "a finite number > 0")
