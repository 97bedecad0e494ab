"""What every solver backend of Problem 1 is: built once from a description, then asked to solve
it for new run-time values every control step, returning a :class:`BackendSolution`.

Non-convergence is reported in the solution (``success``, ``status``), never raised: the
controller decides what to fall back to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class BackendSolution:
    """What a backend returns for one solve.

    Attributes
    ----------
    z, lam_x, lam_g : primal solution and multipliers of the simple bounds and of g.
    success : the solver reports a solution (to its tolerance).
    hit_limit : stopped at an iteration or time cap (the iterate may still be usable).
    status : the solver's own status text.
    iterations : solver iterations.
    cost : objective at z.
    max_residual : largest |g| at z (dynamics / initial-state violation).
    wall_ms : wall time of the solve as the solver measured it (ms).
    cpu_ms : CPU time of the solve (ms); unlike wall time it does not grow when other processes
        share the core, so it is the better figure on a busy machine.
    """

    z: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    success: bool
    hit_limit: bool
    status: str
    iterations: int
    cost: float
    max_residual: float
    wall_ms: float = 0.0
    cpu_ms: float = 0.0


class Backend(Protocol):
    """Solves one transcribed problem repeatedly."""

    def solve(self, p: np.ndarray, lbz: np.ndarray, ubz: np.ndarray, z0: np.ndarray,
              lam_x0: np.ndarray | None, lam_g0: np.ndarray | None) -> BackendSolution:
        ...
