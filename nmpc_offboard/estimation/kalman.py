"""The EKF's algebra: x̂ and P, the prediction through the model, the update for state selections.

:class:`ModelEkf` does what filterpy's ``ExtendedKalmanFilter`` does (``predict``:
P ← A P Aᵀ + Q; ``update``: the Joseph form P ← (I − KH) P (I − KH)ᵀ + K R Kᵀ) — the tests
compare the two on random problems — but the update as one CasADi Function per state selection,
built once and evaluated through its buffer interface, and the prediction as the model's Function
plus two BLAS products, rather than through filterpy, because:

- the demo fuses ~16 measurements per 0.1 s control period and the loop must run ≥ 20× real
  time: filterpy's generic update (H and h(x) as callables, copies of the priors, SciPy's
  ``inv``, 12×12 products with H) costs ~17 µs alone and 20-70 µs in the loop, and a NumPy
  version of the same algebra, a dozen small-array calls of ~1.5 µs each, ~20 µs;
- every measurement here selects states (H is rows of the identity, R diagonal), so the update
  Function per selection is small: P Hᵀ is a column selection, H P Hᵀ a sub-block, and CasADi
  drops the products with H's zeros; one buffered call costs ~5 µs (3 states) to ~10 µs (6);
- importing ``filterpy.kalman`` imports ``scipy.stats`` (through ``filterpy.stats``): half a
  second of every start-up.

Numeric only: no sockets, no clock. Not thread-safe (the buffers are shared scratch space).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import casadi as ca
import numpy as np

from nmpc_offboard.model import NX


def _cholesky_inverse(S: ca.SX) -> ca.SX:
    """L⁻¹ of the Cholesky factor L (S = L Lᵀ) of a small symmetric positive definite S,
    written out (CasADi's symbolic ``inv`` expands minors); NaN when S is not positive definite."""
    m = S.shape[0]
    L = ca.SX.zeros(m, m)
    for j in range(m):
        d = S[j, j] - sum((L[j, k] * L[j, k] for k in range(j)), ca.SX(0))
        L[j, j] = ca.sqrt(d)
        for i in range(j + 1, m):
            L[i, j] = (S[i, j] - sum((L[i, k] * L[j, k] for k in range(j)), ca.SX(0))) / L[j, j]
    Linv = ca.SX.zeros(m, m)
    for j in range(m):
        Linv[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, m):
            Linv[i, j] = -sum((L[i, k] * Linv[k, j] for k in range(j, i)), ca.SX(0)) / L[i, i]
    return Linv


def selection_update_function(idx: tuple[int, ...]) -> ca.Function:
    """``(x, P, z, r) -> (x_new, P_new, nis)``: the Kalman update for z = x[idx] + v,
    v ~ N(0, diag(r)), in the Joseph form, with the normalised innovation squared yᵀ S⁻¹ y.

    With M = (I − KH) P = P − K (P Hᵀ)ᵀ: (I − KH) P (I − KH)ᵀ = M − (M Hᵀ) Kᵀ and M Hᵀ = M[:, idx].
    """
    m, sel = len(idx), list(idx)
    x, P = ca.SX.sym("x", NX), ca.SX.sym("P", NX, NX)
    z, r = ca.SX.sym("z", m), ca.SX.sym("r", m)
    PHt = P[:, sel]
    Linv = _cholesky_inverse(PHt[sel, :] + ca.diag(r))
    S_inv = Linv.T @ Linv
    y = z - x[sel]
    K = PHt @ S_inv
    M = P - K @ PHt.T
    P_new = M - (M[:, sel] - K @ ca.diag(r)) @ K.T
    w = Linv @ y
    # No "cse" option: it made the build 5× slower for 1 % fewer instructions.
    return ca.Function(f"ekf_update_{m}", [x, P, z, r], [x + K @ y, _symmetric(P_new), ca.dot(w, w)],
                       ["x", "P", "z", "r"], ["x_new", "P_new", "nis"])


def _symmetric(A: ca.SX) -> ca.SX:
    """A's lower triangle mirrored: exactly symmetric, and the upper triangle is never computed
    (an SX Function evaluates only what its outputs use) — half the Joseph form's work."""
    return ca.densify(ca.tril(A) + ca.tril(A, False).T)


class _Buffered:
    """A CasADi Function evaluated on preallocated NumPy arrays (dense, column-major)."""

    def __init__(self, fn: ca.Function) -> None:
        self.args = [np.zeros(fn.nnz_in(k)) for k in range(fn.n_in())]
        self.res = [np.zeros(fn.nnz_out(k)) for k in range(fn.n_out())]
        self._buffer, self.eval = fn.buffer()
        for k, a in enumerate(self.args):
            self._buffer.set_arg(k, memoryview(a))
        for k, r in enumerate(self.res):
            self._buffer.set_res(k, memoryview(r))

    def matrix_arg(self, k: int) -> np.ndarray:
        """Argument ``k`` (NX×NX) as a row-major view of its column-major buffer: assigning a
        matrix to it writes the buffer in CasADi's order."""
        return self.args[k].reshape(NX, NX).T

    def matrix_res(self, k: int) -> np.ndarray:
        """Result ``k`` (NX×NX) as a row-major view of its column-major buffer (valid until the
        next evaluation)."""
        return self.res[k].reshape(NX, NX).T


class ModelEkf:
    """x̂ (:attr:`x`, 12) and P (:attr:`P`, 12×12) with the prediction through the model and
    updates that select states."""

    def __init__(self, step_fn: ca.Function) -> None:
        self.x = np.zeros(NX)
        self.P = np.eye(NX)
        self._predict = _Buffered(step_fn)
        self._A = self._predict.matrix_res(1)  # views made once: they stay on the same buffers
        self._updates: dict[tuple[int, ...], tuple[_Buffered, np.ndarray, np.ndarray]] = {}

    def prepare(self, selections: Sequence[tuple[int, ...]]) -> None:
        """Build the update Functions of these selections now (a few ms each), not at their
        first measurement inside the control loop."""
        for idx in selections:
            self._update_for(idx)

    def _update_for(self, idx: tuple[int, ...]) -> tuple[_Buffered, np.ndarray, np.ndarray]:
        """The update Function of ``idx`` with the views of its P argument and P result."""
        entry = self._updates.get(idx)
        if entry is None:  # built on first use: only the selections this vehicle's telemetry has
            f = _Buffered(selection_update_function(idx))
            entry = self._updates[idx] = (f, f.matrix_arg(1), f.matrix_res(1))
        return entry

    def predict_over(self, dt_s: float, u_tilde: np.ndarray, Q: np.ndarray) -> None:
        """One prediction step of ``dt_s`` with ``u_tilde`` held: x ← F(x, ũ, dt), P ← A P Aᵀ + Q
        (two 12×12 BLAS products: cheaper than the same algebra in CasADi's virtual machine)."""
        f = self._predict
        args = f.args
        args[0][:] = self.x
        args[1][:] = u_tilde
        args[2][0] = dt_s
        f.eval()
        self.x = f.res[0].copy()
        A = self._A  # a view of the column-major result: used before the next evaluation
        self.P = A @ self.P @ A.T + Q  # symmetric up to round-off, as filterpy's; updates symmetrise

    def update_selected(self, idx: tuple[int, ...], z: np.ndarray, r_var: np.ndarray) -> float:
        """Fuse z = x[idx] + v, v ~ N(0, diag(r_var)) (``z`` already unwrapped against x̂ where
        angles wrap); returns the normalised innovation squared yᵀ S⁻¹ y.

        A non-finite result (P not positive definite, or overflow) changes nothing and returns
        ``inf``: the caller's innovation gate rejects it.
        """
        f, P_arg, P_res = self._updates.get(idx) or self._update_for(idx)
        args = f.args
        args[0][:] = self.x
        P_arg[...] = self.P  # column-major, CasADi's order
        args[2][:] = z
        args[3][:] = r_var
        f.eval()
        nis = float(f.res[2][0])
        if not math.isfinite(nis):
            return math.inf
        self.x = f.res[0].copy()
        self.P = P_res.copy()  # a C-ordered copy of the column-major result
        return nis


def covariance_problem(P: np.ndarray, bounded: Sequence[int], max_trace: float) -> str:
    """What is wrong with a covariance ("" if nothing): not finite, not symmetric, not positive
    semi-definite (beyond round-off), or the trace over the ``bounded`` states above ``max_trace``."""
    largest = float(np.abs(P).max())  # NaN or inf when any entry is: NumPy's max propagates them
    if not math.isfinite(largest):
        return "covariance not finite"
    scale = max(1.0, largest)
    # max |P − Pᵀ| = max (P − Pᵀ): the difference is exactly antisymmetric (a − b = −(b − a))
    if float((P - P.T).max()) > 1e-9 * scale:
        return "covariance not symmetric"
    try:  # λ_min(P) ≥ −ε ⇔ P + εI positive definite; a factorisation costs half an eigvalsh
        np.linalg.cholesky(P + (1e-9 * scale) * _eye(P.shape[0]))
    except np.linalg.LinAlgError:
        return "covariance not positive semi-definite"
    trace = float(np.sum(P.diagonal()[list(bounded)]))
    if trace > max_trace:
        return f"covariance trace {trace:.3g} > {max_trace}"
    return ""


@functools.lru_cache(maxsize=4)
def _eye(n: int) -> np.ndarray:
    """The n×n identity, made once (read-only: it is shared)."""
    eye = np.eye(n)
    eye.flags.writeable = False
    return eye


def chi2_quantile(probability: float, dof: int) -> float:
    """The χ² quantile (SciPy's ``chi2.ppf``) for an integer number of degrees of freedom: the
    innovation gate on the NIS. Closed-form survival function, inverted by bisection — so the
    estimator does not import ``scipy.stats`` (half a second of start-up) for six numbers."""
    if not (0.0 < probability < 1.0) or dof < 1:
        raise ValueError(f"chi2_quantile needs 0 < probability < 1 and dof >= 1, got {probability}, {dof}")
    tail = 1.0 - probability
    lo, hi = 0.0, max(1.0, 2.0 * dof)
    while _chi2_survival(hi, dof) > tail:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _chi2_survival(mid, dof) > tail:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-14 * hi:
            break
    return 0.5 * (lo + hi)


def _chi2_survival(x: float, dof: int) -> float:
    """P(χ²_dof > x): the regularised upper incomplete gamma Q(dof/2, x/2) as a finite series."""
    h = 0.5 * x
    if dof % 2 == 0:
        term = math.exp(-h)
        total, j = term, 1
    else:
        term = math.exp(-h) * math.sqrt(h) * 2.0 / math.sqrt(math.pi)
        total = math.erfc(math.sqrt(h)) + (term if dof > 1 else 0.0)
        j = 1.5
    for _ in range(max(0, (dof - 1) // 2 - 1) if dof % 2 else dof // 2 - 1):
        term *= h / j
        total += term
        j += 1
    return total
