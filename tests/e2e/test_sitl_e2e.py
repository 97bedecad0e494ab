"""End to end: the SITL stub and the offboard controller as separate processes over UDP.

All flights start together (one module fixture) on free loopback ports, so the file costs about
as much as its slowest flight: lockstep missions of a few seconds per scenario and per output
mode, the two failsafes (the stub killed → the controller reports link loss; the controller
killed → the stub's offboard-loss failsafe lands), and one short real-time flight for the timing
path. Tracking is measured on the stub's ground truth, not on the controller's estimate.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from flight_logs.reader import open_log
from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.modes import px4_mode_name
from nmpc_offboard.mavlink.transport import UdpLink
from nmpc_offboard.model import PSI, X, Y, Z
from nmpc_offboard.sim.truth import read_ground_truth
from tests.support.processes import REPO_ROOT, child_env, free_udp_port, stub

pytestmark = pytest.mark.sitl

MISSION_S = 2.5
PROCESS_TIMEOUT_S = 150.0
FLIGHT_START_S = 1.4  # lockstep handshake: 1 s of streaming, OFFBOARD, arm (see cli/demo.py)


@dataclass
class Flight:
    name: str
    root: Path
    port: int
    ctl: subprocess.Popen
    stub: subprocess.Popen | None
    ctl_out: str = ""
    ctl_err: str = ""
    stub_out: str = ""
    notes: dict = field(default_factory=dict)
    watcher: LineWatcher | None = None
    stub_cmd: list[str] = field(default_factory=list)

    def start_stub(self) -> None:
        self.stub = subprocess.Popen(self.stub_cmd, cwd=REPO_ROOT, env=child_env(), text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT)

    @property
    def summary(self) -> dict:
        lines = [ln for ln in self.ctl_out.splitlines() if ln.startswith("{")]
        assert lines, f"{self.name}: no JSON summary; stderr: {self.ctl_err[-800:]}"
        return json.loads(lines[-1])

    def log(self, role: str) -> Path:
        files = sorted((self.root / role).glob("*.mcap"))
        assert files, f"{self.name}: no {role} log in {self.root / role}"
        return files[-1]

    def stub_stats(self) -> dict:
        line = [ln for ln in self.stub_out.splitlines() if "stopped at t" in ln]
        assert line, f"{self.name}: the stub did not stop cleanly: {self.stub_out[-500:]}"
        return json.loads(line[-1].split("; ", 1)[1])


class LineWatcher(threading.Thread):
    """Collects a child's stderr lines; ``flying`` is set when the loop reports that phase."""

    def __init__(self, stream) -> None:
        super().__init__(daemon=True)
        self.stream = stream
        self.lines: list[str] = []
        self.flying = threading.Event()

    def run(self) -> None:
        for line in self.stream:
            self.lines.append(line)
            if line.startswith("flying:"):
                self.flying.set()

    @property
    def text(self) -> str:
        return "".join(self.lines)


def _start(tmp: Path, name: str, stub_args: list[str], ctl_args: list[str], lockstep: bool = True,
           duration_s: float = MISSION_S, watch: bool = False, start_stub: bool = True) -> Flight:
    root = tmp / name
    root.mkdir()
    port = free_udp_port()
    step = ["--lockstep"] if lockstep else []
    env = child_env()
    quiet = [] if watch else ["--quiet"]
    ctl = subprocess.Popen(
        [sys.executable, "-m", "nmpc_offboard", "--udp", f"127.0.0.1:{port}", "--arm", "--json",
         *quiet, "--log", str(root / "controller"), "--duration", str(duration_s), *step, *ctl_args],
        cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stub_cmd = [sys.executable, "-m", "sitl_stub", "--udp", f"127.0.0.1:{port}", "--log",
                str(root / "stub"), *step, *stub_args]
    flight = Flight(name, root, port, ctl, None, stub_cmd=stub_cmd)
    if start_stub:
        flight.start_stub()
    if watch:
        flight.watcher = LineWatcher(ctl.stderr)
        flight.watcher.start()
    return flight


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 15.0) -> str:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out or ""


def _finish(f: Flight) -> None:
    try:
        f.ctl_out, f.ctl_err = f.ctl.communicate(timeout=PROCESS_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        f.ctl.kill()
        f.ctl_out, f.ctl_err = f.ctl.communicate()
        f.notes["controller_timed_out"] = True
    f.stub_out = _stop(f.stub)


def _wait_flying(f: Flight, after_s: float) -> None:
    """Until the controller reports the flying phase, then ``after_s`` more seconds."""
    assert f.watcher is not None
    f.notes["flew"] = f.watcher.flying.wait(PROCESS_TIMEOUT_S / 2)
    time.sleep(after_s)


def _collect(f: Flight) -> None:
    f.ctl_out = f.ctl.stdout.read() if f.ctl.stdout else ""
    f.ctl.wait(PROCESS_TIMEOUT_S)
    if f.watcher is not None:
        f.watcher.join(5.0)
        f.ctl_err = f.watcher.text


def _kill_stub_midflight(f: Flight) -> None:
    """SIGKILL the stub once the controller flies; the controller must report the loss."""
    _wait_flying(f, 0.5)
    f.stub.kill()
    f.stub_out = _stop(f.stub)
    _collect(f)


def _kill_controller_midflight(f: Flight) -> None:
    """SIGKILL the controller while it flies in real time; watch the stub's failsafe land.

    After the kill the test takes the controller's port and listens like a ground station until
    the vehicle reports it has landed (bounded), so a slow machine only slows it down.
    """
    _wait_flying(f, 0.8)  # mid take-off, before a starved stub could make the loop hand back
    f.ctl.kill()
    _collect(f)
    f.notes["after_kill"] = _watch_vehicle(f.port, LANDING_TIMEOUT_S)
    f.stub_out = _stop(f.stub)


LANDING_TIMEOUT_S = 40.0


def _watch_vehicle(port: int, timeout_s: float) -> dict:
    """Modes, arming and landed state the vehicle reports, until it has landed after AUTO.LAND."""
    codec = MavlinkCodec(255, 190)
    seen = {"modes": [], "armed": None, "landed": None}
    deadline = time.monotonic() + timeout_s
    with UdpLink.listen(("127.0.0.1", port)) as link:
        while time.monotonic() < deadline and not seen["landed"]:
            data = link.recv(0.2)
            for m in codec.decode(data) if data else []:
                if m.name == "HEARTBEAT" and m.sysid == 1:
                    seen["armed"] = bool(m.msg.base_mode & 128)
                    mode = px4_mode_name(m.msg.custom_mode)
                    if not seen["modes"] or seen["modes"][-1] != mode:
                        seen["modes"].append(mode)
                elif m.name == "EXTENDED_SYS_STATE" and "AUTO.LAND" in seen["modes"]:
                    seen["landed"] = m.msg.landed_state == 1  # only once it was told to land
    return seen


SCENARIO_FLIGHTS = {
    "deterministic": ["--scenario", "deterministic"],
    "resistant": ["--scenario", "resistant"],
    "noisy": ["--scenario", "noisy", "--seed", "3"],
    "disturbance": ["--disturb", f"{FLIGHT_START_S + 1.5}:dz:0.5"],
}
OUTPUT_FLIGHTS = ("thrust-torque", "rates")


@pytest.fixture(scope="module")
def flights(tmp_path_factory) -> dict[str, Flight]:
    tmp = tmp_path_factory.mktemp("e2e")
    started: dict[str, Flight] = {}
    try:
        waiting = ["--heartbeat-timeout", str(PROCESS_TIMEOUT_S)]
        started["kill-controller"] = _start(
            tmp, "kill-controller", ["--offboard-timeout", "0.5", "--failsafe-hold", "0.5"], waiting,
            lockstep=False, duration_s=60.0, watch=True, start_stub=False)
        started["real-time"] = _start(tmp, "real-time", [], [*waiting, "--link-timeout", "3"],
                                      lockstep=False, duration_s=2.0, start_stub=False)
        for name, stub_args in SCENARIO_FLIGHTS.items():
            started[name] = _start(tmp, name, stub_args, ["--output", "rotors"])
        demo_dir = tmp / "demo"
        demo = subprocess.Popen(
            [sys.executable, "-m", "nmpc_offboard", "demo", "--duration", "2", "--scenario",
             "disturbance", "--out", str(demo_dir)],
            cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        key = tmp / "signing.key"  # the thrust-torque flight is signed on both sides
        key.write_text("5a" * 32 + "\n")
        for mode in OUTPUT_FLIGHTS:
            signed = ["--signing-key", str(key)] if mode == "thrust-torque" else []
            started[mode] = _start(tmp, mode, ["--scenario", "deterministic", *signed],
                                   ["--output", mode, *signed])
        started["kill-stub"] = _start(tmp, "kill-stub", [], ["--link-timeout", "1.0"], duration_s=60.0,
                                      watch=True)
        _kill_stub_midflight(started["kill-stub"])
        for name, f in started.items():
            if name not in ("kill-stub", "kill-controller", "real-time", "demo"):
                _finish(f)
        out, err = demo.communicate(timeout=PROCESS_TIMEOUT_S)
        started["demo"] = SimpleNamespace(returncode=demo.returncode, out=out, err=err, dir=demo_dir)
        # Real time last, on a quieter machine (a starved real-time stub falls behind the wall
        # clock): the controllers were built meanwhile and wait for their vehicles.
        for f in (started["kill-controller"], started["real-time"]):
            f.start_stub()
        _kill_controller_midflight(started["kill-controller"])
        _finish(started["real-time"])
        yield started
    finally:
        for f in started.values():
            for proc in (getattr(f, "ctl", None), getattr(f, "stub", None)):
                if proc is not None and proc.poll() is None:
                    proc.kill()
                    proc.wait()


def truth_errors(f: Flight) -> np.ndarray:
    """(N, 4) truth − reference at the control steps of the mission (x, y, z, ψ)."""
    s = f.summary
    t_gt, x_gt, _ = read_ground_truth(f.log("stub"))
    start = s["flight_start_vehicle_s"]
    with open_log(f.log("controller")) as log:
        refs = [(ns * 1e-9, p["ref"][0]) for ns, p in log.payloads("/nmpc/reference")]
    refs = [(t, r) for t, r in refs if start - 1e-6 <= t < start + s["sim_s"] - 1e-6]
    assert len(refs) >= s["steps"] - 1
    out = []
    for t, r in refs:
        i = max(0, int(np.searchsorted(t_gt, t + 1e-6, side="right")) - 1)
        x = x_gt[i]
        e_psi = (x[PSI] - r[3] + np.pi) % (2 * np.pi) - np.pi
        out.append([x[X] - r[0], x[Y] - r[1], x[Z] - r[2], e_psi])
    return np.asarray(out)


# Bounds on a 2.5 s slice of the paper mission (take-off to 1 m, start of the x move), on the truth.
TRACKING_BOUNDS_M = {"deterministic": (0.02, 0.05), "resistant": (0.15, 0.4), "noisy": (0.03, 0.1),
                     "disturbance": (0.05, 0.15), "thrust-torque": (0.03, 0.1), "rates": (0.1, 0.3)}


@pytest.mark.parametrize("name", [*SCENARIO_FLIGHTS, *OUTPUT_FLIGHTS])
def test_lockstep_mission_tracks_within_bounds_without_rotor_violations(flights, name):
    f = flights[name]
    s = f.summary
    assert f.ctl.returncode == 0, f.ctl_err[-800:]
    assert s["exit_reason"] == "completed" and s["lockstep"]
    assert s["steps"] == pytest.approx(MISSION_S / 0.1, abs=1)
    assert s["rotor_bound_violations"] == 0 and s["fallbacks"] == 0
    assert s["hover_steps"] == 0, "the estimator stayed healthy"
    stats = f.stub_stats()
    assert stats["setpoints_clamped"] == 0 and stats["setpoints_rejected"] == 0
    err = truth_errors(f)
    rmse_pos = float(np.sqrt(np.mean(np.sum(err[:, :3] ** 2, axis=1))))
    max_pos = float(np.max(np.linalg.norm(err[:, :3], axis=1)))
    rmse_bound, max_bound = TRACKING_BOUNDS_M[name]
    assert rmse_pos < rmse_bound and max_pos < max_bound, (rmse_pos, max_pos)
    assert np.max(np.abs(err[:, 3])) < 0.1


def test_both_logs_are_complete_and_readable(flights):
    f = flights["deterministic"]
    s = f.summary
    with open_log(f.log("controller")) as log:
        assert log.verify() > 0
        channels = {c.topic: c.message_count for c in log.channels()}
    assert channels["/mavlink/tx"] == s["frames_tx"] and channels["/mavlink/rx"] == s["frames_rx"]
    for topic in ("/estimator/state", "/nmpc/reference", "/nmpc/prediction", "/nmpc/solver_stats",
                  "/mavlink/rx/ATTITUDE_QUATERNION", "/mavlink/tx/HIL_ACTUATOR_CONTROLS", "/log"):
        assert channels.get(topic, 0) > 0, topic
    assert channels["/nmpc/solver_stats"] >= s["steps"]
    stats = f.stub_stats()
    with open_log(f.log("stub")) as log:
        assert log.verify() > 0
        stub_channels = {c.topic: c.message_count for c in log.channels()}
    assert stub_channels["/sim/ground_truth"] > 0
    # loopback UDP loses nothing: every frame one side sent, the other received and logged
    assert stub_channels["/mavlink/rx"] == s["frames_tx"]
    assert stats["frames_ok"] == s["frames_tx"]


def test_killed_stub_is_reported_as_link_loss(flights):
    f = flights["kill-stub"]
    assert f.ctl.returncode == 1
    assert "link lost" in f.ctl_err and f"127.0.0.1:{f.port}" in f.ctl_err
    assert "Traceback" not in f.ctl_err
    s = f.summary
    assert s["exit_reason"] == "link_lost" and not s["ok"]
    with open_log(f.log("controller")) as log:  # closed cleanly after the loss
        assert log.verify() > 0


def test_killed_controller_makes_the_stub_failsafe_land(flights):
    f = flights["kill-controller"]
    assert f.notes.get("flew"), "the controller reached the flying phase"
    assert f.ctl.returncode == -signal.SIGKILL
    seen = f.notes["after_kill"]
    assert seen["landed"], seen
    assert "AUTO.LAND" in seen["modes"], seen  # offboard loss → hold → land (stub failsafe)
    with open_log(f.log("stub")) as log:  # the stub's log closed cleanly after all that
        truth = [p for _, p in log.payloads("/sim/ground_truth")]
    armed_offboard = [i for i, p in enumerate(truth) if p["mode"] == "OFFBOARD" and p["armed"]]
    assert armed_offboard, "the vehicle was armed in OFFBOARD by the controller"
    after = truth[armed_offboard[-1] + 1:]
    assert after[0]["mode"] == "HOLD", after[0]  # the stub's name of AUTO.LOITER
    landed = [p for p in after if p["mode"] == "LAND" and p["landed"]]
    assert landed and landed[0]["x"][Z] < 0.05, (seen, truth[-1])


def test_real_time_flight_counts_and_reports_overruns(flights):
    f = flights["real-time"]
    s = f.summary
    # On a starved machine the stub's real-time telemetry can go stale (the loop hovers and hands
    # back: estimator_unhealthy) or the steps overrun (hand-back: deadline_missed). Either way
    # the timing path must count and report.
    assert s["exit_reason"] in ("completed", "estimator_unhealthy", "deadline_missed"), f.ctl_err[-800:]
    if s["exit_reason"] == "deadline_missed":
        assert s["overruns"] + s["skipped_ticks"] > 0
    assert not s["lockstep"] and f.ctl.returncode == (0 if s["ok"] else 1)
    # Every flying tick stepped the NMPC, or (telemetry of a starved stub gone stale) sent the
    # hover fallback, or was skipped (a period missed); all of it is counted and reported.
    ticks = s["steps"] + s["hover_steps"] + s["skipped_ticks"]
    assert ticks >= 5, s["message"]
    assert isinstance(s["overruns"], int) and 0 <= s["overruns"] <= s["steps"]
    assert s["overrun_fraction"] == pytest.approx(s["overruns"] / s["steps"] if s["steps"] else 0.0)
    if s["exit_reason"] == "completed":  # lenient: behaviour, not speed, on a shared machine
        assert s["steps"] >= 10 and s["overrun_fraction"] <= 0.5
    assert s["rotor_bound_violations"] == 0


def test_no_vehicle_gives_a_clear_error_naming_the_address():
    port = free_udp_port()
    proc = subprocess.run(
        [sys.executable, "-m", "nmpc_offboard", "--udp", f"127.0.0.1:{port}", "--heartbeat-timeout",
         "0.5", "--estimator", "telemetry", "--quiet"],
        cwd=REPO_ROOT, env=child_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f"no HEARTBEAT from a vehicle on udp 127.0.0.1:{port}" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_an_output_the_vehicle_does_not_obey_is_refused_before_any_setpoint():
    """The stub takes no attitude targets: one line, exit 2, and the stub saw no setpoint."""
    port = free_udp_port()
    with stub("--udp", f"127.0.0.1:{port}") as vehicle:
        proc = subprocess.run(
            [sys.executable, "-m", "nmpc_offboard", "--udp", f"127.0.0.1:{port}", "--arm", "--output",
             "attitude", "--quiet", "--json"], cwd=REPO_ROOT, env=child_env(), capture_output=True,
            text=True, timeout=60)
        vehicle.send_signal(signal.SIGINT)
        _, said = vehicle.communicate(timeout=10)
    assert '"frames_ok": 0' in said and '"setpoints_accepted": 0' in said, said  # nothing reached it
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == ("nmpc-offboard: error: --output attitude: the PX4-like SITL stub does not "
                                   "obey it; choose one of rates, rotors, thrust-torque")
    assert proc.stdout == ""


@pytest.mark.parametrize("args, text", [
    (["--tcp", "nonsense"], "bad address"),
    (["--serial", "/dev/ttyUSB0", "--baud", "0"], "--baud 0"),
    (["--udp", "nonsense"], "bad address"),
    (["--udp", "127.0.0.1:14550", "--rate", "-3"], "--rate -3"),
    (["--udp", "127.0.0.1:14550", "--output", "warp"], "invalid choice"),
])
def test_bad_arguments_give_one_line_and_exit_code_2(args, text):
    proc = subprocess.run([sys.executable, "-m", "nmpc_offboard", *args], cwd=REPO_ROOT,
                          env=child_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert text in proc.stderr and len(proc.stderr.strip().splitlines()) == 1



def test_a_signed_flight_verifies_every_frame(flights):
    f = flights["thrust-torque"]
    codec = f.summary["codec"]
    stats = f.stub_stats()
    assert codec["frames_ok"] > 0 and codec["rejected_unsigned"] == 0
    assert codec["rejected_bad_signature"] == 0 and stats["rejected_unsigned"] == 0
    assert stats["frames_ok"] == f.summary["frames_tx"]


def test_demo_leaves_logs_figures_and_summary(flights):
    d = flights["demo"]
    assert d.returncode == 0, d.err[-800:]
    summary = json.loads((d.dir / "summary.json").read_text())
    for key in ("scenario", "controller", "steps", "rmse", "rmse_pos", "max_abs_error",
                "rotor_bound_violations", "state_bound_violations", "fallbacks", "solve_ms",
                "frames_rx", "frames_tx", "wall_s", "sim_s"):
        assert key in summary, key
    assert summary["tracking_source"] == "ground_truth" and summary["scenario"] == "disturbance"
    assert summary["rotor_bound_violations"] == 0 and summary["steps"] == 20
    assert summary["frames_rx"] > 0 and summary["frames_tx"] > summary["steps"]
    assert {p.name for p in d.dir.glob("*.png")} >= {"figure2_tracking.png", "figure3_rotors.png",
                                                     "figure4_trajectory.png"}
    for role in ("controller", "stub"):
        (path,) = d.dir.glob(f"{role}-*.mcap")
        with open_log(path) as log:
            assert log.verify() > 0
    assert "position RMSE" in d.out and "demo: flight completed" in d.err
