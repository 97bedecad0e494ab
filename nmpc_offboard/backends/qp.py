"""Fused Gauss-Newton QP steps for Problem 1: linearise the prediction, solve the QP, map back.

Each builder returns one CasADi Function with the signature

    (z̄, p, lbz, ubz, lam_x0, lam_g0) -> (z_next, lam_x, lam_g, cost, max_residual)

in the description's own variables (z, p and the simple bounds of
:meth:`~nmpc_offboard.ocp.OcpDescription.bounds`), so the real-time iteration can call it
as is — interpreted, or as generated C in one call (DESIGN.md §8).

The cost of Problem 1 is quadratic, its constraints other than the dynamics are simple bounds,
so the Gauss-Newton QP is exact except for the model's curvature: its Hessian is the cost's
(constant in z, a function of the weights in p).

* :func:`hpipm_step` — multiple shooting on the stage-wise layout (:mod:`.layout`), HPIPM.
  Linear in the horizon; the stage Jacobians are one mapped function, so the generated C stays
  small for any H_p.
* :func:`condensed_step` — single shooting: X = X̄ + Γ·ΔS, a dense QP in the 4·H_p rotor
  variables for daqp (dual active set). Γ is built by the recursion Γ_{i+1} = A_i Γ_i + B_i as
  dense matrix products (compact generated code). Faster than HPIPM for short horizons, cost
  growing with H_p² to H_p³.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from nmpc_offboard.backends.layout import StagewiseLayout
from nmpc_offboard.model import NX
from nmpc_offboard.ocp import NW, OcpDescription

STEP_INPUTS = ("z_bar", "p", "lbz", "ubz", "lam_x0", "lam_g0")
STEP_OUTPUTS = ("z_next", "lam_x", "lam_g", "cost", "max_residual")
INF = 1e4  # "unbounded" inside the QPs: HPIPM stalls (50 iterations) when free bounds are 1e8
ERROR_ON_FAIL = True
DAMPING = 1e-2  # μ of the Levenberg-Marquardt term on S = W / Ω_max² (see _damping)


def _stage_function(description: OcpDescription) -> ca.Function:
    """(x[12], w[4], Ω_r) -> (F, ∂F/∂x, ∂F/∂w) of the nominal prediction (10a) with U = M·w."""
    x = ca.SX.sym("x", NX)
    w = ca.SX.sym("w", NW)
    omega_r = ca.SX.sym("omega_r")
    u_tilde = ca.vertcat(ca.mtimes(ca.DM(description.params.mixer), w), omega_r)  # (3)
    x_next = description.discrete_model(x, u_tilde)
    return ca.Function("stage", [x, w, omega_r],
                       [x_next, ca.jacobian(x_next, x), ca.jacobian(x_next, w)])


def _common_symbols(description: OcpDescription):
    z_bar = ca.MX.sym("z_bar", description.n_z)
    p = ca.MX.sym("p", int(description.p.numel()))
    lbz = ca.MX.sym("lbz", description.n_z)
    ubz = ca.MX.sym("ubz", description.n_z)
    lam_x0 = ca.MX.sym("lam_x0", description.n_z)
    lam_g0 = ca.MX.sym("lam_g0", description.n_g)
    return z_bar, p, lbz, ubz, lam_x0, lam_g0


def _trajectory(description: OcpDescription, z) -> tuple[ca.MX, ca.MX]:
    """(X[12, H+1], W[4, H]) of a decision vector (MX)."""
    h = description.horizon
    stage = NX + NW
    head = ca.reshape(z[: h * stage], stage, h)
    return ca.horzcat(head[:NX, :], z[h * stage:]), head[NX:, :]


def _objective_and_residual(description: OcpDescription, stage_fn: ca.Function, z, p):
    """Cost and max |dynamics gap| at z (what :class:`BackendSolution` reports)."""
    cost_fn = ca.Function("cost", [description.z, description.p], [description.cost])
    xs, ws = _trajectory(description, z)
    omega_r = p[description.p_slices["u_prev"].start + 4]
    x_next = stage_fn.map(description.horizon)(xs[:, :-1], ws, omega_r)[0]
    gap = ca.vertcat(xs[:, 0] - p[description.p_slices["x0"]], ca.vec(x_next - xs[:, 1:]))
    return cost_fn(z, p), ca.mmax(ca.fabs(gap))


def _clip_inf(v):
    return ca.fmin(ca.fmax(v, -INF), INF)


def _damping(layout: StagewiseLayout, damping: float) -> ca.DM:
    """Levenberg-Marquardt term μ·I on the scaled rotor variables.

    The slew weight is small, so the Gauss-Newton Hessian is nearly singular in the inputs near
    the end of the horizon, where the model's curvature (which Gauss-Newton drops) dominates;
    undamped full steps then oscillate between the rotor bounds. A proximal term μ‖ΔS‖² vanishes
    at a fixed point, so the converged plan is unchanged.
    """
    diag = np.zeros(layout.n_v)
    diag[layout.v_s.ravel()] = damping
    return ca.DM(ca.Sparsity.diag(layout.n_v), diag)


def hpipm_step(layout: StagewiseLayout, hpipm_options: dict | None = None,
               damping: float = DAMPING, debug: bool = False) -> ca.Function:
    """The fused multiple-shooting GN-QP step with HPIPM (see module docstring)."""
    d = layout.description
    h, nvx, nvu, ws = d.horizon, layout.nv_x, layout.nv_u, layout.w_scale
    stage_fn = _stage_function(d)
    z_bar, p, lbz, ubz, lam_x0, lam_g0 = _common_symbols(d)
    hess_v, hess_z, b_z = layout.cost_terms()(p)
    omega_r = p[d.p_slices["u_prev"].start + 4]
    x0 = p[d.p_slices["x0"]]

    xs, wbar = _trajectory(d, z_bar)
    x_next, jac_x, jac_w = stage_fn.map(h)(xs[:, :-1], wbar, omega_r)
    rows = []
    for i in range(h):
        a_i = jac_x[:, i * NX:(i + 1) * NX]
        b_i = jac_w[:, i * NW:(i + 1) * NW] * ws
        # Augmented stage: [X; P]_{i+1} = [F(X_i, W_i); S_i].
        a_aug = ca.blockcat([[a_i, ca.MX(NX, NW)], [ca.MX(NW, NX), ca.MX(NW, NW)]])
        b_aug = ca.vertcat(b_i, ca.MX.eye(NW))
        left = ca.MX(nvx, i * (nvx + nvu))
        right = ca.MX(nvx, layout.n_v - (i + 1) * (nvx + nvu) - nvx)
        rows.append(ca.horzcat(left, a_aug, b_aug, -ca.MX.eye(nvx), right))
    a = ca.vertcat(*rows)
    gap = ca.vec(ca.vertcat(x_next - xs[:, 1:], ca.MX(NW, h)))  # P rows are linear: no gap

    v_bar = layout.to_v(z_bar)
    lbv, ubv = _clip_inf(layout.to_v(lbz)), _clip_inf(layout.to_v(ubz))
    # Pinned: X_0 = x̂ (16e) and P_0 (no cost, no role); P_i (i ≥ 1) is free (its dynamics row
    # copies S_{i-1}, which is bounded).
    pin = ca.vertcat(x0, v_bar[int(layout.v_p[0, 0]):int(layout.v_p[0, -1]) + 1])
    lbv = ca.vertcat(pin, lbv[nvx:])
    ubv = ca.vertcat(pin, ubv[nvx:])
    free_p = np.zeros(layout.n_v, dtype=bool)
    free_p[layout.v_p[1:].ravel()] = True
    free = ca.DM(free_p.astype(float))
    lbv = lbv * (1 - free) - INF * free
    ubv = ubv * (1 - free) + INF * free

    hess_v = hess_v + ca.DM(_damping(layout, damping))
    data = {"h": hess_v, "g": layout.gradient_v(hess_z, b_z, z_bar), "a": a, "lba": -gap,
            "uba": -gap, "lbx": lbv - v_bar, "ubx": ubv - v_bar}
    if debug:
        return ca.Function("hpipm_data", [z_bar, p, lbz, ubz], list(data.values()))
    opts = {"hpipm": {"mode": "speed", "iter_max": 50, "mu0": 1.0, **(hpipm_options or {})},
            "N": h, "nx": [nvx] * (h + 1), "nu": [nvu] * h + [0], "ng": [0] * (h + 1),
            "inf": INF, "error_on_fail": ERROR_ON_FAIL, "print_problem": False, "print_time": False}
    qp = ca.conic("gn_qp_hpipm", "hpipm", {"h": hess_v.sparsity(), "a": a.sparsity()}, opts)
    # Shifted duals (from the controller) mapped into V; HPIPM reads them with warm_start >= 2.
    scale2 = ca.DM(np.where(free_p, 0.0, layout.scale**2))
    lam_a0 = ca.vertcat(*[ca.vertcat(-lam_g0[int(d.g_index[i + 1, 0]):int(d.g_index[i + 1, -1]) + 1],
                                     ca.MX.zeros(NW)) for i in range(h)])
    sol = qp(h=hess_v, g=layout.gradient_v(hess_z, b_z, z_bar), a=a, lba=-gap, uba=-gap,
             lbx=lbv - v_bar, ubx=ubv - v_bar, lam_x0=layout.to_v(lam_x0) * scale2, lam_a0=lam_a0)
    z_next = layout.to_z(v_bar + sol["x"])
    lam_x = layout.to_z(sol["lam_x"] / ca.DM(layout.scale**2))
    lam_g = _lam_g_from_hpipm(layout, sol["lam_a"], sol["lam_x"])
    cost, residual = _objective_and_residual(d, stage_fn, z_next, p)
    return ca.Function("rti_hpipm", [z_bar, p, lbz, ubz, lam_x0, lam_g0],
                       [z_next, lam_x, lam_g, cost, residual], STEP_INPUTS, STEP_OUTPUTS,
                       {"record_time": True})


def _lam_g_from_hpipm(layout: StagewiseLayout, lam_a, lam_v):
    """Multipliers of the description's g from HPIPM's: the initial-state row from the pinned
    X_0 bound, the dynamics rows from the gap rows (opposite sign convention)."""
    d, nvx = layout.description, layout.nv_x
    parts = [lam_v[:NX]]
    for i in range(d.horizon):
        parts.append(-lam_a[i * nvx:i * nvx + NX])
    return ca.vertcat(*parts)


def condensed_step(description: OcpDescription, daqp_options: dict | None = None,
                   damping: float = DAMPING) -> ca.Function:
    """The fused single-shooting (condensed) GN-QP step with daqp (see module docstring)."""
    d = description
    h = d.horizon
    ws = float(np.max(np.square(d.params.omega_max)))
    stage_fn = _stage_function(d)
    z_bar, p, lbz, ubz, lam_x0, lam_g0 = _common_symbols(d)
    hess_z = ca.Function("hess_z", [d.p], [ca.hessian(d.cost, d.z)[0]])(p)
    grad_fn = ca.Function("grad_z", [d.z, d.p], [ca.gradient(d.cost, d.z)])
    omega_r = p[d.p_slices["u_prev"].start + 4]
    x0 = p[d.p_slices["x0"]]
    _, wbar = _trajectory(d, z_bar)

    # Roll the model out from x̂ with the planned inputs; Γ_i = ∂X_i/∂S by the recursion.
    x, xs, a_list, b_list = x0, [x0], [], []
    for i in range(h):
        x, a_i, b_i = stage_fn(x, wbar[:, i], omega_r)
        xs.append(x)
        a_list.append(a_i)
        b_list.append(b_i * ws)
    gammas = [ca.MX(NX, NW * h)]
    for i in range(h):
        g_next = ca.mtimes(a_list[i], gammas[-1])
        g_next = ca.horzcat(g_next[:, : i * NW], g_next[:, i * NW:(i + 1) * NW] + b_list[i],
                            g_next[:, (i + 1) * NW:])
        gammas.append(g_next)
    # T = ∂z/∂S, interleaved like z: [Γ_0; ws·E_0; Γ_1; ws·E_1; ...; Γ_H].
    t_rows = []
    for i in range(h + 1):
        t_rows.append(gammas[i])
        if i < h:
            e_i = np.zeros((NW, NW * h))
            e_i[:, i * NW:(i + 1) * NW] = ws * np.eye(NW)
            t_rows.append(ca.MX(ca.DM(e_i)))
    t = ca.vertcat(*t_rows)
    z_roll = ca.vertcat(*[ca.vertcat(xs[i], wbar[:, i]) for i in range(h)], xs[h])
    hess_s = ca.mtimes([t.T, hess_z, t]) + damping * ca.MX.eye(NW * h)
    grad_s = ca.mtimes(t.T, grad_fn(z_roll, p))
    gamma = ca.vertcat(*gammas[1:])
    x_roll = ca.vertcat(*xs[1:])
    x_lo = ca.vertcat(*[lbz[int(d.x_index[i, 0]):int(d.x_index[i, -1]) + 1] for i in range(1, h + 1)])
    x_hi = ca.vertcat(*[ubz[int(d.x_index[i, 0]):int(d.x_index[i, -1]) + 1] for i in range(1, h + 1)])
    w_lo = ca.vertcat(*[lbz[int(d.w_index[i, 0]):int(d.w_index[i, -1]) + 1] for i in range(h)]) / ws
    w_hi = ca.vertcat(*[ubz[int(d.w_index[i, 0]):int(d.w_index[i, -1]) + 1] for i in range(h)]) / ws
    s_bar = ca.vec(wbar) / ws
    qp = ca.conic("gn_qp_daqp", "daqp", {"h": hess_s.sparsity(), "a": gamma.sparsity()},
                  {"error_on_fail": True, "daqp": dict(daqp_options or {})})
    sol = qp(h=hess_s, g=grad_s, a=gamma, lba=_clip_inf(x_lo) - x_roll, uba=_clip_inf(x_hi) - x_roll,
             lbx=w_lo - s_bar, ubx=w_hi - s_bar)
    ds = sol["x"]
    x_new = x_roll + ca.mtimes(gamma, ds)
    w_new = ca.reshape((s_bar + ds) * ws, NW, h)
    z_next = ca.vertcat(*[ca.vertcat(x0 if i == 0 else x_new[(i - 1) * NX:i * NX], w_new[:, i])
                          for i in range(h)], x_new[(h - 1) * NX:])
    lam_x = ca.MX.zeros(d.n_z)
    lam_g = ca.MX.zeros(d.n_g)
    cost, residual = _objective_and_residual(d, stage_fn, z_next, p)
    return ca.Function("rti_condensed", [z_bar, p, lbz, ubz, lam_x0, lam_g0],
                       [z_next, lam_x, lam_g, cost, residual], STEP_INPUTS, STEP_OUTPUTS,
                       {"record_time": True})
