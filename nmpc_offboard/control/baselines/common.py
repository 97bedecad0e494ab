"""What the baseline controllers share: input checks, the hover fallback, setting validation."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np

from nmpc_offboard import model
from nmpc_offboard.allocation import allocate
from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.control.nmpc import unwrap_reference
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.model import NX, PSI
from nmpc_offboard.params import VehicleParams

BOUND_TOL_REL = 1e-6  # accepted QP bound violation, relative to max Ω_max²


def check_positive(name: str, value: object, allow_zero: bool = False) -> None:
    """Raise :class:`ParamsError` naming ``name`` unless ``value`` is a finite number > 0
    (>= 0 with ``allow_zero``)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0.0 or (value == 0.0 and not allow_zero):
        raise ParamsError(name, value, "a finite number >= 0" if allow_zero else "a finite number > 0")


def check_fields_positive(config: object, allow_zero: tuple[str, ...] = ()) -> None:
    """Check every numeric field of a settings dataclass with :func:`check_positive`."""
    for f in fields(config):  # type: ignore[arg-type]
        value = getattr(config, f.name)
        if isinstance(value, float) or (isinstance(value, int) and not isinstance(value, bool)):
            check_positive(f.name, value, allow_zero=f.name in allow_zero)


def checked_inputs(x_hat: np.ndarray, reference: np.ndarray, rows: int
                   ) -> tuple[np.ndarray, np.ndarray] | str:
    """(x̂, reference window with ψ unwrapped next to ψ̂), or the reason they are unusable.

    A bad estimate or reference on the control path is a fallback, not an exception (as in the
    NMPC). The window keeps its first ``rows`` rows; heading is shifted by whole turns only
    (erratum 9, :func:`nmpc_offboard.control.nmpc.unwrap_reference`).
    """
    x = np.asarray(x_hat, dtype=float).reshape(-1)
    ref = np.asarray(reference, dtype=float)
    if x.shape != (NX,) or not np.all(np.isfinite(x)):
        return "non-finite or malformed state estimate"
    if ref.ndim != 2 or ref.shape[1] != 4 or ref.shape[0] < rows or not np.all(np.isfinite(ref)):
        return f"reference must be finite with at least {rows} rows of x, y, z, psi"
    return x, unwrap_reference(ref[:rows], float(x[PSI]))


def hover_command(params: VehicleParams, status: SolveStatus, reason: str, fallbacks: int
                   ) -> ControlResult:
    """The fallback of a baseline: four rotors at the hover allocation, with the reason in ``info``."""
    alloc = allocate(model.hover_virtual_input(params)[:4], params)
    omega = np.array(alloc.omega_rad_s)
    return ControlResult(omega_rad_s=omega, u_tilde=model.virtual_inputs(omega, params), status=status,
                         solve_ms=0.0, saturated=alloc.saturated,
                         info={"fallback_reason": reason, "fallbacks": fallbacks})
