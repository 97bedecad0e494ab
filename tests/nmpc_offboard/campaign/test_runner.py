"""One run: a row of what it is and how it flew; a run that raises is a failed row."""

from __future__ import annotations

import pytest

from nmpc_offboard.campaign import runner
from nmpc_offboard.campaign.expand import expand_runs
from nmpc_offboard.campaign.spec import spec_from_mapping
from nmpc_offboard.control.baselines import make_baseline
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import paper_mission
from nmpc_offboard.sim.closed_loop import run_closed_loop


def _run(**changes):
    data = {"duration_s": 2.0, "scenarios": ["noisy"], "controllers": [{"name": "pid"}],
            "uncertainty": {"mass_kg": {"relative": 0.2}},
            "faults": [{"name": "f", "events": [{"t_s": 1.0, "rotor": 2, "fraction": 0.7}]}], **changes}
    return expand_runs(spec_from_mapping(data))[0]


def test_a_row_is_the_closed_loop_of_the_drawn_plant():
    run = _run()
    row = runner.execute_run(run)
    assert row["status"] == "ok" and row["error"] == "" and row["success"] and row["completed"]
    ref = run_closed_loop(make_baseline("pid", VehicleParams()), paper_mission(), "noisy", duration_s=2.0,
                          seed=run.seed, params=run.plant, faults=run.faults, nominal=VehicleParams())
    summary = ref.summary()
    assert row["rmse_pos_m"] == summary["rmse_pos"] and row["steps"] == 20
    assert row["mass_kg"] == run.plant.mass_kg != VehicleParams().mass_kg
    assert row["fault_fraction_min"] == 0.7 and len(row["step_ms"]) == 20
    assert row["wall_s"] > 0.0


def test_a_run_that_raises_is_a_failed_row(monkeypatch: pytest.MonkeyPatch):
    def broken(run):
        raise FloatingPointError("the plant blew up")

    monkeypatch.setattr(runner, "simulate_run", broken)
    row = runner.execute_run(_run())
    assert row["status"] == "error" and not row["success"]
    assert row["error"].startswith("FloatingPointError: the plant blew up (at test_runner.py:")
    assert row["rmse_pos_m"] is None and row["steps"] == 0 and row["step_ms"] == []


def test_success_needs_the_rmse_and_tilt_within_the_criteria():
    loose, tight = _run(), _run(success={"rmse_pos_max_m": 1e-6})
    assert runner.execute_run(loose)["success"]
    assert not runner.execute_run(tight)["success"]


def test_a_reused_controller_flies_as_a_new_one():
    run = _run(controllers=[{"name": "nmpc", "backend": "rti"}])
    first = runner.execute_run(run)
    runner.execute_run(_run(controllers=[{"name": "nmpc", "backend": "rti"}], scenarios=["resistant"]))
    again = runner.execute_run(run)

    def facts(row: dict) -> dict:
        return {k: v for k, v in row.items() if k not in runner.TIMING_COLUMNS}

    assert facts(first) == facts(again)
