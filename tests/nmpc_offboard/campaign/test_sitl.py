"""The sitl run kind's commands and its tracking on the ground truth (no processes here; the
flight itself is tests/e2e/test_campaign_sitl.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nmpc_offboard.campaign import sitl
from nmpc_offboard.campaign.expand import expand_runs
from nmpc_offboard.campaign.spec import spec_from_mapping
from nmpc_offboard.model import NX, PHI, Z, hover_state
from nmpc_offboard.params import load_params
from nmpc_offboard.sim.closed_loop import Scenario

SPEC = {"kind": "sitl", "duration_s": 2.0, "missions": ["hover"], "scenarios": ["resistant"],
        "controllers": [{"name": "nmpc", "max_tilt_rad": 0.4, "lambda_du": 0.5}],
        "uncertainty": {"mass_kg": {"relative": 0.2}, "friction_z_per_s": {"relative": 0.5}},
        "faults": [{"name": "f", "events": [{"t_s": 1.5, "rotor": 3, "fraction": 0.75}]}],
        "sitl": {"link": {"loss": 0.1, "latency_s": 0.01}}}


@pytest.fixture
def run():
    return expand_runs(spec_from_mapping(SPEC))[0]


def _value(cmd: list[str], option: str) -> str:
    return cmd[cmd.index(option) + 1]


def test_the_controller_flies_nominal_with_the_faults_declared(run, tmp_path: Path):
    cmd = sitl.controller_command(run, 40001, tmp_path)
    assert cmd[1:4] == ["-m", "nmpc_offboard", "fly"] and "--lockstep" in cmd and "--arm" in cmd
    assert _value(cmd, "--udp") == "127.0.0.1:40001" and _value(cmd, "--backend") == "rti-c"
    assert _value(cmd, "--max-tilt") == "0.4" and _value(cmd, "--slew-weight") == "0.5"
    assert _value(cmd, "--trajectory") == "hover" and _value(cmd, "--duration") == "2.0"
    assert _value(cmd, "--motor-fault") == "1.5:3:0.75" and "--params" not in cmd


def test_the_stub_is_the_drawn_vehicle_with_faults_in_vehicle_time(run, tmp_path: Path):
    cmd = sitl.stub_command(run, 40002, tmp_path)
    assert _value(cmd, "--seed") == str(run.seed % sitl.SEED_MODULUS)
    plant = load_params(_value(cmd, "--params"))  # what the stub reads
    assert plant == run.plant and plant.mass_kg != 0.65
    kx, ky, kz = (float(v) for v in _value(cmd, "--friction").split(","))
    assert (kx, ky) == Scenario.from_name("resistant").friction_per_s[:2] and kz == run.friction_per_s[2]
    t, rotor, fraction = _value(cmd, "--motor-fault").split(":")
    assert float(t) == pytest.approx(1.5 + 1.4) and (rotor, fraction) == ("3", "0.75")


def test_the_proxy_carries_the_link_faults(run):
    cmd = sitl.proxy_command(run, 40003, 40001)
    assert _value(cmd, "--listen") == "127.0.0.1:40003" and _value(cmd, "--target") == "127.0.0.1:40001"
    assert _value(cmd, "--loss") == "0.1" and _value(cmd, "--latency") == "0.01"


def test_tracking_is_measured_on_the_truth_inside_the_flight(run):
    t = np.arange(0.0, 5.0, 0.002)
    x = np.tile(hover_state([0.0, 0.0, 1.0], 0.0), (t.size, 1))
    x[t < 1.4, Z] = 0.0  # on the ground before the mission starts: not counted
    x[(t > 2.0) & (t < 2.1), PHI] = 2.0  # a flip inside the flight: counted
    summary = {"flight_start_vehicle_s": 1.4, "steps": 20, "exit_reason": "completed",
               "rotor_bound_violations": 1, "fallbacks": 2, "solve_ms": {"median": 1.5, "p99": 4.0}}
    m = sitl.truth_metrics(run, summary, t, x.reshape(-1, NX))
    assert m["rmse_pos_m"] == pytest.approx(0.0, abs=1e-12) and m["min_z_m"] == 1.0
    assert m["state_bound_violations"] == 49 and m["max_tilt_rad"] == 2.0
    assert m["completed"] and m["steps"] == 20 and (m["rotor_bound_violations"], m["fallbacks"]) == (1, 2)
    assert (m["solve_ms_p50"], m["solve_ms_p99"], m["step_ms"]) == (1.5, 4.0, [])
