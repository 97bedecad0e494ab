"""``flight-log replay``: the controller reproduces its own sample log bit for bit, detects changed
configurations and tampered telemetry, re-sends recorded traffic byte-exact with its timing, and
turns every bad input into one line on stderr with exit code 2."""

from __future__ import annotations

import dataclasses
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flight_logs import FlightLogWriter
from flight_logs import cli as flight_log_cli
from flight_logs.reader import open_log
from nmpc_offboard.cli.replay import replay_controller
from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.dialect import MAVLink
from nmpc_offboard.replay.rerun import compare_setpoints
from nmpc_offboard.replay.source import Frame, ReplayClock, ReplayLink, load_recorded_run
from tests.support.processes import REPO_ROOT, child_env

SAMPLES = REPO_ROOT / "flight_logs" / "samples"
ROTORS = SAMPLES / "demo-rotors-controller.mcap"
STUB = SAMPLES / "demo-rotors-stub.mcap"
RATES = SAMPLES / "demo-rates-noisy-controller.mcap"


def flight_log(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flight_logs", *args], capture_output=True, text=True,
                          env=child_env(), cwd=REPO_ROOT, timeout=timeout_s)


def setpoint_count(path: Path, name: str) -> int:
    with open_log(path) as log:
        return sum(c.message_count for c in log.channels() if c.topic == f"/mavlink/tx/{name}")


@pytest.fixture(scope="module")
def rotors_run():
    return load_recorded_run(ROTORS)


# ---- the samples --------------------------------------------------------------------------------------
def test_samples_are_small_and_from_both_sides():
    files = sorted(SAMPLES.glob("*.mcap"))
    assert {f.name for f in files} >= {ROTORS.name, STUB.name, RATES.name}
    assert sum(f.stat().st_size for f in files) < 2_000_000
    roles = {}
    for f in files:
        with open_log(f) as log:
            roles[f.name] = log.metadata()["run"]["role"]
            assert log.verify() == log.message_count > 0
    assert roles[ROTORS.name] == roles[RATES.name] == "controller" and roles[STUB.name] == "stub"


def test_info_and_plot_work_on_the_samples(tmp_path, capsys):
    assert flight_log_cli.main(["info", str(ROTORS), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    decoded = sum(n for t, n in info["channels"].items() if t.startswith("/mavlink/rx/"))
    # raw /mavlink/rx: one record per datagram, the stub packing each telemetry instant's frames
    # (3-4: the lockstep controller stops the streams it does not read) in one
    assert decoded > 600 and 40 < info["channels"]["/mavlink/rx"] < decoded / 2.5
    ch = info["channels"]  # ODOMETRY only until the stop request is answered
    assert ch.get("/mavlink/rx/ODOMETRY", 0) < ch["/mavlink/rx/LOCAL_POSITION_NED"] / 4
    assert info["channels"]["/nmpc/solver_stats"] > 25
    assert info["metadata"]["run"]["role"] == "controller" and info["duration_s"] > 3.0
    assert flight_log_cli.main(["plot", str(ROTORS), str(STUB), "-o", str(tmp_path)]) == 0
    written = [Path(p) for p in capsys.readouterr().out.split()]
    assert written and all(p.suffix == ".png" and p.stat().st_size > 1000 for p in written)


# ---- re-running the controller ----------------------------------------------------------------------
def test_replay_of_the_sample_log_reports_identical_setpoints():
    proc = flight_log("replay", str(ROTORS), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert {"steps", "max_abs_diff", "identical"} <= set(out)
    assert out["identical"] is True and out["max_abs_diff"] == 0.0
    assert out["steps"] == out["replayed_steps"] == setpoint_count(ROTORS, "HIL_ACTUATOR_CONTROLS") > 40
    assert out["lockstep"] is True and out["exit_reason"] == "completed"
    assert out["rx_frames_used"] == out["rx_frames"]


def test_replay_of_the_noisy_rates_sample_is_identical_too():
    result = replay_controller(load_recorded_run(RATES))
    c = result.comparison
    assert c.identical and c.max_abs_diff == 0.0 and c.setpoint_message == "SET_ATTITUDE_TARGET"
    assert c.steps == setpoint_count(RATES, "SET_ATTITUDE_TARGET")


def test_replay_detects_a_changed_controller_configuration(rotors_run):
    c = replay_controller(rotors_run, overrides={"horizon": 6}).comparison
    assert not c.identical
    assert c.max_abs_diff is not None and c.max_abs_diff > 1e-3
    first_flying = _first_flying_setpoint(rotors_run)
    assert c.first_diff_step == first_flying  # the idle stream before the flight is the same


def _first_flying_setpoint(run) -> int:
    """Index of the first setpoint that is not the idle (all-zero) command."""
    decoded = [dm.msg for f in run.tx() for dm in MavlinkCodec(0, 0).decode(f.data)
               if dm.name == "HIL_ACTUATOR_CONTROLS"]
    return next(k for k, m in enumerate(decoded) if any(m.controls[:4]))


def test_replay_detects_a_tampered_telemetry_frame(rotors_run):
    frames = list(rotors_run.frames)
    codec = MavlinkCodec(0, 0)
    positions = [i for i, f in enumerate(frames) if f.direction == "rx"
                 and "LOCAL_POSITION_NED" in [dm.name for dm in codec.decode(f.data)]]
    i = positions[len(positions) // 2]  # mid-flight; a datagram packs several frames
    parts = codec.decode(frames[i].data)
    assert b"".join(dm.frame for dm in parts) == frames[i].data
    k = next(j for j, dm in enumerate(parts) if dm.name == "LOCAL_POSITION_NED")
    dm = parts[k]
    mav = MAVLink(None, srcSystem=dm.sysid, srcComponent=dm.compid)
    mav.seq = dm.frame[4]  # MAVLink 2 header: magic, len, incompat, compat, seq
    dm.msg.z -= 0.01  # 1 cm higher (NED)
    frame = bytes(dm.msg.pack(mav))
    assert frame != dm.frame and len(frame) == len(dm.frame)
    tampered = b"".join(frame if j == k else p.frame for j, p in enumerate(parts))
    frames[i] = dataclasses.replace(frames[i], data=tampered)
    c = replay_controller(dataclasses.replace(rotors_run, frames=tuple(frames))).comparison
    assert not c.identical and c.max_abs_diff > 0.0
    setpoints_before = sum(1 for f in frames[:i] if f.direction == "tx"
                           and codec.decode(f.data)[0].name == "HIL_ACTUATOR_CONTROLS")
    assert c.first_diff_step == setpoints_before  # everything before the tampered frame matches


def test_setpoint_comparison_counts_missing_frames_as_a_difference(rotors_run):
    tx = [f.data for f in rotors_run.tx()]
    assert compare_setpoints(tx, tx).identical
    short = compare_setpoints(tx, tx[:-5])
    assert not short.identical and short.max_abs_diff == 0.0 and short.first_diff_step is not None
    assert not compare_setpoints(tx, []).identical


def test_replay_link_releases_a_datagram_only_after_the_recorded_sends():
    frames = [Frame("rx", 0, 0, b"a"), Frame("tx", 0, 0, b"x"), Frame("rx", 0, 0, b"b")]
    clock = ReplayClock()
    link = ReplayLink(frames, clock, lockstep=True)
    assert link.recv(0.05) == b"a"
    assert link.recv(0.05) is None and clock.monotonic_s() == pytest.approx(0.05)  # a timeout
    link.send(b"x")
    assert link.recv(0.05) == b"b" and clock.monotonic_s() == pytest.approx(0.05)
    assert link.recv(0.05) is None and link.exhausted


# ---- re-sending the vehicle's traffic ----------------------------------------------------------------
def _receiver() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.5)
    return sock


def test_resend_sends_the_recorded_frames_byte_exact_in_order_with_their_timing():
    with open_log(STUB) as log:
        expected = [m.data for m in log.messages("/mavlink/tx", log_time_order=False)]
        duration_s = log.duration_s
    with _receiver() as sock:
        port = sock.getsockname()[1]
        proc = subprocess.Popen([sys.executable, "-m", "flight_logs", "replay", str(STUB), "--mavlink",
                                 f"udpout:127.0.0.1:{port}", "--speed", "50", "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=child_env(), cwd=REPO_ROOT)
        got: list[bytes] = []
        deadline = time.monotonic() + 30.0
        try:
            while time.monotonic() < deadline and (proc.poll() is None or len(got) < len(expected)):
                try:
                    got.append(sock.recv(65535))
                except TimeoutError:
                    if proc.poll() is not None:
                        break
            stdout, stderr = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, stderr
    assert got == expected
    out = json.loads(stdout)
    assert out["frames_sent"] == len(expected) and out["source_topic"] == "/mavlink/tx"
    assert out["wall_s"] >= 0.9 * duration_s / 50  # paced by the log time, not as fast as possible
    assert not out["interrupted"]


def test_resend_stops_cleanly_on_ctrl_c():
    with _receiver() as sock:
        port = sock.getsockname()[1]
        proc = subprocess.Popen([sys.executable, "-m", "flight_logs", "replay", str(ROTORS), "--mavlink",
                                 f"udpout:127.0.0.1:{port}", "--speed", "0.05"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=child_env(), cwd=REPO_ROOT)
        try:
            sock.settimeout(20.0)
            sock.recv(65535)  # it is sending (the controller log's /mavlink/rx)
            proc.send_signal(signal.SIGINT)
            stdout, stderr = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 130
    assert "Traceback" not in stderr and "(interrupted)" in stdout and "/mavlink/rx" in stdout


# ---- bad input ------------------------------------------------------------------------------------------
def _log_without_config(tmp_path: Path) -> Path:
    with FlightLogWriter.create(tmp_path / "noconf", role="controller") as writer:
        writer.write_mavlink("rx", b"\xfd\x00", 0, None, None)
    return next((tmp_path / "noconf").glob("*.mcap"))


@pytest.mark.parametrize("case, args, expected", [
    ("missing file", ["{tmp}/nope.mcap"], "No such file"),
    ("not MCAP", ["{readme}"], "not an MCAP file"),
    ("truncated", ["{truncated}"], "flight-log recover"),
    ("stub log", ["{stub}"], "needs the controller's log"),
    ("no config", ["{noconf}"], "no 'config'"),
    ("udpin", ["{stub}", "--mavlink", "udpin:127.0.0.1:14550"], "expected udpout:HOST:PORT"),
    ("no port", ["{stub}", "--mavlink", "udpout:127.0.0.1"], "bad address"),
    ("port range", ["{stub}", "--mavlink", "udpout:127.0.0.1:99999"], "PORT 0..65535"),
    ("speed 0", ["{stub}", "--mavlink", "udpout:127.0.0.1:9", "--speed", "0"], "--speed"),
    ("speed nan", ["{stub}", "--mavlink", "udpout:127.0.0.1:9", "--speed", "nan"], "--speed"),
    ("speed text", ["{stub}", "--mavlink", "udpout:127.0.0.1:9", "--speed", "fast"], "invalid float"),
    ("speed alone", ["{rotors}", "--speed", "2"], "--speed needs --mavlink"),
    ("no file", [], "required: FILE"),
])
def test_bad_input_gives_one_line_and_exit_2(tmp_path, capsys, case, args, expected):
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(ROTORS.read_bytes()[:50_000])
    names = {"tmp": tmp_path, "readme": REPO_ROOT / "README.md", "truncated": truncated, "stub": STUB,
             "rotors": ROTORS, "noconf": _log_without_config(tmp_path) if case == "no config" else ""}
    argv = ["replay", *(a.format(**names) for a in args)]
    assert flight_log_cli.main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("flight-log: error: ")
    assert expected in err and "Traceback" not in err


def test_tick_grid_origin_is_the_least_late_setpoint_modulo_the_period():
    from nmpc_offboard.replay.source import tick_grid_origin_ns

    latencies_ns = [3_000_000, 500_000, 15_000_000, 2_000_000]
    ticks = [10_000_000_000 + k * 100_000_000 + lat for k, lat in enumerate(latencies_ns)]
    origin = tick_grid_origin_ns(ticks, 0.1, before_ns=9_950_000_000)
    assert origin == 9_900_000_000 + 500_000  # on the grid (+ the least latency), before the first frame


@pytest.mark.sitl
def test_a_fresh_demo_flight_replays_bit_identical(tmp_path):
    """Independent of the samples' age: record a 1 s flight now (noisy, torque setpoints), replay it."""
    demo = subprocess.run([sys.executable, "-m", "nmpc_offboard", "demo", "--duration", "1", "--scenario",
                           "noisy", "--output", "thrust-torque", "--out", str(tmp_path), "--no-plots",
                           "--quiet"], capture_output=True, text=True, env=child_env(), cwd=REPO_ROOT,
                          timeout=90)
    assert demo.returncode == 0, demo.stderr
    (log,) = tmp_path.glob("controller-*.mcap")
    proc = flight_log("replay", str(log), "--json")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = json.loads(proc.stdout)
    assert out["identical"] and out["max_abs_diff"] == 0.0
    assert out["setpoint_message"] == "SET_ACTUATOR_CONTROL_TARGET"
    assert out["steps"] == setpoint_count(log, "SET_ACTUATOR_CONTROL_TARGET") > 20


def test_a_signed_recording_compares_equal_to_the_unsigned_replay_of_the_same_setpoint():
    from nmpc_offboard.mavlink.setpoints import RotorSpeeds, SetpointScales, rotors_setpoint_msg
    from nmpc_offboard.params import VehicleParams

    scales = SetpointScales.from_params(VehicleParams())

    def frame(omega: float, key: bytes | None) -> bytes:
        codec = MavlinkCodec(255, 191, signing_key=key)
        return codec.encode(rotors_setpoint_msg(RotorSpeeds([omega] * 4), scales, time_usec=1000))

    signed, unsigned = frame(225.0, b"k" * 32), frame(225.0, None)
    assert signed != unsigned and len(signed) == len(unsigned) + 13
    assert compare_setpoints([signed], [unsigned]).identical
    other = compare_setpoints([signed], [frame(226.0, None)])
    assert not other.identical and other.max_abs_diff == pytest.approx(1.0 / 400.0, rel=1e-6)


def test_a_log_cut_short_compares_what_it_holds(rotors_run):
    """A killed (then recovered) run: the log ends before the flight; the replay goes on a little."""
    cut = dataclasses.replace(rotors_run, frames=rotors_run.frames[: len(rotors_run.frames) * 2 // 3],
                              complete=False)
    result = replay_controller(cut)
    c = result.comparison
    assert c.identical and c.max_abs_diff == 0.0 and not result.log_complete
    assert 20 < c.steps == c.replayed_steps < setpoint_count(ROTORS, "HIL_ACTUATOR_CONTROLS")
    assert rotors_run.complete


@pytest.mark.parametrize("config, expected", [
    ({"horizon": "ten"}, "cannot be rebuilt"),
    ({"horizon": 0}, "--horizon 0"),
    ({"trajectory": "no-such-trajectory"}, "no-such-trajectory"),
])
def test_a_bad_recorded_configuration_is_a_clear_error(rotors_run, config, expected):
    from nmpc_offboard.errors import NmpcError

    bad = dataclasses.replace(rotors_run, config={**rotors_run.config, **config})
    with pytest.raises(NmpcError, match=expected):
        replay_controller(bad)


def test_an_unknown_override_is_refused(rotors_run):
    from nmpc_offboard.replay.source import ReplayError

    with pytest.raises(ReplayError, match="horizn"):
        replay_controller(rotors_run, overrides={"horizn": 5})
