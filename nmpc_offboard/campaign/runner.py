"""One run of a campaign, on whatever process flies it: a :class:`RunSpec` in, a table row out.

:func:`execute_run` is what the Dask workers call (and the serial loop, with ``--workers 0``).
It never raises for a failing flight: an exception inside the run becomes a row with status
``error`` and the exception's text, so one bad draw cannot stop a campaign of thousands. Only
KeyboardInterrupt and SystemExit go through (Ctrl-C of a serial campaign).

A process keeps the controllers it built (a few, keyed by their settings) and resets them
between runs: building an NMPC costs more than a short flight. Reset restores the state of a
new controller exactly — the tests check that a campaign gives the same table whichever
process flew which run.
"""

from __future__ import annotations

import json
import time
import traceback
from collections import OrderedDict
from typing import Any

import numpy as np

from nmpc_offboard.campaign.expand import RunSpec
from nmpc_offboard.campaign.metrics import (
    STATUS_ERROR,
    STATUS_OK,
    TIMING_COLUMNS,
    empty_metrics,
    is_success,
    timing_metrics,
    tracking_metrics,
)
from nmpc_offboard.campaign.spec import ControllerSpec
from nmpc_offboard.model import PHI, THETA, Z
from nmpc_offboard.params import VehicleParams

CONTROLLER_CACHE_SIZE = 4
ERROR_TEXT_CHARS = 2000

_controllers: OrderedDict[tuple, Any] = OrderedDict()


def execute_run(run: RunSpec) -> dict[str, Any]:
    """Fly ``run`` and return its row (see :func:`spec_columns` and :func:`metric_columns`)."""
    t0 = time.perf_counter()
    row = spec_columns(run)
    try:
        if run.kind == "simulate":
            metrics = simulate_run(run)
        else:
            from nmpc_offboard.campaign.sitl import sitl_run

            metrics = sitl_run(run)
        row.update(metrics)
        row["status"] = STATUS_OK
        row["success"] = is_success(run, metrics)
    except Exception as exc:  # a failed run is a row, the campaign goes on
        row.update(empty_metrics())
        row["status"] = STATUS_ERROR
        row["success"] = False
        row["error"] = _error_text(exc)
    row["wall_s"] = time.perf_counter() - t0
    return row


def simulate_run(run: RunSpec) -> dict[str, Any]:
    """An in-process closed loop (:func:`~nmpc_offboard.sim.closed_loop.run_closed_loop`)
    against the drawn plant; the controller flies the nominal vehicle."""
    from nmpc_offboard.sim.closed_loop import Scenario, run_closed_loop

    base = Scenario.from_name(run.scenario)
    scenario = Scenario(base.name, friction_per_s=run.friction_per_s, noise_variance=base.noise_variance,
                        impulses=base.impulses, wind_enu_m_s=base.wind_enu_m_s)
    controller = cached_controller(run.controller, run.ts_s)
    result = run_closed_loop(controller, run.mission.reference(), scenario, duration_s=run.duration_s,
                             seed=run.seed, params=run.plant, faults=run.faults, ts_s=run.ts_s,
                             nominal=VehicleParams())
    s = result.summary()
    fine = result.fine_x
    metrics = tracking_metrics(s["rmse"], s["rmse_pos"], result.tracking_errors()[:, :3],
                               fine[:, Z] if fine.size else np.zeros(0),
                               np.abs(fine[:, [PHI, THETA]]) if fine.size else np.zeros((0, 2)))
    steps = max(1, round((run.duration_s or run.mission.reference().duration_s) / run.ts_s))
    metrics.update({
        "steps": int(s["steps"]), "diverged": bool(s["diverged"]),
        "completed": int(s["steps"]) == steps and not s["diverged"],
        "rotor_bound_violations": int(s["rotor_bound_violations"]),
        "state_bound_violations": int(s["state_bound_violations"]),
        "fallbacks": int(s["fallbacks"]),
    })
    metrics.update(timing_metrics(result.solve_ms))
    return metrics


def cached_controller(spec: ControllerSpec, ts_s: float) -> Any:
    """The controller of ``spec`` at period ``ts_s`` (nominal vehicle), reset for a new flight."""
    key = (spec, ts_s)
    controller = _controllers.pop(key, None)
    if controller is None:
        controller = build_controller(spec, ts_s)
        while len(_controllers) >= CONTROLLER_CACHE_SIZE:
            _controllers.popitem(last=False)
    _controllers[key] = controller
    controller.reset()
    return controller


def build_controller(spec: ControllerSpec, ts_s: float) -> Any:
    """A new controller for an in-process run (``simulate``'s defaults where the spec is silent)."""
    params = VehicleParams()
    if spec.name == "nmpc":
        from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig

        options: dict[str, Any] = {"ts_s": ts_s, "horizon": spec.horizon, "max_tilt_rad": spec.max_tilt_rad}
        if spec.backend is not None:
            options["backend"] = spec.backend
        if spec.lambda_du is not None:
            options["lambda_du"] = spec.lambda_du
        return Nmpc(NmpcConfig(**options), params)
    from nmpc_offboard.control.baselines import make_baseline

    return make_baseline(spec.name, params, ts_s=ts_s, horizon=spec.horizon)


def spec_columns(run: RunSpec) -> dict[str, Any]:
    """The columns that say what the run is (its full spec is ``spec_json``)."""
    described = run.describe()
    p = run.plant
    return {
        "run_id": run.run_id, "index": run.index, "campaign": run.campaign, "cell": run.cell,
        "kind": run.kind, "mission": run.mission.name, "scenario": run.scenario,
        "controller": run.controller.label, "controller_name": run.controller.name,
        "backend": run.controller.backend, "fault_schedule": run.fault_schedule,
        "replicate": run.replicate, "seed": run.seed,
        "mass_kg": p.mass_kg, "ixx_kg_m2": p.ixx_kg_m2, "iyy_kg_m2": p.iyy_kg_m2, "izz_kg_m2": p.izz_kg_m2,
        "thrust_coeff_n_s2": p.thrust_coeff_n_s2, "drag_coeff_nm_s2": p.drag_coeff_nm_s2,
        "omega_max_rad_s": list(p.omega_max_rad_s), "friction_per_s": list(run.friction_per_s),
        "fault_fraction_min": min((f[2] for f in run.faults), default=1.0),
        "faults_json": json.dumps(described["faults"]),
        "draws_json": json.dumps(dict(run.draws), sort_keys=True),
        "spec_json": json.dumps(described, sort_keys=True, separators=(",", ":")),
        "error": "", "details_json": "{}",
    }


def _error_text(exc: BaseException) -> str:
    """``Type: message`` and where it was raised (the last frame), bounded."""
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" (at {tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}"[:ERROR_TEXT_CHARS]


__all__ = ["STATUS_ERROR", "STATUS_OK", "TIMING_COLUMNS", "execute_run", "simulate_run"]
