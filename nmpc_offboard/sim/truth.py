"""Tracking measured on the vehicle's ground truth: a stub's MCAP log + the loop's step record.

The offboard loop only knows its estimate; the SITL stub logs the true state on
``/sim/ground_truth``. Sampling that at the control instants (the vehicle's clock, shared by both
logs in lockstep) gives a :class:`~nmpc_offboard.sim.result.SimulationResult`, so the demo's
statistics and figures are exactly those of ``simulate`` (same ``summary()``, same plots).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from flight_logs.topics import SIM_GROUND_TRUTH as GROUND_TRUTH_TOPIC
from nmpc_offboard.errors import ConfigFileError
from nmpc_offboard.model import NX, virtual_inputs
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.sim.closed_loop import controller_state_bounds
from nmpc_offboard.sim.result import SimulationResult


def _as_array(rows: list, width: int) -> np.ndarray:
    out = np.array([[math.nan if v is None else float(v) for v in row] for row in rows], dtype=float)
    return out.reshape(-1, width)


def read_ground_truth(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, x (N, 12), omega (N, 4)) of a stub log, in log-time order."""
    from flight_logs.errors import FlightLogError
    from flight_logs.reader import open_log

    try:
        with open_log(path) as log:
            rows = log.payloads(GROUND_TRUTH_TOPIC)
    except FlightLogError as exc:
        raise ConfigFileError(str(path), f"cannot read the stub's log: {exc}") from None
    if not rows:
        raise ConfigFileError(str(path), f"no {GROUND_TRUTH_TOPIC} messages")
    t = np.array([ns * 1e-9 for ns, _ in rows])
    x = _as_array([p["x"] for _, p in rows], NX)
    omega = _as_array([p["omega_rad_s"] for _, p in rows], 4)
    return t, x, omega


def result_from_ground_truth(stub_log: str | Path, record: Any, scenario: str, controller_name: str,
                             seed: int, ts_s: float, controller: Any = None,
                             impulses: tuple[tuple[int, float], ...] = (),
                             params: VehicleParams | None = None) -> SimulationResult:
    """The flight of ``record`` (an :class:`~nmpc_offboard.offboard.flightrecord.FlightRecord`) on the
    truth."""
    p = params or VehicleParams()
    t_gt, x_gt, w_gt = read_ground_truth(stub_log)
    times = np.asarray(record.vehicle_times_s, dtype=float)
    if times.size == 0:
        raise ConfigFileError(str(stub_log), "the flight has no control steps to compare")
    # The truth at (or just before) each control instant: what the controller's step acted on.
    idx = np.clip(np.searchsorted(t_gt, times + 1e-6, side="right") - 1, 0, len(t_gt) - 1)
    start = float(record.flight_start_vehicle_s if record.flight_start_vehicle_s is not None else times[0])
    in_flight = (t_gt >= start) & (t_gt <= times[-1] + ts_s)
    omega = w_gt[idx]
    lo, hi = controller_state_bounds(controller)
    n = times.size
    return SimulationResult(
        scenario=scenario, controller=controller_name, ts_s=ts_s, seed=seed,
        t=np.asarray(record.times_s, dtype=float), x=x_gt[idx],
        reference=np.asarray(record.references, dtype=float).reshape(n, 4),
        omega=omega, omega_commanded=np.asarray(record.commanded, dtype=float).reshape(n, 4),
        omega_min=np.tile(p.omega_min, (n, 1)), omega_max=np.tile(p.omega_max, (n, 1)),
        u_tilde=np.array([virtual_inputs(np.nan_to_num(w), p) for w in omega]),
        solve_ms=np.asarray(record.solve_ms, dtype=float), status=list(record.statuses),
        fine_t=t_gt[in_flight] - start, fine_x=x_gt[in_flight], state_lo=lo, state_hi=hi,
        impulses=impulses,
    )
