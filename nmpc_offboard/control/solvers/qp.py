"""Fused Gauss-Newton QP steps for Problem 1: linearise the prediction, solve the QP, map back.

Each builder returns one CasADi Function with the signature

    (z̄, p, lbz, ubz, lam_x0, lam_g0, μ) -> (z_next, lam_x, lam_g, cost, max_residual)

in the description's own variables (z, p and the simple bounds of
:meth:`~nmpc_offboard.control.ocp.OcpDescription.bounds`), so the real-time iteration can call it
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

from nmpc_offboard.control.ocp import NW, OcpDescription
from nmpc_offboard.control.solvers.layout import StagewiseLayout, stage_dynamics
from nmpc_offboard.model import NX

STEP_INPUTS = ("z_bar", "p", "lbz", "ubz", "lam_x0", "lam_g0", "damping")
STEP_OUTPUTS = ("z_next", "lam_x", "lam_g", "cost", "max_residual")
INF = 1e4  # "unbounded" inside the QPs: HPIPM stalls (50 iterations) when free bounds are 1e8
ERROR_ON_FAIL = True


def _stage_function(description: OcpDescription) -> ca.Function:
    """(x[12], w[4], p) -> (Φ, ∂Φ/∂x, ∂Φ/∂w) of the description's prediction step (10a)."""
    phi = stage_dynamics(description)
    x, w, p = ca.SX.sym("x", NX), ca.SX.sym("w", NW), ca.SX.sym("p", int(description.p.numel()))
    x_next = phi(x, w, p)
    return ca.Function("stage", [x, w, p],
                       [x_next, ca.jacobian(x_next, x), ca.jacobian(x_next, w)])


def _common_symbols(description: OcpDescription):
    z_bar = ca.MX.sym("z_bar", description.n_z)
    p = ca.MX.sym("p", int(description.p.numel()))
    lbz = ca.MX.sym("lbz", description.n_z)
    ubz = ca.MX.sym("ubz", description.n_z)
    lam_x0 = ca.MX.sym("lam_x0", description.n_z)
    lam_g0 = ca.MX.sym("lam_g0", description.n_g)
    damping = ca.MX.sym("damping")
    return z_bar, p, lbz, ubz, lam_x0, lam_g0, damping


def _trajectory(description: OcpDescription, z) -> tuple[ca.MX, ca.MX]:
    """(X[12, H+1], W[4, H]) of a decision vector (MX)."""
    h = description.horizon
    stage = NX + NW
    head = ca.reshape(z[: h * stage], stage, h)
    return ca.horzcat(head[:NX, :], z[h * stage:]), head[NX:, :]


def _objective_and_residual(description: OcpDescription, stage_fn: ca.Function, z, p):
    """Cost and max |dynamics gap| at z, what :class:`BackendSolution` reports; the gaps come
    from the mapped stage function, so the generated C stays linear and small in H_p."""
    d = description
    cost = ca.Function("cost", [d.z, d.p], [d.cost])(z, p)
    xs, ws = _trajectory(d, z)
    x_next = stage_fn.map(d.horizon)(xs[:, :-1], ws, p)[0]
    gap = ca.vertcat(xs[:, 0] - p[d.p_slices["x0"]], ca.vec(x_next - xs[:, 1:]))
    return cost, ca.mmax(ca.fabs(gap))


def _clip_inf(v):
    return ca.fmin(ca.fmax(v, -INF), INF)


def _damping_pattern(layout: StagewiseLayout) -> ca.DM:
    """Where the Levenberg-Marquardt term μ·I on the scaled rotor variables goes.

    The slew weight is small, so the Gauss-Newton Hessian is nearly singular in the inputs near
    the end of the horizon, where the model's curvature (which Gauss-Newton drops) dominates;
    undamped full steps then oscillate between the rotor bounds. A proximal term μ‖ΔS‖² vanishes
    at a fixed point, so the converged plan is unchanged.
    """
    diag = np.zeros(layout.n_v)
    diag[layout.v_s.ravel()] = 1.0
    return ca.DM(ca.Sparsity.diag(layout.n_v), diag)


def hpipm_step(layout: StagewiseLayout, hpipm_options: dict | None = None,
               debug: bool = False) -> ca.Function:
    """The fused multiple-shooting GN-QP step with HPIPM (see module docstring)."""
    d = layout.description
    h, nvx, nvu, ws = d.horizon, layout.nv_x, layout.nv_u, layout.w_scale
    stage_fn = _stage_function(d)
    z_bar, p, lbz, ubz, lam_x0, lam_g0, damping = _common_symbols(d)
    hess_v, hess_z, b_z = layout.cost_terms()(p)
    x0 = p[d.p_slices["x0"]]

    xs, wbar = _trajectory(d, z_bar)
    x_next, jac_x, jac_w = stage_fn.map(h)(xs[:, :-1], wbar, p)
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

    hess_v = hess_v + damping * _damping_pattern(layout)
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
    return ca.Function("rti_hpipm", [z_bar, p, lbz, ubz, lam_x0, lam_g0, damping],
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


def condensed_step(description: OcpDescription, daqp_options: dict | None = None
                   ) -> ca.Function:
    """The fused single-shooting (condensed) GN-QP step with daqp (see module docstring)."""
    d = description
    ws = float(np.max(np.square(d.params.omega_max)))
    condense = _condensing_function(d, ws)
    z_bar, p, lbz, ubz, lam_x0, lam_g0, damping = _common_symbols(d)
    t_k, hess_kk, grad_s, gamma, x_roll, s_bar, w_lo, w_hi, x_lo, x_hi = condense(z_bar, p, lbz,
                                                                                   ubz)
    # The dense product Tᵀ H T as a loop (casadi_mtimes) rather than unrolled: the generated C
    # stays a few hundred KiB instead of megabytes, for ~20 µs more per step.
    hess_s = ca.mtimes([t_k.T, hess_kk, t_k]) + damping * ca.MX.eye(t_k.size2())
    qp = ca.conic("gn_qp_daqp", "daqp", {"h": hess_s.sparsity(), "a": gamma.sparsity()},
                  {"error_on_fail": ERROR_ON_FAIL, "daqp": dict(daqp_options or {})})
    sol = qp(h=hess_s, g=grad_s, a=gamma, lba=x_lo - x_roll, uba=x_hi - x_roll,
             lbx=w_lo - s_bar, ubx=w_hi - s_bar)
    finish = _condensed_result_function(d, ws, gamma.sparsity())
    z_next, cost, residual = finish(p, x_roll, gamma, s_bar, sol["x"])
    return ca.Function("rti_condensed", [z_bar, p, lbz, ubz, lam_x0, lam_g0, damping],
                       [z_next, ca.MX.zeros(d.n_z), ca.MX.zeros(d.n_g), cost, residual],
                       STEP_INPUTS, STEP_OUTPUTS, {"record_time": True})


def _condensing_function(d: OcpDescription, ws: float) -> ca.Function:
    """SX: (z̄, p, lbz, ubz) -> the dense QP data in ΔS at the rollout of z̄'s inputs from x̂.

    The Hessian is Tᵀ H_z T restricted to the z entries the cost touches (tracked states and
    rotor variables), T = ∂z/∂S through the rollout; T and Γ come from CasADi's AD as
    straight-line code, the product is left to the caller.
    """
    h = d.horizon
    z, p = d.z, d.p
    lbz, ubz = ca.SX.sym("lbz", d.n_z), ca.SX.sym("ubz", d.n_z)
    s = ca.SX.sym("s", NW * h)
    phi = stage_dynamics(d)
    x = p[d.p_slices["x0"]]
    xs = [x]
    for i in range(h):
        x = phi(x, ws * s[i * NW:(i + 1) * NW], p)
        xs.append(x)
    z_roll = _interleave(xs, [ws * s[i * NW:(i + 1) * NW] for i in range(h)])
    hess_z, grad_z = ca.hessian(d.cost, z)
    touched = sorted(set(hess_z.sparsity().row()))
    t_k = ca.jacobian(z_roll[touched], s)
    hess_kk = hess_z[touched, touched]
    grad_s = ca.mtimes(ca.jacobian(z_roll, s).T, ca.substitute(grad_z, z, z_roll))
    states = ca.vertcat(*xs[1:])
    gamma = ca.jacobian(states, s)
    x_rows = np.concatenate([d.x_index[i] for i in range(1, h + 1)])
    w_rows = d.w_index.ravel()
    zbar = ca.SX.sym("z_bar", d.n_z)
    s_bar = zbar[w_rows] / ws
    subst = [s], [s_bar]
    t_k, grad_s, gamma, states = ca.substitute([t_k, grad_s, gamma, states], *subst)
    return ca.Function(
        "condense", [zbar, p, lbz, ubz],
        [t_k, hess_kk, grad_s, gamma, states, s_bar, lbz[w_rows] / ws, ubz[w_rows] / ws,
         ca.fmax(lbz[x_rows], -INF), ca.fmin(ubz[x_rows], INF)])


def _interleave(xs, ws_list):
    parts = []
    for i, w in enumerate(ws_list):
        parts += [xs[i], w]
    parts.append(xs[-1])
    return ca.vertcat(*parts)


def _condensed_result_function(d: OcpDescription, ws: float, gamma_sp: ca.Sparsity
                               ) -> ca.Function:
    """SX: (p, X̄, Γ, S̄, ΔS) -> (z_next with the linearised prediction, cost, max gap)."""
    h = d.horizon
    p = d.p
    x_roll = ca.SX.sym("x_roll", NX * h)
    gamma = ca.SX.sym("gamma", gamma_sp)
    s_bar, ds = ca.SX.sym("s_bar", NW * h), ca.SX.sym("ds", NW * h)
    x_new = x_roll + ca.mtimes(gamma, ds)
    w_new = ws * (s_bar + ds)
    xs = [p[d.p_slices["x0"]]] + [x_new[i * NX:(i + 1) * NX] for i in range(h)]
    wl = [w_new[i * NW:(i + 1) * NW] for i in range(h)]
    z_next = _interleave(xs, wl)
    cost = ca.substitute(d.cost, d.z, z_next)
    residual = ca.mmax(ca.fabs(ca.substitute(d.g, d.z, z_next)))
    return ca.Function("finish", [p, x_roll, gamma, s_bar, ds], [z_next, cost, residual])
