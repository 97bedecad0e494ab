"""The whole real-time step of the controller as one CasADi Function: one call into compiled code.

An ordinary control step of the real-time iteration — a plan to warm-start from, no reference
jump, no new bounds — is a fixed sequence of array operations around one QP: pack p (the
reference unwrapped), shift the last plan and its multipliers by a step with X_0 = x̂, clip its
W to the rotor box, solve the Gauss-Newton QP (:mod:`.qp`), unpack the new plan, clip it, take
the rotor speeds Ω = √W_0 and the virtual inputs ũ of (3), and measure how far the reference
moved against the last window. Done in NumPy that was some sixty small array operations per
step, each a few microseconds, more than the compiled QP itself; this function does them in the
generated C, on the backend's preallocated buffers.

Every operation is the one the controller does in NumPy (slices, min/max for clipping, a square
root, the sums of (3) in the same order), so a fused step gives the numbers of the step by parts
except in (3)'s matrix product M·Ω², whose summation order may differ in the last bit. The
controller decides afterwards whether the step was ordinary and otherwise runs the step by parts
(:meth:`~nmpc_offboard.control.solvers.rti.RtiBackend.solve`), which re-converges as before.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from nmpc_offboard.control.ocp import NREF, NU_PREV, NW, NWEIGHTS, OcpDescription
from nmpc_offboard.model import NX

FUSED_INPUTS = ("x_hat", "reference", "psi_offset", "u_prev", "weights", "bias", "plan_states",
                "plan_w", "lam_x", "lam_g", "lbz", "ubz", "w_lo", "w_hi", "last_reference",
                "damping")
FUSED_OUTPUTS = ("z_next", "lam_x_next", "lam_g_next", "cost", "max_residual", "states", "w", "omega",
                 "u_tilde", "omega_plan", "jump")


def fused_name(step_name: str) -> str:
    """The fused function's name (its library's symbol) for a QP step function's."""
    return f"{step_name}_fused"


def fused_step(description: OcpDescription, step: ca.Function) -> ca.Function:
    """``step`` (the QP step of :mod:`.qp`) wrapped with the step's array work (see module
    docstring). Inputs are flat, row-major like the controller's arrays: ``reference`` and
    ``last_reference`` (H+1)×4, ``plan_states`` (H+1)×12, ``plan_w``, ``w_lo``, ``w_hi`` H×4;
    ``psi_offset`` is the multiple of 2π added to the ψ column. Outputs ``states`` (H+1)×12 and
    ``w`` H×4 (clipped), ``omega_plan`` = √w, ``omega``/``u_tilde`` of the first step, ``jump``
    the largest change of the reference beyond the last window shifted by a step.
    """
    d = description
    h = d.horizon
    if h < 2:
        raise ValueError("the fused step needs H_p >= 2 (the shift keeps the last stage)")
    sym = ca.MX.sym
    x_hat, ref, psi_offset = sym("x_hat", NX), sym("reference", (h + 1) * NREF), sym("psi_offset")
    u_prev, weights, bias = sym("u_prev", NU_PREV), sym("weights", NWEIGHTS), sym("bias", 3)
    plan_states, plan_w = sym("plan_states", (h + 1) * NX), sym("plan_w", h * NW)
    lam_x, lam_g = sym("lam_x", d.n_z), sym("lam_g", d.n_g)
    lbz, ubz = sym("lbz", d.n_z), sym("ubz", d.n_z)
    w_lo, w_hi = sym("w_lo", h * NW), sym("w_hi", h * NW)
    last_ref, damping = sym("last_reference", (h + 1) * NREF), sym("damping")

    # p: the reference with its ψ column unwrapped (columns of the reshape are rows).
    ref_rows = ca.reshape(ref, NREF, h + 1)
    unwrapped = ca.vertcat(ref_rows[:NREF - 1, :], ref_rows[NREF - 1, :] + psi_offset)
    p = ca.vertcat(x_hat, ca.vec(unwrapped), u_prev, weights, bias)
    jump = ca.mmax(ca.fabs(unwrapped[:, :-1] - ca.reshape(last_ref, NREF, h + 1)[:, 1:]))

    # The warm start: the plan one step on, the last stage repeated, X_0 = x̂, W in the box.
    states = ca.reshape(plan_states, NX, h + 1)
    w = ca.reshape(plan_w, NW, h)
    lo, hi = ca.reshape(w_lo, NW, h), ca.reshape(w_hi, NW, h)
    x_cols = [x_hat] + [states[:, i + 1] for i in range(1, h)] + [states[:, h]]
    w_cols = [w[:, min(i + 1, h - 1)] for i in range(h)]
    w_cols = [ca.fmin(ca.fmax(w_cols[i], lo[:, i]), hi[:, i]) for i in range(h)]
    z0 = _interleave(x_cols, w_cols)
    stage = NX + NW
    tail = h * stage
    lam_x0 = ca.vertcat(lam_x[stage:tail], lam_x[tail:], lam_x[tail - NW:tail], lam_x[tail:])
    lam_g0 = ca.vertcat(lam_g[NX:], lam_g[-NX:])

    z_next, lam_x_next, lam_g_next, cost, residual = step(z0, p, lbz, ubz, lam_x0, lam_g0,
                                                          damping)
    x_next = ca.horzcat(*[z_next[int(d.x_index[i, 0]):int(d.x_index[i, -1]) + 1]
                          for i in range(h + 1)])
    w_next = ca.horzcat(*[z_next[int(d.w_index[i, 0]):int(d.w_index[i, -1]) + 1]
                          for i in range(h)])
    w_next = ca.fmin(ca.fmax(w_next, lo), hi)
    omega_plan = ca.sqrt(w_next)
    omega = omega_plan[:, 0]
    mixer = np.asarray(d.params.mixer, dtype=float)
    c = d.params.omega_r_coefficients
    u14 = ca.mtimes(ca.DM(mixer), omega * omega)
    omega_r = c[0] * omega[0] + c[1] * omega[1] + c[2] * omega[2] + c[3] * omega[3]
    return ca.Function(
        fused_name(step.name()),
        [x_hat, ref, psi_offset, u_prev, weights, bias, plan_states, plan_w, lam_x, lam_g, lbz,
         ubz, w_lo, w_hi, last_ref, damping],
        [z_next, lam_x_next, lam_g_next, cost, residual, ca.vec(x_next), ca.vec(w_next),
         omega, ca.vertcat(u14, omega_r), ca.vec(omega_plan), jump],
        FUSED_INPUTS, FUSED_OUTPUTS)


def _interleave(x_cols, w_cols):
    parts = []
    for x, w in zip(x_cols[:-1], w_cols, strict=True):
        parts += [x, w]
    parts.append(x_cols[-1])
    return ca.vertcat(*parts)
