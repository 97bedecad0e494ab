"""The ``sitl`` run kind: a campaign row flown over MAVLink against ``sitl-stub``, through a
lossy link, with a drawn vehicle and a motor fault; tracking measured on the ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nmpc_offboard.campaign.driver import run_campaign
from nmpc_offboard.campaign.spec import spec_from_mapping
from nmpc_offboard.campaign.store import read_table

pytestmark = pytest.mark.sitl

SPEC = {
    "name": "sitl-e2e", "kind": "sitl", "seed": 3, "duration_s": 2.0, "missions": ["hover"],
    "scenarios": ["noisy"], "controllers": [{"name": "nmpc", "backend": "rti"}],
    "uncertainty": {"mass_kg": {"relative": 0.1}},
    "faults": [{"name": "rotor2", "events": [{"t_s": 1.0, "rotor": 2, "fraction": 0.8}]}],
    "sitl": {"link": {"loss": 0.05}, "timeout_s": 120.0},
}


def test_a_sitl_run_is_a_row_measured_on_the_ground_truth(tmp_path: Path):
    result = run_campaign(spec_from_mapping(SPEC), tmp_path, workers=0)
    row, = read_table(tmp_path).to_pylist()
    assert row["status"] == "ok", row["error"]
    assert row["kind"] == "sitl" and row["completed"] and row["steps"] == 20
    details = json.loads(row["details_json"])
    assert details["exit_reason"] == "completed"
    assert details["link"]["up"]["lost"] + details["link"]["down"]["lost"] > 0  # the proxy was there
    # the stub starts on the ground at the origin: the climb to 1 m is most of the error
    assert 0.1 < row["rmse_z_m"] < 0.5 and row["rmse_x_m"] < 0.05 and row["max_tilt_rad"] < 0.5
    assert row["mass_kg"] != 0.65 and row["fault_fraction_min"] == 0.8
    assert row["solve_ms_p50"] > 0 and result.summary["errors"] == 0
    assert result.summary["cells"][0]["solve_ms"]["over"] == "runs"  # the controller keeps the steps
