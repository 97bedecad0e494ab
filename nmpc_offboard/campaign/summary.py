"""``summary.json``: each cell of a campaign (and each controller over all cells) in numbers.

Success rate, position-RMSE percentiles, rotor- and state-bound violations, fallbacks and the
controller's step time. Percentiles of the RMSE are over the runs that flew (errors excluded:
they have no RMSE; their count is given). The step-time percentiles are over every control step
of the cell's runs, not an average of per-run figures (``sitl`` rows carry only the controller's
own percentiles: there the figures are over runs, and say so). JSON has no NaN: a figure that cannot be
computed (no run flew) is null.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from nmpc_offboard.campaign.expand import RunSpec
from nmpc_offboard.campaign.metrics import STATUS_OK

RMSE_PERCENTILES = (50, 90, 99)


def summarise(name: str, runs: Sequence[RunSpec], rows: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """The summary of campaign ``name`` from its expanded ``runs`` and the rows on disk."""
    wanted = {r.run_id for r in runs}
    all_rows = list(rows)
    mine = [row for row in all_rows if row["run_id"] in wanted]
    cells: dict[str, list[RunSpec]] = {}
    for r in runs:
        cells.setdefault(r.cell, []).append(r)
    by_cell: dict[str, list[dict[str, Any]]] = {}
    by_controller: dict[str, list[dict[str, Any]]] = {}
    for row in mine:
        by_cell.setdefault(row["cell"], []).append(row)
        by_controller.setdefault(row["controller"], []).append(row)
    cell_out = []
    for cell, members in cells.items():
        first = members[0]
        entry = {"cell": cell, "mission": first.mission.name, "scenario": first.scenario,
                 "controller": first.controller.label, "faults": first.fault_schedule}
        entry.update(aggregate(by_cell.get(cell, []), len(members)))
        cell_out.append(entry)
    controllers = {label: aggregate(rs, sum(1 for r in runs if r.controller.label == label))
                   for label, rs in by_controller.items()}
    return {
        "campaign": name, "kind": runs[0].kind if runs else None, "runs": len(runs),
        "done": len(mine), "complete": len(mine) == len(runs),
        "errors": sum(1 for row in mine if row["status"] != STATUS_OK),
        "rows_not_in_spec": len(all_rows) - len(mine),
        "cells": cell_out, "controllers": controllers,
    }


def aggregate(rows: list[dict[str, Any]], expected: int) -> dict[str, Any]:
    """The figures of one group of rows (``expected``: how many runs the group has in all)."""
    flown = [row for row in rows if row["status"] == STATUS_OK]
    rmse = np.array([row["rmse_pos_m"] for row in flown if row["rmse_pos_m"] is not None], dtype=float)
    steps = [ms for row in rows for ms in (row.get("step_ms") or [])]
    step_ms = np.asarray(steps, dtype=float)
    return {
        "runs": expected, "done": len(rows), "errors": len(rows) - len(flown),
        "successes": sum(1 for row in rows if row["success"]),
        "success_rate": _ratio(sum(1 for row in rows if row["success"]), len(rows)),
        "diverged": sum(1 for row in flown if row["diverged"]),
        "rmse_pos_m": {**{f"p{q}": _pct(rmse, q) for q in RMSE_PERCENTILES},
                       "max": _num(np.max(rmse)) if rmse.size else None},
        "rotor_bound_violations": _counted(flown, "rotor_bound_violations"),
        "state_bound_violations": _counted(flown, "state_bound_violations"),
        "fallbacks": _counted(flown, "fallbacks"),
        "solve_ms": _step_times(rows, step_ms),
    }


def _step_times(rows: list[dict[str, Any]], step_ms: np.ndarray) -> dict[str, Any]:
    """p50/p99 over every step; from the runs' own percentiles (median of the p50s, p99 of the
    p99s) when the rows carry no steps (``sitl``: the times stay in the controller)."""
    if step_ms.size:
        return {"p50": _pct(step_ms, 50), "p99": _pct(step_ms, 99), "over": "steps"}
    p50 = np.array([r["solve_ms_p50"] for r in rows if r.get("solve_ms_p50") is not None], dtype=float)
    p99 = np.array([r["solve_ms_p99"] for r in rows if r.get("solve_ms_p99") is not None], dtype=float)
    return {"p50": _pct(p50, 50), "p99": _pct(p99, 99), "over": "runs" if p50.size else None}


def _counted(rows: list[dict[str, Any]], key: str) -> dict[str, int]:
    """Total steps, and how many runs had any."""
    values = [int(row[key] or 0) for row in rows]
    return {"steps": sum(values), "runs": sum(1 for v in values if v > 0)}


def _pct(values: np.ndarray, q: float) -> float | None:
    return _num(np.percentile(values, q)) if values.size else None


def _ratio(a: int, b: int) -> float | None:
    return a / b if b else None


def _num(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None
