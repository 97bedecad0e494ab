"""A rotor degraded to 70 % mid-flight, detected from telemetry : in real time on
the virtual clock over a lossy link, and end to end in lockstep against the stub process.

The mission climbs hard enough (1.5 m in 1 s, a minimum-jerk blend) that the rotors are asked
for more than 70 % of Ω_max (≈ 320 rad/s against 280): a fault the controller never asks for
is invisible, and harmless. Without detection the vehicle is lost on that climb (measured:
``tracking_lost`` within 1.5 s); with it the bounds are re-contracted and the mission continues.
The same mission without a fault is the false-positive check (aggressive, lossy telemetry).
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flight_logs.reader import open_log
from nmpc_offboard.cli.fly import print_summary
from nmpc_offboard.cli.replay import replay_controller
from nmpc_offboard.faults import MotorFault
from nmpc_offboard.model import PHI, THETA, X, Y, Z
from nmpc_offboard.reference import Reference
from nmpc_offboard.replay.source import load_recorded_run
from nmpc_offboard.sim.truth import read_ground_truth
from sitl_stub.config import PhysicsConfig, StubConfig
from sitl_stub.link_faults import LinkFaults
from sitl_stub.vehicle import Vehicle
from tests.support.fake_vehicle import FakeClock
from tests.support.processes import REPO_ROOT, child_env, end_process, free_udp_port
from tests.support.virtual_link import VirtualFlight, VirtualLink, fly_virtual, make_loop

MISSION_S = 6.5
CLIMB_AT_S, CLIMB_M, CLIMB_S = 2.5, 1.5, 1.0
FAULT_AT_VEHICLE_S = 3.0  # after the take-off (lockstep flight starts at ~1.4 s), before the climb
LOSSY = LinkFaults(loss=0.05, latency_s=0.02, jitter_s=0.01)
PROCESS_TIMEOUT_S = 120.0


def _blend(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u)


def climb_position(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float).reshape(-1)
    out = np.zeros((t.size, 4))
    out[:, 2] = _blend(t / 1.5) + CLIMB_M * _blend((t - CLIMB_AT_S) / CLIMB_S)
    out[:, 0] = _blend((t - 4.5) / 1.0)  # then 1 m along x
    return out


def climb_mission() -> Reference:
    return Reference("climb", MISSION_S, climb_position)


def write_climb_csv(path: Path) -> Path:
    t = np.arange(0.0, MISSION_S + 0.5, 0.05)
    rows = climb_position(t)
    path.write_text("t,x,y,z,psi\n" + "".join(f"{a:.3f},{r[0]:.6f},{r[1]:.6f},{r[2]:.6f},{r[3]:.6f}\n"
                                              for a, r in zip(t, rows, strict=True)))
    return path


def faulted(rotor: int = 1, fraction: float = 0.7, seed: int = 0) -> StubConfig:
    return StubConfig(physics=PhysicsConfig(motor_faults=(MotorFault(FAULT_AT_VEHICLE_S, rotor, fraction),)),
                      seed=seed)


# ---- real time (virtual clock), lossy link ---------------------------------------------------------
def test_real_time_over_a_lossy_link_a_70_percent_rotor_is_detected_and_the_mission_flown():
    status: list[str] = []
    link = VirtualLink(Vehicle(faulted(rotor=2, seed=1)), FakeClock(), LOSSY, 1)
    loop, _ = make_loop(link, climb_mission(), MISSION_S)
    loop.on_status = status.append
    s = loop.run()
    f = VirtualFlight(loop, link, s, None)
    assert s["exit_reason"] == "completed", s["message"]
    [fault] = s["motor_faults"]
    assert (fault["source"], fault["rotor"], fault["fraction"]) == ("detected", 2, 0.7)
    start = s["flight_start_vehicle_s"]
    asked_s = start + CLIMB_AT_S  # the climb is where a rotor is first asked for > 70 %
    assert asked_s <= fault["vehicle_t_s"] <= asked_s + 0.6
    assert fault["delay_s"] <= 0.2  # evidence → detection, lossy reports and a learned latency
    err = [np.linalg.norm(smp.x[[X, Y, Z]] - climb_position(smp.t_s - start)[0, :3])
           for smp in f.samples_between(start + 1.0, start + MISSION_S)]
    assert max(err) < 0.5
    assert s["fault_detection"]["detections"] == 1
    # the live status line and the printed summary say it too
    assert any("ROTOR2=70%(detected)" in line for line in status)
    out = io.StringIO()
    print_summary(s, out)
    assert ("motor fault (detected): rotor 2 at 70% of Ω_max" in out.getvalue()
            and "given up at hover: nothing; climb authority 1.539 × weight" in out.getvalue())


def test_real_time_the_same_hard_climb_without_a_fault_detects_nothing_over_a_lossy_link_with_lag():
    # a 30 ms motor lag: the reports fall behind the commands by more than the margin (evidence),
    # on a lossy link with jitter, and still no rotor is declared degraded
    lagged = StubConfig(physics=PhysicsConfig(motor_time_constant_s=0.03), seed=0)
    f = fly_virtual(climb_mission(), CLIMB_AT_S + CLIMB_S + 0.7, faults=LOSSY, seed=0,  # to past the climb
                    stub_config=lagged)
    s = f.summary
    assert s["exit_reason"] == "completed", s["message"]
    assert s["motor_faults"] == [] and s["fault_detection"]["detections"] == 0
    assert s["fault_detection"]["reports"] > 150 and s["fault_detection"]["evidence_reports"] > 10


# ---- lockstep, stub and controller as processes -------------------------------------------------------
def _fly_lockstep(root: Path, stub_args: list[str], ctl_args: list[str]) -> tuple[dict, Path, Path]:
    root.mkdir()
    port = free_udp_port()
    csv = write_climb_csv(root / "climb.csv")
    ctl = subprocess.Popen(
        [sys.executable, "-m", "nmpc_offboard", "--udp", f"127.0.0.1:{port}", "--arm", "--json", "--quiet",
         "--lockstep", "--duration", str(MISSION_S), "--reference", str(csv), "--log", str(root / "ctl"),
         "--heartbeat-timeout", str(PROCESS_TIMEOUT_S), *ctl_args],
        cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stub = subprocess.Popen(
        [sys.executable, "-m", "sitl_stub", "--udp", f"127.0.0.1:{port}", "--lockstep", "--log",
         str(root / "stub"), *stub_args],
        cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out, err = ctl.communicate(timeout=PROCESS_TIMEOUT_S)
    finally:
        for proc in (ctl, stub):
            end_process(proc)
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    assert lines, f"no JSON summary; stderr: {err[-800:]}"
    return json.loads(lines[-1]), next((root / "ctl").glob("*.mcap")), next((root / "stub").glob("*.mcap"))


def test_lockstep_a_rotor_at_70_percent_is_detected_and_the_mission_continues_within_bounds(tmp_path):
    stub_fault = ["--motor-fault", f"{FAULT_AT_VEHICLE_S}:1:0.7"]
    s, ctl_log, stub_log = _fly_lockstep(tmp_path / "fault", stub_fault, [])
    assert s["exit_reason"] == "completed", s["message"]
    assert s["fault_detection"]["enabled"]
    [fault] = s["motor_faults"]
    assert (fault["source"], fault["rotor"], fault["fraction"], fault["ceiling_rad_s"]) == \
        ("detected", 1, 0.7, 280.0)
    # the first saturated command goes out at a tick; four reports later (60 ms) it is detected,
    # before the next tick: one period of the vehicle flying with a saturated rotor
    start = s["flight_start_vehicle_s"]
    assert start + CLIMB_AT_S <= fault["first_evidence_vehicle_t_s"] <= start + CLIMB_AT_S + 0.5
    assert fault["delay_s"] == pytest.approx(0.06, abs=1e-6)
    # what was given up: nothing at hover (280 rad/s > hover 226), climb authority 1.54 × weight
    assert fault["given_up"] == [] and fault["thrust_to_weight"] == pytest.approx(1.539, abs=1e-3)
    # the vehicle (ground truth) stays near the reference and upright after the fault
    t_gt, x_gt, w_gt = read_ground_truth(stub_log)
    after = (t_gt >= fault["vehicle_t_s"]) & (t_gt <= start + MISSION_S)
    ref = climb_position(t_gt[after] - start)
    err = np.linalg.norm(x_gt[after][:, [X, Y, Z]] - ref[:, :3], axis=1)
    assert err.max() < 0.3
    assert np.abs(x_gt[after][:, [PHI, THETA]]).max() < 0.6
    # once re-contracted, rotor 1 is never commanded above its new maximum
    with open_log(ctl_log) as log:
        sent = [(p["time_usec"] * 1e-6, np.asarray(p["controls"][:4]) * 400.0)
                for _, p in log.payloads("/mavlink/tx/HIL_ACTUATOR_CONTROLS")]
        events = [p["message"] for _, p in log.payloads("/log")]
    later = [w[0] for t, w in sent if t > fault["vehicle_t_s"] + 1e-6 and t <= start + MISSION_S]
    assert later and max(later) <= 280.0 + 1e-3
    assert any("motor fault detected: rotor 1 keeps 70.0% of Ω_max" in e and "given up at hover" in e
               for e in events)
    # the detection is a function of the recorded traffic: a replay reproduces every setpoint
    replay = replay_controller(load_recorded_run(ctl_log))
    assert replay.comparison.identical and replay.comparison.steps > 60


def test_the_no_fault_detection_flag_turns_it_off():
    from nmpc_offboard.cli import build_parser
    from nmpc_offboard.cli.assembly import offboard_config
    from nmpc_offboard.reference import paper_mission

    parser = build_parser()
    on = parser.parse_args(["fly", "--udp", "127.0.0.1:14550"])
    off = parser.parse_args(["fly", "--udp", "127.0.0.1:14550", "--no-fault-detection"])
    assert offboard_config(on, paper_mission()).detect_motor_faults is True
    assert offboard_config(off, paper_mission()).detect_motor_faults is False
