"""The stage-wise form of Problem 1 that HPIPM and fatrop need, derived from the description.

Structure-exploiting solvers (HPIPM's Riccati recursion, fatrop) require every cost term to
involve one stage only. The slew term (14) couples W_{i-1} and W_i, so the state is augmented
with the previous input (DESIGN.md §8): stage i has the state v_i = [X_i, P_i] with P_i a copy
of W_{i-1} (P_{i+1} = W_i is one more dynamics row) and the input W_i. Decision vector:
``V = [X_0, P_0, S_0, X_1, P_1, S_1, ..., X_H, P_H]`` with S_i = W_i / w_scale: the rotor
variables are scaled to order one, because HPIPM's absolute stopping tolerances fail on raw
Ω² ~ 1e5.

The cost of the description is quadratic in z (squared errors and slews, weights as
parameters), ``c(z) = ½ zᵀ H z + bᵀ z + c0``; H couples only stage-local entries and the pairs
(W_{i-1}, W_i). Moving each coupling block from (W_{i-1}, W_i) to (P_i, W_i) gives a stage-wise
quadratic in V that equals c(z) wherever P_i = W_{i-1}, i.e. on every dynamically feasible
point: same problem, same solution, different sparsity.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from nmpc_offboard.control.ocp import NW, OcpDescription
from nmpc_offboard.model import NX


@dataclass(frozen=True)
class StagewiseLayout:
    """Index maps between the description's z and the augmented V, and the cost in V.

    Attributes
    ----------
    nv_x : augmented state size (16); nv_u : input size (4); n_v : length of V.
    v_x : (H+1, 12) positions of X_i in V; v_p : (H+1, 4) of P_i; v_s : (H, 4) of S_i.
    scale : (n_v,) V = z-value / scale per entry (1 for states, w_scale for rotor entries).
    w_scale : Ω_max² of the nominal parameters.
    """

    description: OcpDescription
    n_v: int
    v_x: np.ndarray
    v_p: np.ndarray
    v_s: np.ndarray
    scale: np.ndarray
    w_scale: float

    @property
    def horizon(self) -> int:
        return self.description.horizon

    @property
    def nv_x(self) -> int:
        return NX + NW

    @property
    def nv_u(self) -> int:
        return NW

    # ---- maps (work on NumPy arrays and on CasADi MX/SX columns alike) --------------------------
    def to_v(self, z):
        """V from z, with P_i = W_{i-1} and P_0 = W_0 (P_0 is pinned and carries no cost)."""
        d, parts = self.description, []
        for i in range(self.horizon + 1):
            parts.append(z[int(d.x_index[i, 0]):int(d.x_index[i, -1]) + 1])
            j = max(i - 1, 0)
            parts.append(z[int(d.w_index[j, 0]):int(d.w_index[j, -1]) + 1] / self.w_scale)
            if i < self.horizon:
                parts.append(z[int(d.w_index[i, 0]):int(d.w_index[i, -1]) + 1] / self.w_scale)
        if isinstance(z, np.ndarray):
            return np.concatenate(parts)
        return ca.vertcat(*parts)

    def to_z(self, v):
        """z from V (P dropped, rotor entries unscaled)."""
        parts = []
        for i in range(self.horizon + 1):
            parts.append(v[int(self.v_x[i, 0]):int(self.v_x[i, -1]) + 1])
            if i < self.horizon:
                parts.append(v[int(self.v_s[i, 0]):int(self.v_s[i, -1]) + 1] * self.w_scale)
        if isinstance(v, np.ndarray):
            return np.concatenate(parts)
        return ca.vertcat(*parts)

    # ---- cost ----------------------------------------------------------------------------------
    def cost_terms(self) -> ca.Function:
        """``(p) -> (H_V, H_z, b_z)``: the stage-wise Hessian in V and the z-space quadratic.

        H_V is in the scaled V; the QP gradient at a point z̄ is ``scale ∘ to_v-map(H_z z̄ + b)``
        (see :meth:`gradient_v`).
        """
        d = self.description
        hess_z, grad_z = ca.hessian(d.cost, d.z)
        if ca.depends_on(hess_z, d.z):
            raise ValueError("the Problem 1 cost is not quadratic in z; Gauss-Newton backends "
                             "need a quadratic cost")
        b_z = ca.substitute(grad_z, d.z, ca.DM.zeros(d.n_z))
        entries: dict[tuple[int, int], ca.SX] = {}

        def add(vr: int, vc: int, value: ca.SX) -> None:
            scaled = value * float(self.scale[vr] * self.scale[vc])
            entries[(vr, vc)] = entries[(vr, vc)] + scaled if (vr, vc) in entries else scaled

        sp = hess_z.sparsity()
        col_of, row_of = sp.get_col(), sp.row()
        stage, kind, local = self._z_roles()
        for k in range(sp.nnz()):
            r, c = int(row_of[k]), int(col_of[k])
            if stage[r] == stage[c]:
                add(self._v_position(r, stage, kind, local), self._v_position(c, stage, kind, local),
                    hess_z.nz[k])
                continue
            # Coupling C between W_{i-1} and W_i (a slew): the entry moves to (P_i, S_i), and so
            # that stage i's Hessian stays convex, −C moves from W_{i-1}'s diagonal block to
            # P_i's: for a slew ‖A(W_i − W_{i-1})‖², that is exactly the term's own
            # W_{i-1}ᵀAᵀA W_{i-1} part. The value on the feasible set (P_i = W_{i-1}) is unchanged.
            (pr, sc), (prev_stage, a, b) = self._moved_coupling(r, c, stage, kind, local)
            add(pr, sc, hess_z.nz[k])
            if r < c:  # once per coupling pair (the (c, r) entry is its mirror)
                continue
            add(int(self.v_p[prev_stage + 1, a]), int(self.v_p[prev_stage + 1, b]), -hess_z.nz[k])
            add(int(self.v_s[prev_stage, a]), int(self.v_s[prev_stage, b]), hess_z.nz[k])
        keys = sorted(entries)
        hess_v = ca.SX(ca.Sparsity.triplet(self.n_v, self.n_v, [k[0] for k in keys],
                                           [k[1] for k in keys]),
                       ca.vertcat(*[entries[k] for k in keys]))
        return ca.Function("cost_terms", [d.p], [hess_v, hess_z, b_z], ["p"],
                           ["hess_v", "hess_z", "b_z"])

    def gradient_v(self, hess_z, b_z, z_bar):
        """Cost gradient at z̄, as a V vector (P entries zero: they carry no linear term)."""
        g_z = ca.mtimes(hess_z, z_bar) + b_z
        d, parts = self.description, []
        zeros_p = ca.MX.zeros(NW) if isinstance(z_bar, ca.MX) else ca.SX.zeros(NW)
        for i in range(self.horizon + 1):
            parts.append(g_z[int(d.x_index[i, 0]):int(d.x_index[i, -1]) + 1])
            parts.append(zeros_p)
            if i < self.horizon:
                parts.append(g_z[int(d.w_index[i, 0]):int(d.w_index[i, -1]) + 1] * self.w_scale)
        return ca.vertcat(*parts)

    def _z_roles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = self.description
        stage = np.empty(d.n_z, dtype=int)
        kind = np.empty(d.n_z, dtype="<U1")
        local = np.empty(d.n_z, dtype=int)
        for i in range(self.horizon + 1):
            stage[d.x_index[i]], kind[d.x_index[i]], local[d.x_index[i]] = i, "x", np.arange(NX)
        for i in range(self.horizon):
            stage[d.w_index[i]], kind[d.w_index[i]], local[d.w_index[i]] = i, "w", np.arange(NW)
        return stage, kind, local

    def _v_position(self, zi: int, stage, kind, local) -> int:
        if kind[zi] == "x":
            return int(self.v_x[stage[zi], local[zi]])
        return int(self.v_s[stage[zi], local[zi]])

    def _moved_coupling(self, r: int, c: int, stage, kind, local):
        """(W_{i-1}, W_i) → (P_i, S_i) as a V position pair, plus (i-1, local index of the
        W_{i-1} entry, local index of the W_i entry); anything else across stages is not
        stage-wise."""
        if kind[r] == "w" and kind[c] == "w" and abs(int(stage[r]) - int(stage[c])) == 1:
            if stage[r] < stage[c]:
                return ((int(self.v_p[stage[c], local[r]]), int(self.v_s[stage[c], local[c]])),
                        (int(stage[r]), int(local[r]), int(local[c])))
            return ((int(self.v_s[stage[r], local[r]]), int(self.v_p[stage[r], local[c]])),
                    (int(stage[c]), int(local[c]), int(local[r])))
        raise ValueError(f"cost couples z[{r}] ({kind[r]}, stage {stage[r]}) and z[{c}] "
                         f"({kind[c]}, stage {stage[c]}): not stage-wise even with the "
                         "previous input in the state")


def build_layout(description: OcpDescription) -> StagewiseLayout:
    """The augmented layout of a description (scaling by the nominal Ω_max²)."""
    h = description.horizon
    w_scale = float(np.max(np.square(description.params.omega_max)))
    per_stage = NX + NW + NW
    v_x = np.array([[i * per_stage + j for j in range(NX)] for i in range(h + 1)])
    v_p = np.array([[i * per_stage + NX + j for j in range(NW)] for i in range(h + 1)])
    v_s = np.array([[i * per_stage + NX + NW + j for j in range(NW)] for i in range(h)])
    n_v = h * per_stage + NX + NW
    scale = np.ones(n_v)
    scale[v_p] = w_scale
    scale[v_s] = w_scale
    return StagewiseLayout(description, n_v, v_x, v_p, v_s, scale, w_scale)


def stage_dynamics(description: OcpDescription) -> ca.Function:
    """``(x[12], w[4], p) -> x_next``: the prediction step exactly as the description's g
    states it (g_{i+1} = X_{i+1} − Φ(X_i, W_i, p)), whatever Φ holds (model, held Ω_r, the
    offset-free bias...), so no backend re-derives the model.

    Φ is read from stage 0 (g_1 with X_1 = 0) after checking that g_1 is X_1 minus a function
    of (X_0, W_0, p), and that the last stage states the same Φ (time invariance).
    """
    d = description
    x, w = ca.SX.sym("x", NX), ca.SX.sym("w", NW)
    phi = {}
    for i in (0, d.horizon - 1):
        gi = d.g[[int(k) for k in d.g_index[i + 1]]]
        xi_next = d.z[[int(k) for k in d.x_index[i + 1]]]
        jac = ca.jacobian(gi, xi_next)
        if not (jac.is_constant() and np.allclose(np.asarray(ca.DM(jac)), np.eye(NX))):
            raise ValueError(f"dynamics row {i + 1} of the description is not X_{i + 1} − Φ(...)")
        others = ca.vertcat(*[d.z[int(k)] for k in range(d.n_z)
                              if k not in set(d.x_index[i].tolist() + d.w_index[i].tolist()
                                              + d.x_index[i + 1].tolist())])
        if ca.depends_on(gi, others):
            raise ValueError(f"dynamics row {i + 1} depends on more than stage {i}")
        expr = -ca.substitute(gi, xi_next, ca.DM.zeros(NX))
        expr = ca.substitute(expr, ca.vertcat(d.z[[int(k) for k in d.x_index[i]]],
                                              d.z[[int(k) for k in d.w_index[i]]]),
                             ca.vertcat(x, w))
        phi[i] = ca.Function(f"phi{i}", [x, w, d.p], [expr])
    rng = np.random.default_rng(0)
    point = (rng.normal(size=NX) * 0.3, rng.uniform(0.0, 1.0, NW) * 1e5,
             rng.normal(size=int(d.p.numel())))
    if not np.allclose(np.asarray(phi[0](*point)), np.asarray(phi[d.horizon - 1](*point)),
                       rtol=1e-9, atol=1e-9):
        raise ValueError("the description's dynamics differ between stages")
    return ca.Function("stage_dynamics", [x, w, d.p], [phi[0](x, w, d.p)], ["x", "w", "p"],
                       ["x_next"])
