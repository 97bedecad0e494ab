"""summary.json figures: percentiles over the runs that flew, errors counted apart."""

from __future__ import annotations

import pytest

from nmpc_offboard.campaign.expand import expand_runs
from nmpc_offboard.campaign.spec import spec_from_mapping
from nmpc_offboard.campaign.summary import aggregate, summarise


def _row(rmse: float | None, status: str = "ok", success: bool = True, steps: tuple = (1.0, 3.0),
         fallbacks: int = 0) -> dict:
    return {"status": status, "rmse_pos_m": rmse, "success": success, "diverged": False,
            "rotor_bound_violations": 0, "state_bound_violations": 2 if rmse and rmse > 1 else 0,
            "fallbacks": fallbacks, "step_ms": list(steps), "solve_ms_p50": None, "solve_ms_p99": None}


def test_percentiles_are_over_the_runs_that_flew():
    rows = [_row(0.01 * (i + 1)) for i in range(9)] + [_row(None, status="error", success=False, steps=())]
    a = aggregate(rows, expected=12)
    assert (a["runs"], a["done"], a["errors"], a["successes"]) == (12, 10, 1, 9)
    assert a["success_rate"] == pytest.approx(0.9)
    assert a["rmse_pos_m"]["p50"] == pytest.approx(0.05) and a["rmse_pos_m"]["max"] == pytest.approx(0.09)
    assert a["solve_ms"] == {"p50": 2.0, "p99": 3.0, "over": "steps"}  # every step of the runs


def test_violations_and_fallbacks_count_steps_and_runs():
    a = aggregate([_row(2.0, success=False, fallbacks=3), _row(0.1), _row(0.2, fallbacks=1)], expected=3)
    assert a["state_bound_violations"] == {"steps": 2, "runs": 1}
    assert a["fallbacks"] == {"steps": 4, "runs": 2}


def test_an_empty_group_has_no_figures_not_nan():
    a = aggregate([], expected=4)
    assert a["success_rate"] is None and a["rmse_pos_m"]["p99"] is None and a["solve_ms"]["p50"] is None


def test_the_campaign_summary_covers_its_runs_only():
    runs = expand_runs(spec_from_mapping({"seeds": 2, "controllers": [{"name": "pid"}, {"name": "lmpc"}]}))
    rows = [{**_row(0.1), "run_id": r.run_id, "cell": r.cell, "controller": r.controller.label}
            for r in runs[:3]]
    stranger = {**_row(0.5), "run_id": "0" * 16, "cell": "x", "controller": "pid"}
    s = summarise("c", runs, [*rows, stranger])
    assert (s["runs"], s["done"], s["complete"], s["rows_not_in_spec"]) == (4, 3, False, 1)
    assert [c["done"] for c in s["cells"]] == [2, 1]
    assert s["controllers"]["pid"]["runs"] == 2 and s["controllers"]["lmpc"]["done"] == 1
