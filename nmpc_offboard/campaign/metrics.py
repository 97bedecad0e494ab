"""The result columns of a run: what the run kinds measure, and when a run is a success.

Shared by the in-process runs (:mod:`~nmpc_offboard.campaign.runner`), the MAVLink flights
(:mod:`~nmpc_offboard.campaign.sitl`) and the statistics (:mod:`~nmpc_offboard.campaign.summary`),
so every kind fills the same columns the same way. Pure numerics.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from nmpc_offboard.campaign.expand import RunSpec

STATUS_OK = "ok"
STATUS_ERROR = "error"
# Columns that measure wall time: they differ from one execution to the next by nature; every
# other column is a function of the run's spec alone.
TIMING_COLUMNS: tuple[str, ...] = ("solve_ms_p50", "solve_ms_p99", "step_ms", "wall_s")


def tracking_metrics(rmse: dict[str, float | None], rmse_pos: float | None, err_pos: np.ndarray,
                     z_m: np.ndarray, tilt_rad: np.ndarray) -> dict[str, Any]:
    """The tracking columns from per-axis RMSE, position errors (N, 3), heights and |φ|, |θ|."""
    finite = err_pos[np.all(np.isfinite(err_pos), axis=1)]
    return {
        "rmse_pos_m": rmse_pos, "rmse_x_m": rmse.get("x"), "rmse_y_m": rmse.get("y"),
        "rmse_z_m": rmse.get("z"), "rmse_psi_rad": rmse.get("psi"),
        "max_error_pos_m": _num(np.max(np.linalg.norm(finite, axis=1))) if finite.size else None,
        "min_z_m": _num(np.nanmin(z_m)) if z_m.size else None,
        "max_tilt_rad": _num(np.nanmax(tilt_rad)) if tilt_rad.size else None,
    }


def timing_metrics(step_ms: np.ndarray) -> dict[str, Any]:
    """The wall-time columns (:data:`TIMING_COLUMNS` but ``wall_s``) of the controller steps."""
    ms = np.asarray(step_ms, dtype=float)
    return {"solve_ms_p50": _num(np.median(ms)) if ms.size else None,
            "solve_ms_p99": _num(np.percentile(ms, 99)) if ms.size else None,
            "step_ms": ms.tolist()}


def is_success(run: RunSpec, metrics: dict[str, Any]) -> bool:
    """The run flew to the end within its success criteria (spec ``[success]``)."""
    rmse, tilt = metrics.get("rmse_pos_m"), metrics.get("max_tilt_rad")
    return (not metrics.get("diverged") and rmse is not None and rmse <= run.success.rmse_pos_max_m
            and tilt is not None and tilt <= run.success.max_tilt_rad
            and bool(metrics.get("completed")))


def empty_metrics() -> dict[str, Any]:
    """The result columns of a run that produced none."""
    return {"steps": 0, "diverged": False, "completed": False, "rmse_pos_m": None, "rmse_x_m": None,
            "rmse_y_m": None, "rmse_z_m": None, "rmse_psi_rad": None, "max_error_pos_m": None,
            "min_z_m": None, "max_tilt_rad": None, "rotor_bound_violations": 0, "state_bound_violations": 0,
            "fallbacks": 0, "solve_ms_p50": None, "solve_ms_p99": None, "step_ms": []}


def _num(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None
