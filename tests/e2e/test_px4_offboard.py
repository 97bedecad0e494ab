"""nmpc-offboard flying a real PX4 SIH, as a user runs it: no ``--output``, the vehicle file of
PX4's SIH quad-X, the mission placed where the vehicle stands after a take-off.

Marked ``px4`` (skipped with the reason when ``$NMPC_OFFBOARD_PX4_SITL`` is unset). Each flight
boots its own PX4 (a flown PX4 is left loitering in the air), runs ``python -m nmpc_offboard``
against it and scores the flight on SIH's true state in the mission frame
(:mod:`tests.support.px4_flight`). What is asserted: OFFBOARD entered and the whole mission
flown, the hand-back accepted, no estimator-unhealthy period, the flight log complete and
replayable, and the true tracking error and tilt within bounds.

The bounds are the error budget of this SITL, not of the controller alone: PX4's EKF2 on SIH's
simulated baro and GPS is off by 0.2-0.4 m in flight, its height by up to 0.7 m in some flights
(docs/px4.md), and a controller that flies on PX4's telemetry inherits that. So the true error
is bounded horizontally (where EKF2 is GPS-aided) and the height only loosely; against the
controller's own estimate the same flights are tracked to about a decimetre, asserted tightly.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from flight_logs.reader import open_log
from tests.support.px4_flight import fly_nmpc_offboard
from tests.support.px4_sitl import Px4Sitl, skip_reason

pytestmark = [pytest.mark.px4, pytest.mark.slow]

VEHICLE = "docs/vehicles/px4_sih_quadx.toml"
REPO = Path(__file__).resolve().parents[2]
MAX_TILT_RAD = 0.6
MAX_TRUE_HEIGHT_RMSE_M = 1.0  # EKF2's height error on SIH reaches 0.7 m: a chain error is metres


def fly(tmp_path: Path, trajectory: str, speed_factor: float | None = None, timeout_s: float = 90.0):
    reason = skip_reason()
    if reason is not None:
        pytest.skip(reason)
    log_dir = tmp_path / "log"
    args = ["--arm", "--params", VEHICLE, "--trajectory", trajectory, "--log", str(log_dir)]
    with Px4Sitl(speed_factor=speed_factor) as px4:
        outcome = fly_nmpc_offboard(px4, args, timeout_s=timeout_s, speed_factor=speed_factor or 1.0)
    summary = outcome.summary
    assert summary is not None and outcome.rc == 0, outcome.describe()
    assert summary["ok"] and summary["exit_reason"] == "completed", outcome.describe()
    return outcome, summary, log_dir


def check_flight(outcome, summary, log_dir: Path, max_true_rmse_m: float, max_estimate_rmse_m: float):
    """What every flight must show; the errors after take-off. ``max_true_rmse_m`` bounds the
    horizontal true error; the height gets MAX_TRUE_HEIGHT_RMSE_M."""
    assert summary["autopilot"] == "PX4" and summary["output"] == "attitude"
    assert summary["thrust_scale"]["source"].startswith("MPC_THR_HOVER")
    assert summary["start_frame"] is not None and summary["takeoff_s"] >= 0.0
    assert "requested AUTO.LOITER" in summary["message"]
    assert summary["estimator_alarms"] == 0 and summary["hover_steps"] == 0, outcome.describe()
    assert summary["rotor_bound_violations"] == 0
    errors = outcome.require_errors()
    after = errors.after_takeoff
    print(f"{summary['reference']}: truth after take-off {after}; on the estimate {summary['rmse_pos']:.3f}")
    assert after.max_gap_s < 0.5 and after.samples > 20
    assert after.max_tilt_rad < MAX_TILT_RAD, after
    assert math.hypot(after.rmse_x_m, after.rmse_y_m) < max_true_rmse_m, after
    assert after.rmse_z_m < MAX_TRUE_HEIGHT_RMSE_M, after  # EKF2's height, mostly
    assert summary["rmse_pos"] < max_estimate_rmse_m
    (log,) = sorted(log_dir.glob("controller-*.mcap"))
    flight_log = open_log(log)
    assert flight_log.verify() > 1000  # every chunk decodes: the log is complete
    said = [str(p.get("message", "")) for _, p in flight_log.payloads("/log")]
    assert "set mode OFFBOARD: ACCEPTED" in said and "arm: ACCEPTED" in said
    assert "hand back (AUTO.LOITER): ACCEPTED" in said, said[-5:]
    replay = subprocess.run([sys.executable, "-m", "flight_logs", "replay", str(log), "--json"], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert replay.returncode in (0, 1), replay.stderr  # 1: real time is not replayed bit for bit
    assert json.loads(replay.stdout)["log_complete"] is True
    return after


def test_px4_hovers_after_taking_off_where_it_stands(tmp_path):
    outcome, summary, log_dir = fly(tmp_path, "hover")
    check_flight(outcome, summary, log_dir, max_true_rmse_m=0.5, max_estimate_rmse_m=0.25)


def test_px4_flies_the_one_metre_step(tmp_path):
    outcome, summary, log_dir = fly(tmp_path, "step")
    check_flight(outcome, summary, log_dir, max_true_rmse_m=0.5, max_estimate_rmse_m=0.25)


def test_px4_flies_the_paper_mission(tmp_path):
    outcome, summary, log_dir = fly(tmp_path, "paper", timeout_s=120.0)
    assert summary["takeoff_s"] == 0.0  # the paper mission takes off by itself
    check_flight(outcome, summary, log_dir, max_true_rmse_m=0.5, max_estimate_rmse_m=0.3)


def test_px4_faster_than_real_time_flies_as_well(tmp_path):
    """PX4_SIM_SPEED_FACTOR=2: the control clock follows the vehicle's time."""
    outcome, summary, log_dir = fly(tmp_path, "hover", speed_factor=2.0)
    assert summary["vehicle_clock_rate"] == pytest.approx(2.0, rel=0.05)
    check_flight(outcome, summary, log_dir, max_true_rmse_m=0.5, max_estimate_rmse_m=0.25)
