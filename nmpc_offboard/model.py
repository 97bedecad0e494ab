"""The quadcopter model of the paper: dynamics (2)/(19), virtual inputs (3), discretisations.

One definition of the right-hand side serves every user: :func:`continuous_dynamics` evaluates
(19) — which is (2) plus per-axis friction and angular-acceleration disturbances — on NumPy
values (the simulator, the stub) or on CasADi symbols (the NMPC prediction and the EKF Jacobians,
with exact derivatives). The nominal model (2)/(10) is (19) with the uncertainty terms at zero.

State order (5a), z before x and y: ``x = [φ, φ̇, θ, θ̇, ψ, ψ̇, z, ż, x, ẋ, y, ẏ]`` in the paper's
ENU world / FLU body frame (DESIGN.md §2). Virtual inputs (9): ``ũ = [U1, U2, U3, U4, Ω_r]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal

import casadi as ca
import numpy as np

from nmpc_offboard.params import VehicleParams

NX = 12
NU_VIRTUAL = 5

# Indices into the state (5a).
PHI, DPHI, THETA, DTHETA, PSI, DPSI, Z, DZ, X, DX, Y, DY = range(NX)
STATE_NAMES = ("phi", "dphi", "theta", "dtheta", "psi", "dpsi", "z", "dz", "x", "dx", "y", "dy")
VIRTUAL_INPUT_NAMES = ("U1", "U2", "U3", "U4", "Omega_r")

Discretisation = Literal["euler", "rk4"]
DISCRETISATIONS: tuple[str, ...] = ("euler", "rk4")

ArrayLike = Any  # np.ndarray, sequence of floats, or casadi SX/MX/DM


def _is_symbolic(*values: object) -> bool:
    return any(isinstance(v, (ca.SX, ca.MX)) for v in values)


def virtual_inputs(omega_rad_s: ArrayLike, params: VehicleParams) -> ArrayLike:
    """The map (3): rotor speeds Ω1..Ω4 → ũ = [U1, U2, U3, U4, Ω_r].

    Rows U1..U4 are ``params.mixer @ Ω²`` (erratum 1: (3), not (17), fixes the signs);
    Ω_r = c · Ω is the net rotor speed of the gyroscopic terms, c = ±1 by spin direction
    (``params.omega_r_coefficients``): −Ω1 + Ω2 − Ω3 + Ω4 for the layout of (3). Summed left to
    right like that expression, so the paper's layout gives its values bit for bit.
    """
    c = params.omega_r_coefficients
    if _is_symbolic(omega_rad_s):
        w = omega_rad_s
        u14 = ca.mtimes(ca.DM(params.mixer), w**2)
        return ca.vertcat(u14, c[0] * w[0] + c[1] * w[1] + c[2] * w[2] + c[3] * w[3])
    w = np.asarray(omega_rad_s, dtype=float)
    u14 = params.mixer @ np.square(w)
    return np.concatenate([u14, [c[0] * w[0] + c[1] * w[1] + c[2] * w[2] + c[3] * w[3]]])


def omega_squared_from_forces(u14: ArrayLike, params: VehicleParams) -> np.ndarray:
    """Inverse of the rows U1..U4 of (3): Ω² = M⁻¹ [U1..U4] (erratum 3).

    The result is real rotor speeds exactly when Ω_min² ≤ Ω² ≤ Ω_max² element-wise; the
    allocation module decides what to do otherwise.
    """
    return np.linalg.solve(params.mixer, np.asarray(u14, dtype=float))


def continuous_dynamics(
    x: ArrayLike,
    u_tilde: ArrayLike,
    params: VehicleParams,
    friction_per_s: ArrayLike | None = None,
    disturbance_rad_s2: ArrayLike | None = None,
    wind_enu_m_s: ArrayLike | None = None,
) -> ArrayLike:
    """ẋ = f(x, ũ) of (19); with the optional terms at zero it is the nominal model (2).

    Parameters
    ----------
    x : state (5a), 12 values.
    u_tilde : virtual inputs (9), 5 values [U1 (N), U2 (N), U3 (N), U4 (N·m), Ω_r (rad/s)].
    friction_per_s : K_a = [K_a^x, K_a^y, K_a^z] in 1/s. Erratum 6: applied as friction,
        −K_a·(v − v_wind), not the +K_a·v printed in (19d-f).
    disturbance_rad_s2 : ω = [ω1, ω2, ω3], additive angular accelerations of (19a-c)
        (erratum 7: process noise).
    wind_enu_m_s : air velocity; the friction acts on the velocity relative to it.

    Returns a NumPy array for numeric inputs, a CasADi column for symbolic ones.
    """
    symbolic = _is_symbolic(x, u_tilde, friction_per_s, disturbance_rad_s2, wind_enu_m_s)
    p = params
    ka = (0.0, 0.0, 0.0) if friction_per_s is None else friction_per_s
    w = (0.0, 0.0, 0.0) if disturbance_rad_s2 is None else disturbance_rad_s2
    v_air = (0.0, 0.0, 0.0) if wind_enu_m_s is None else wind_enu_m_s
    if symbolic:
        sin, cos = ca.sin, ca.cos
    else:
        # Numeric: the same expressions on Python floats (IEEE doubles like NumPy scalars, but
        # without a NumPy scalar per operation: ~3× faster; the stub calls this 2000× per
        # simulated second). math.sin/cos give NumPy's values bit for bit here.
        sin, cos = math.sin, math.cos
        x, u_tilde, ka, w, v_air = (np.asarray(v, dtype=float).tolist()
                                    for v in (x, u_tilde, ka, w, v_air))

    phi, dphi, theta, dtheta, psi, dpsi = (x[i] for i in range(6))
    dz, dx, dy = x[DZ], x[DX], x[DY]
    U1, U2, U3, U4, omega_r = (u_tilde[i] for i in range(NU_VIRTUAL))

    sphi, cphi = sin(phi), cos(phi)
    sth, cth = sin(theta), cos(theta)
    spsi, cpsi = sin(psi), cos(psi)
    thrust_acc = U1 / p.mass_kg

    ddphi = dtheta * dpsi * p.a1 + dtheta * p.a2 * omega_r + p.b1 * U2 + w[0]  # (19a)
    ddtheta = dphi * dpsi * p.a3 - dphi * p.a4 * omega_r + p.b2 * U3 + w[1]  # (19b)
    ddpsi = dphi * dtheta * p.a5 + p.b3 * U4 + w[2]  # (19c)
    ddz = -ka[2] * (dz - v_air[2]) - p.gravity_m_s2 + cphi * cth * thrust_acc  # (19d)
    ddx = -ka[0] * (dx - v_air[0]) + (cphi * sth * cpsi + sphi * spsi) * thrust_acc  # (19e)
    ddy = -ka[1] * (dy - v_air[1]) + (cphi * sth * spsi - sphi * cpsi) * thrust_acc  # (19f)

    rows = (dphi, ddphi, dtheta, ddtheta, dpsi, ddpsi, dz, ddz, dx, ddx, dy, ddy)
    if symbolic:
        return ca.vertcat(*rows)
    return np.array(rows, dtype=float)


def rk4_step(f: Callable[[ArrayLike, ArrayLike], ArrayLike], x: ArrayLike, u: ArrayLike,
             dt_s: float) -> ArrayLike:
    """One classical Runge–Kutta step of ẋ = f(x, u) with u held over the step."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt_s * k1, u)
    k3 = f(x + 0.5 * dt_s * k2, u)
    k4 = f(x + dt_s * k3, u)
    return x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def euler_step(f: Callable[[ArrayLike, ArrayLike], ArrayLike], x: ArrayLike, u: ArrayLike,
               dt_s: float) -> ArrayLike:
    """One explicit Euler step, the paper's discretisation (6a)."""
    return x + dt_s * f(x, u)


def discrete_step(
    f: Callable[[ArrayLike, ArrayLike], ArrayLike],
    x: ArrayLike,
    u: ArrayLike,
    dt_s: float,
    method: Discretisation = "rk4",
    substeps: int = 1,
) -> ArrayLike:
    """F of (6a)/(10a): integrate ẋ = f(x, u) over ``dt_s`` with ``substeps`` equal steps."""
    if method not in DISCRETISATIONS:
        raise ValueError(f"unknown discretisation {method!r}; choose one of {DISCRETISATIONS}")
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    step = rk4_step if method == "rk4" else euler_step
    h = dt_s / substeps
    for _ in range(substeps):
        x = step(f, x, u, h)
    return x


def nominal_dynamics_function(params: VehicleParams) -> ca.Function:
    """CasADi function ``f(x[12], u[5]) -> xdot[12]`` of the nominal model (2)/(10)."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU_VIRTUAL)
    return ca.Function("f_nominal", [x, u], [continuous_dynamics(x, u, params)],
                       ["x", "u"], ["xdot"])


def uncertain_dynamics_function(params: VehicleParams) -> ca.Function:
    """CasADi function ``f(x, u, ka[3], w[3], wind[3]) -> xdot`` of the uncertain model (19)."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU_VIRTUAL)
    ka = ca.SX.sym("ka", 3)
    w = ca.SX.sym("w", 3)
    wind = ca.SX.sym("wind", 3)
    return ca.Function(
        "f_uncertain",
        [x, u, ka, w, wind],
        [continuous_dynamics(x, u, params, ka, w, wind)],
        ["x", "u", "ka", "w", "wind"],
        ["xdot"],
    )


def discrete_model_function(
    params: VehicleParams,
    dt_s: float,
    method: Discretisation = "rk4",
    substeps: int = 1,
) -> ca.Function:
    """CasADi function ``F(x, u) -> x_next`` of the nominal discrete model (10a)."""
    f = nominal_dynamics_function(params)
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU_VIRTUAL)
    x_next = discrete_step(lambda xx, uu: f(xx, uu), x, u, dt_s, method, substeps)
    return ca.Function("F", [x, u], [x_next], ["x", "u"], ["x_next"])


def hover_state(position_enu_m: Sequence[float] = (0.0, 0.0, 0.0), yaw_rad: float = 0.0
                ) -> np.ndarray:
    """The state (5a) of a vehicle at rest at a position and heading."""
    x = np.zeros(NX)
    x[X], x[Y], x[Z] = position_enu_m
    x[PSI] = yaw_rad
    return x


def hover_virtual_input(params: VehicleParams) -> np.ndarray:
    """ũ at hover: U1 = mg, no torques, Ω_r = 0 (four equal rotor speeds)."""
    return np.array([params.hover_thrust_n, 0.0, 0.0, 0.0, 0.0])
