"""Real-time iteration (RTI): one Gauss-Newton QP per control step, for Problem 1.

The controller (:class:`~nmpc_offboard.control.nmpc.Nmpc`) hands every backend the shifted previous
plan as the initial guess, with the estimate embedded in X_0, and the shifted multipliers. An
RTI backend linearises the prediction at that guess and solves one QP (:mod:`.qp`): the plan
improves by one SQP iteration per control period while the problem moves on, which is enough
once the plan has been converged (Diehl's real-time iteration). From a cold guess one QP per
step tracks 70-190 % worse (DESIGN.md §8), so the backend iterates the QP until the step is
small (a full SQP, capped at ``max_sqp_iter``) when

- there is no previous plan (start-up, after a fallback, or ``warm_start=False``: the
  controller then passes no multipliers), or
- the reference jumped: the new window differs from the previous one shifted by a step by more
  than ``jump_threshold`` (m for x, y, z; rad for ψ), or
- the bounds or weights changed (a rotor fault, λ_ψ relaxed), or
- the real-time step itself says its linearisation was wrong: the plan it returns misses the
  nonlinear prediction by more than ``reconverge_residual`` (the largest dynamics gap, SI units).
  Riding a large tilt (the paper's ±π/2 allows 90°, where the vertical thrust cos φ cos θ·U1
  is as nonlinear as it gets) with a rotor at its limit, one Gauss-Newton QP per step stopped
  converging: the gap grew from 0.05 to 1-6 over ten steps and the vehicle was lost (a 75 %
  rotor on a climb; the condensed form lost the healthy climb too), where IPOPT and a full SQP
  fly it. The gap is computed by the step anyway, so the check is free.

The fused step is a CasADi Function, evaluated interpreted or — ``compiled=True`` — as
generated C built once and cached (:mod:`.codegen`), falling back to the interpreted function
when no compiler works. Both give the same numbers.

Each iterate is applied (that is the method), so a QP that solved reports ``success``; a full
SQP that stopped at its cap reports ``hit_limit`` with status ``"sqp_capped"``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from nmpc_offboard.control.ocp import NREF, NW, OcpDescription
from nmpc_offboard.control.solvers import codegen
from nmpc_offboard.control.solvers.base import BackendSolution
from nmpc_offboard.control.solvers.fused import fused_name, fused_step
from nmpc_offboard.control.solvers.layout import build_layout
from nmpc_offboard.control.solvers.qp import condensed_step, hpipm_step
from nmpc_offboard.model import NX

LOG = logging.getLogger("nmpc_offboard.control.solvers")


def _log_build(message: str) -> None:
    """Build messages are warnings: a first start that compiles for minutes must say so even
    when the application configured no logging (Python then prints warnings to stderr)."""
    LOG.warning("%s", message)

QP_FORMS: tuple[str, ...] = ("hpipm", "condensed", "auto")
# "auto": condensed (fastest) up to this horizon, HPIPM (linear in H_p) beyond. The condensed
# C grows with H_p² (4.5 MB of C, 1-3 min of gcc at H_p = 10 on a busy 2-core machine).
AUTO_CONDENSED_MAX_HORIZON = 12
_LIBS = {"hpipm": ("hpipm", "blasfeo"), "condensed": ("daqp",)}
# The step Function's name per QP form (.qp), known without building it: a cached library is
# loaded by this name, so a start-up with a warm cache never builds the symbolic step.
STEP_NAMES = {"hpipm": "rti_hpipm", "condensed": "rti_condensed"}


def bound_buffers(f: Any) -> tuple[Any, Any, list[np.ndarray], list[np.ndarray]]:
    """A CasADi Function's buffer, its trigger, and NumPy arrays bound as its inputs and outputs
    (written and read in place on every call)."""
    buf, trigger = f.buffer()
    args = [np.zeros(f.numel_in(i)) for i in range(f.n_in())]
    res = [np.zeros(f.numel_out(i)) for i in range(f.n_out())]
    for i, a in enumerate(args):
        buf.set_arg(i, memoryview(a))
    for i, r in enumerate(res):
        buf.set_res(i, memoryview(r))
    return buf, trigger, args, res


@dataclass(frozen=True)
class RtiOptions:
    """Settings of the real-time iteration.

    Attributes
    ----------
    qp : "hpipm" (multiple shooting, linear in H_p), "condensed" (daqp, short horizons) or
        "auto" (condensed up to H_p = AUTO_CONDENSED_MAX_HORIZON, HPIPM beyond).
    compiled : evaluate the fused step as generated C (cached); falls back when no compiler.
    max_sqp_iter : cap of the full SQP at start-up and after a reference jump.
    sqp_tol : the full SQP stops when the largest change of a state (SI units) or of a scaled
        rotor variable Ω²/Ω_max² is below this.
    jump_threshold : reference change (m, rad) beyond the shifted previous window that counts
        as a jump.
    reconverge_residual : a real-time step whose plan misses the nonlinear prediction by more
        than this (largest dynamics gap, SI units: m, m/s, rad, rad/s) continues as a full SQP.
    damping : Levenberg-Marquardt μ on the scaled rotor variables in a real-time step (see
        :mod:`.qp`); the full SQP adapts it, μ = clip(last change, damping, max_damping), so
        large steps are damped and the end game converges at the Gauss-Newton rate.
    max_damping : the largest μ of the full SQP.
    cflags : compiler flags of the generated C (part of the cache key).
    """

    qp: str = "hpipm"
    compiled: bool = False
    max_sqp_iter: int = 60
    sqp_tol: float = 1e-6
    jump_threshold: float = 0.25
    reconverge_residual: float = 1.0
    damping: float = 1e-3
    max_damping: float = 0.1
    cflags: tuple[str, ...] = codegen.DEFAULT_CFLAGS

    def __post_init__(self) -> None:
        if self.qp not in QP_FORMS:
            raise ValueError(f"qp must be one of {QP_FORMS}, got {self.qp!r}")
        if self.max_sqp_iter < 1:
            raise ValueError(f"max_sqp_iter must be >= 1, got {self.max_sqp_iter}")


def qp_form(description: OcpDescription, options: RtiOptions) -> str:
    """The QP form actually used ("auto" resolved by the horizon)."""
    if options.qp != "auto":
        return options.qp
    return "condensed" if description.horizon <= AUTO_CONDENSED_MAX_HORIZON else "hpipm"


def build_step_function(description: OcpDescription, options: RtiOptions) -> ca.Function:
    """The interpreted fused GN-QP step of :mod:`.qp` for this description."""
    if qp_form(description, options) == "hpipm":
        return hpipm_step(build_layout(description))
    return condensed_step(description)


def _cache_key_parts(description: OcpDescription, options: RtiOptions) -> list[str]:
    """What the generated step depends on: configuration, parameters, QP form, and the source
    of every module that builds it (so an edited model or transcription never loads a stale
    library)."""
    from nmpc_offboard import model, params
    from nmpc_offboard.control import ocp

    sources = [Path(m.__file__).resolve() for m in (model, ocp, params)]
    sources += sorted(Path(__file__).resolve().parent.glob("*.py"))
    # The backend name does not change the function (rti-c and rti-hpipm-c share a library).
    config = dataclasses.replace(description.config, backend="ipopt")
    return [repr(config), repr(description.params), qp_form(description, options),
            codegen.source_digest(sources)]


@dataclass(frozen=True)
class FusedStep:
    """What an ordinary real-time step (:meth:`RtiBackend.step_fused`) gives the controller:
    the new plan (states (H+1, 12), W (H, 4) clipped to the box, √W), its multipliers, the
    first step's rotor speeds and virtual inputs (3), the cost and largest dynamics gap."""

    states: np.ndarray
    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    omega: np.ndarray
    u_tilde: np.ndarray
    omega_plan: np.ndarray
    cost: float
    max_residual: float
    wall_ms: float


class RtiBackend:
    """A :class:`~nmpc_offboard.control.solvers.base.Backend` running the real-time iteration."""

    def __init__(self, description: OcpDescription, options: RtiOptions | None = None,
                 log: codegen.Log | None = None,
                 clock: Callable[[], float] | None = codegen.DEFAULT_CLOCK):
        self.description = description
        self._clock = clock
        self.options = RtiOptions() if options is None else options
        form = qp_form(description, self.options)
        built: dict[str, ca.Function] = {}

        def step() -> ca.Function:  # at most once: on a cache miss, or without a compiler
            if "step" not in built:
                built["step"] = build_step_function(description, self.options)
            return built["step"]

        def fused() -> ca.Function:
            if "fused" not in built:
                built["fused"] = fused_step(description, step())
            return built["fused"]

        # One library holds both: the fused step (fused.py) and, exported from it, the QP step
        # the full SQP iterates.
        fusable = description.horizon >= 2
        self.build_info: codegen.BuildInfo | None = None
        self._fused: ca.Function | None = None
        compiled = None
        if self.options.compiled:
            name = STEP_NAMES[form]
            compiled, self.build_info = codegen.compile_cached(
                fused if fusable else step, _LIBS[form], log=log or _log_build,
                cflags=self.options.cflags, key_parts=_cache_key_parts(description, self.options),
                name=fused_name(name) if fusable else name, export=(name,) if fusable else ())
            if compiled is not None and fusable:
                self._fused = compiled
                compiled = ca.external(name, str(self.build_info.library), {"record_time": True})
        self._step = compiled if compiled is not None else step()
        if fusable and self._fused is None:
            self._fused = fused()
        self._ref_slice = description.p_slices["reference"]
        self._weights_slice = description.p_slices["weights"]
        self._last_ref: np.ndarray | None = None
        self._last_problem: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._w_scale = float(np.max(np.square(description.params.omega_max)))
        self._change_scale = np.ones(description.n_z)
        self._change_scale[description.w_index] = self._w_scale
        self._zeros_x = np.zeros(description.n_z)
        self._zeros_g = np.zeros(description.n_g)
        self._bind_buffers()
        self._bind_fused_buffers()

    def _bind_buffers(self) -> None:
        """Zero-copy evaluation: a plain call converts six arrays to DM and back (~70 µs);
        CasADi's buffer API reads and writes these NumPy arrays in place (~1 µs)."""
        self._buf, self._trigger, self._args, self._res = bound_buffers(self._step)

    def _bind_fused_buffers(self) -> None:
        """The fused step's inputs and outputs, bound once like the QP step's."""
        if self._fused is None:
            return
        self._fbuf, self._ftrigger, self._fargs, self._fres = bound_buffers(self._fused)
        h = self.description.horizon
        self._fargs[-1][0] = self.options.damping
        self._last_ref_buf = np.zeros((h + 1, NREF))

    def step_fused(self, x_hat: np.ndarray, reference: np.ndarray, psi_offset: float,
                   u_prev: np.ndarray, weights: np.ndarray, bias: np.ndarray,
                   plan_states: np.ndarray, plan_w: np.ndarray, lam_x: np.ndarray,
                   lam_g: np.ndarray, lbz: np.ndarray, ubz: np.ndarray, w_lo: np.ndarray,
                   w_hi: np.ndarray) -> FusedStep | None:
        """An ordinary real-time step in one compiled call (:mod:`.fused`), or None.

        Ordinary: there is a window and bounds to compare with, the bounds are the same arrays
        (read-only) and the weights equal, the reference did not jump, the QP solved and its
        plan meets the nonlinear prediction within ``reconverge_residual``. Anything else is
        left to :meth:`solve` (nothing is remembered from the attempt), which then decides
        exactly as it would have; an ordinary step remembers its window and bounds as
        :meth:`solve` does.
        """
        last = self._last_problem
        if (self._fused is None or self._last_ref is None or last is None
                or last[0] is not lbz or last[1] is not ubz or lbz.flags.writeable
                or ubz.flags.writeable or not np.array_equal(last[2], weights)):
            return None
        a = self._fargs
        a[0][:] = x_hat
        a[1][:] = reference.ravel()
        a[2][0] = psi_offset
        a[3][:] = u_prev
        a[4][:] = weights
        a[5][:] = bias
        a[6][:] = plan_states.ravel()
        a[7][:] = plan_w.ravel()
        a[8][:] = lam_x
        a[9][:] = lam_g
        a[10][:] = lbz
        a[11][:] = ubz
        a[12][:] = w_lo.ravel()
        a[13][:] = w_hi.ravel()
        a[14][:] = self._last_ref.ravel()
        start = self._clock() if self._clock is not None else 0.0
        try:
            self._ftrigger()
        except RuntimeError:
            return None
        r = self._fres
        if (self._fbuf.ret() != 0 or not np.isfinite(r[0]).all() or not math.isfinite(r[3][0])
                or float(r[10][0]) > self.options.jump_threshold
                or float(r[4][0]) > self.options.reconverge_residual):
            return None
        ref = self._last_ref_buf
        ref[:] = reference
        ref[:, 3] += psi_offset
        self._last_ref = ref.copy()
        self._last_problem = (lbz, ubz, weights.copy())
        h = self.description.horizon
        return FusedStep(states=r[5].reshape(h + 1, NX).copy(), w=r[6].reshape(h, NW).copy(),
                         lam_x=r[1].copy(), lam_g=r[2].copy(), omega=r[7].copy(),
                         u_tilde=r[8].copy(), omega_plan=r[9].reshape(h, NW).copy(),
                         cost=float(r[3][0]), max_residual=float(r[4][0]),
                         wall_ms=self._ms(start))

    def _evaluate(self, *args: np.ndarray | float) -> bool:
        """One fused step on the bound buffers; False when the QP failed."""
        for dst, src in zip(self._args, args, strict=True):
            dst[...] = src
        try:
            self._trigger()
        except RuntimeError:
            return False
        return self._buf.ret() == 0 and bool(np.isfinite(self._res[0]).all())

    @property
    def compiled(self) -> bool:
        """True when the step runs as generated C."""
        return self.build_info is not None and self.build_info.library is not None

    def solve(self, p: np.ndarray, lbz: np.ndarray, ubz: np.ndarray, z0: np.ndarray,
              lam_x0: np.ndarray | None, lam_g0: np.ndarray | None) -> BackendSolution:
        ref = p[self._ref_slice].reshape(-1, NREF)
        # Both checks run every step (they remember this step's window and bounds): skipped on a
        # cold start, a flight would compare its second step with the previous flight's last.
        jumped, changed = self._jumped(ref), self._problem_changed(p, lbz, ubz)
        full = lam_x0 is None or jumped or changed
        self._last_ref = ref.copy()
        lam_x = self._zeros_x if lam_x0 is None else lam_x0
        lam_g = self._zeros_g if lam_g0 is None else lam_g0
        z = np.asarray(z0, dtype=float)
        change = np.inf
        iterations = 0
        start = self._clock() if self._clock is not None else 0.0
        while True:
            iterations += 1
            mu = (min(self.options.max_damping, max(self.options.damping, change)) if full
                  else self.options.damping)
            if not self._evaluate(z, p, lbz, ubz, lam_x, lam_g, mu):
                self._last_ref = None  # re-converge from the next guess
                return BackendSolution(z=z, lam_x=lam_x, lam_g=lam_g, success=False,
                                       hit_limit=False, status="qp_failed",
                                       iterations=iterations, cost=float("nan"),
                                       max_residual=float("inf"), wall_ms=self._ms(start))
            z_next, lam_x, lam_g = (r.copy() for r in self._res[:3])
            if not full and not float(self._res[4][0]) > self.options.reconverge_residual:
                z = z_next  # the real-time step: one QP, its change is not needed
                break
            change = float(np.max(np.abs(z_next - z) / self._change_scale))
            z = z_next
            if not full:
                full = True  # the linearisation was wrong: converge this step instead
                continue
            if change < self.options.sqp_tol or iterations >= self.options.max_sqp_iter:
                break
        capped = full and change >= self.options.sqp_tol
        status = "rti" if not full else ("sqp_capped" if capped else "sqp_converged")
        return BackendSolution(z=z, lam_x=lam_x, lam_g=lam_g, success=True, hit_limit=capped,
                               status=status, iterations=iterations, cost=float(self._res[3][0]),
                               max_residual=float(self._res[4][0]), wall_ms=self._ms(start))

    def _ms(self, start: float) -> float:
        return 0.0 if self._clock is None else 1e3 * (self._clock() - start)

    def _problem_changed(self, p: np.ndarray, lbz: np.ndarray, ubz: np.ndarray) -> bool:
        """New bounds (a rotor fault, tightened states) or weights (λ_ψ relaxed): the previous
        solution may be far from the new optimum or infeasible, and one QP from it can diverge
        (a rotor at 40 % flew 3.8 m away): re-converge, as after a reference jump."""
        weights = p[self._weights_slice]
        last = self._last_problem
        changed = last is not None and not (_same(last[0], lbz) and _same(last[1], ubz)
                                            and np.array_equal(last[2], weights))
        self._last_problem = (_kept(lbz), _kept(ubz), weights.copy())
        return changed

    def _jumped(self, ref: np.ndarray) -> bool:
        if self._last_ref is None or self._last_ref.shape != ref.shape:
            return True
        return bool(np.max(np.abs(ref[:-1] - self._last_ref[1:])) > self.options.jump_threshold)


def _kept(a: np.ndarray) -> np.ndarray:
    """A value to compare the next step's with: a read-only array as is (the controller's
    cached bounds, replaced rather than changed), anything else copied."""
    return a if isinstance(a, np.ndarray) and not a.flags.writeable else np.array(a, dtype=float)


def _same(kept: np.ndarray, a: np.ndarray) -> bool:
    return kept is a or np.array_equal(kept, a)
