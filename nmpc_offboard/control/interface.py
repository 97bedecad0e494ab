"""What every controller returns, and the interface the closed loops drive.

The NMPC (Problem 1) and the baselines (linear MPC, cascaded PID) all implement
:class:`Controller`, so ``simulate``, the offboard loop, the benchmark and the comparison script
treat them alike. Routine non-convergence is a :class:`SolveStatus`, never an exception
(STYLE.md, "Results"); the caller decides what is fatal.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from nmpc_offboard.params import VehicleParams


class SolveStatus(enum.Enum):
    """Outcome of one controller step."""

    OK = "ok"  # converged (or, for real-time iterations, the iteration succeeded)
    MAX_ITER = "max_iter"  # stopped at the iteration cap; the iterate is usable
    INFEASIBLE = "infeasible"  # the problem has no solution as posed
    FAILED = "failed"  # numerical failure or non-finite result
    FALLBACK_SHIFTED = "fallback_shifted"  # solve failed; the previous plan's next input is used
    FALLBACK_HOVER = "fallback_hover"  # solve failed and no plan was left; hover command
    # infeasible with the state bounds (e.g. the estimate beyond a tilt limit): solved again
    # with the rotor limits alone
    FALLBACK_RELAXED = "fallback_relaxed"

    @property
    def is_fallback(self) -> bool:
        return self in (SolveStatus.FALLBACK_SHIFTED, SolveStatus.FALLBACK_HOVER,
                        SolveStatus.FALLBACK_RELAXED)


@dataclass(frozen=True)
class ControlResult:
    """One step of a controller: the command to apply and how it was obtained.

    Attributes
    ----------
    omega_rad_s : rotor speeds Ω1..Ω4 to apply (always within the rotor bounds).
    u_tilde : virtual inputs ũ = [U1, U2, U3, U4, Ω_r] that ``omega_rad_s`` produces by (3).
    status : how the step ended.
    solve_ms : wall time of the step (solver and allocation), milliseconds.
    iterations : solver iterations (0 for non-iterative controllers).
    predicted_states : (H_p + 1, 12) predicted trajectory, or None.
    saturated : the lower level had to saturate a demand outside the feasible set.
    info : free-form extra statistics (cost, residuals, ...), JSON-serialisable.
    omega_plan_rad_s : (H_p, 4) planned rotor speeds Ω1..Ω4 of steps k..k+H_p−1 (row 0 is
        ``omega_rad_s``), or None when the controller keeps no plan. After an overrun the
        offboard loop flies the row of the current period; the flight log records it with the
        prediction.
    state_bounds : (lo, hi), each (H_p, 12): the bounds on the predicted states X_1..X_H the
        step is posed with (interval-tightened ones when set; ±inf where free), or None for
        controllers without state bounds. The arrays are replaced, never changed in place,
        when the bounds change, so a recorder can tell a change by identity.
    """

    omega_rad_s: np.ndarray
    u_tilde: np.ndarray
    status: SolveStatus
    solve_ms: float
    iterations: int = 0
    predicted_states: np.ndarray | None = None
    saturated: bool = False
    info: dict = field(default_factory=dict)
    omega_plan_rad_s: np.ndarray | None = None
    state_bounds: tuple[np.ndarray, np.ndarray] | None = None


class Controller(Protocol):
    """A position controller of the quadcopter, stepped once per control period."""

    name: str

    def reset(self) -> None:
        """Forget warm starts and internal state (a new flight)."""

    def step(self, t_s: float, x_hat: np.ndarray, reference: np.ndarray,
             params: VehicleParams | None = None) -> ControlResult:
        """Compute the command at time ``t_s`` from the state estimate ``x_hat`` (5a).

        ``reference`` is an (H_p + 1, 4) array of [x, y, z, ψ] at t_s + i·Ts, i = 0..H_p
        (row 0 is the present). ``params`` carries the current rotor limits when they changed
        (a motor fault); ``None`` keeps the controller's own.
        """
        ...
