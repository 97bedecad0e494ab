"""The sitl-stub process over real UDP on loopback: roles, lockstep client, signing, CLI errors."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import px4_custom_mode
from nmpc_offboard.mavlink.setpoints import RatesThrust, SetpointScales, rates_setpoint_msg
from nmpc_offboard.mavlink.transport import UdpLink
from nmpc_offboard.params import VehicleParams
from sitl_stub.cli import build_parser, config_from_args, main
from tests.support.processes import REPO_ROOT, child_env, free_udp_port, stub
from tests.support.sitl_helpers import UdpClient

pytestmark = pytest.mark.sitl
P = VehicleParams()
SCALES = SetpointScales.from_params(P)
KEY = bytes(range(100, 132))




def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sitl_stub", *args], cwd=REPO_ROOT, env=child_env(),
                          capture_output=True, text=True, timeout=30)


def test_help_documents_every_option():
    out = run_cli("--help")
    assert out.returncode == 0
    for action in build_parser()._actions:
        for opt in action.option_strings:
            assert opt in out.stdout
        assert action.help, action.option_strings


@pytest.mark.parametrize("args", [["--udp", "nohost"], ["--disturb", "1:bogus:1"], ["--wind", "1,2"],
                                  ["--motor-fault", "1:7:0.5"], ["--speed", "0"], ["--rate", "-1"],
                                  ["--signing-key", "/nonexistent/key"], ["--params", "/nonexistent.toml"],
                                  ["--udp", "127.0.0.1:1", "--udp-listen", "127.0.0.1:2"],
                                  ["--physics-rate", "100"], ["--no-such-option"],
                                  ["--lockstep", "--lockstep-period", "0.015"], ["--sysid", "0"]])
def test_bad_arguments_give_one_line_and_exit_2(args, capsys):
    assert main(args) == 2  # in-process: the same main() the console script runs
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sitl-stub: error:"), err


def test_a_bad_argument_in_a_real_process_exits_2_with_one_line():
    out = run_cli("--disturb", "x")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1


def lockstep_flight(gcs: UdpClient, z_target_m: float, steps: int) -> list[float]:
    """The lockstep client protocol: one setpoint, then read up to the SYSTEM_TIME marker."""
    heights = []
    t_ms = gcs.latest.get("SYSTEM_TIME").time_boot_ms if "SYSTEM_TIME" in gcs.latest else 0
    for _ in range(steps):
        lp = gcs.latest["LOCAL_POSITION_NED"]
        thrust = P.hover_thrust_n * (1.0 + 0.6 * (z_target_m + lp.z) + 0.6 * lp.vz)
        gcs.send(rates_setpoint_msg(RatesThrust(np.zeros(3), thrust), SCALES))
        marker = gcs.wait_for("SYSTEM_TIME", 5.0, lambda m, t=t_ms: m.time_boot_ms > t)
        assert marker.time_boot_ms == t_ms + 100
        t_ms = marker.time_boot_ms
        heights.append(-gcs.latest["LOCAL_POSITION_NED"].z)
    return heights


def test_lockstep_process_arms_enters_offboard_and_holds_altitude_then_stops_on_sigterm(tmp_path):
    port = free_udp_port()
    ready = tmp_path / "ready"
    logs = tmp_path / "logs"
    extra = ["--log", str(logs)] if flight_logs_available() else []
    with UdpLink.listen(("127.0.0.1", port)) as link, \
            stub("--udp", f"127.0.0.1:{port}", "--lockstep", "--ready-file", str(ready), *extra) as proc:
        gcs = UdpClient(link)
        hb = gcs.wait_for("HEARTBEAT", 20.0)
        assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
        assert ready.read_text().strip() == f"{link.peer[0]}:{link.peer[1]}"
        gcs.wait_for("LOCAL_POSITION_NED", 5.0)
        gcs.send(gcs.codec.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1]))
        assert gcs.wait_for("COMMAND_ACK", 5.0).result == mavlink2.MAV_RESULT_ACCEPTED
        lockstep_flight(gcs, 0.0, 4)
        gcs.send(gcs.codec.command_long(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, [1, 6, 0]))
        assert gcs.wait_for("COMMAND_ACK", 5.0).result == mavlink2.MAV_RESULT_ACCEPTED
        heights = lockstep_flight(gcs, 1.0, 50)
        assert max(abs(h - 1.0) for h in heights[-10:]) < 0.1
        assert gcs.latest["HEARTBEAT"].custom_mode == px4_custom_mode(6)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0 and "stopped at t = 5.400 s" in err
    if extra:  # the log was closed cleanly (indexed summary present) and runs on sim time
        from mcap.reader import make_reader
        [path] = list(logs.rglob("*.mcap"))
        with open(path, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None
            times = [m.log_time for _, ch, m in reader.iter_messages() if ch.topic == "/sim/ground_truth"]
        assert max(times) == 5_400_000_000


def test_realtime_process_streams_at_rate_and_stops_after_its_duration():
    port = free_udp_port()
    with UdpLink.listen(("127.0.0.1", port)) as link, \
            stub("--udp", f"127.0.0.1:{port}", "--speed", "2", "--duration", "3") as proc:
        gcs = UdpClient(link)
        gcs.wait_for("HEARTBEAT", 20.0)
        stamps = []
        t_end = time.monotonic() + 0.75
        while time.monotonic() < t_end:
            stamps += [m.msg.time_boot_ms for m in gcs.pump(0.05) if m.name == "ATTITUDE"]
        # 0.75 s of wall time at speed 2 is 1.5 s of sim time: ~75 samples at 50 Hz
        assert 45 <= len(stamps) <= 90 and stamps == sorted(stamps)
        assert proc.wait(timeout=15) == 0


def test_udp_listen_role_answers_the_first_peer():
    port = free_udp_port()
    with stub("--udp-listen", f"127.0.0.1:{port}", "--lockstep") as proc, \
            UdpLink.connect(("127.0.0.1", port)) as link:
        assert proc.stdout.readline().startswith("sitl-stub: listening on 127.0.0.1:")
        gcs = UdpClient(link)
        gcs.send(gcs.codec.command_long(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE,
                                        [mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION]))
        assert gcs.wait_for("AUTOPILOT_VERSION", 10.0).capabilities


def test_signed_process_ignores_unsigned_commands_and_obeys_signed_ones(tmp_path):
    keyfile = tmp_path / "key"
    keyfile.write_text(KEY.hex())
    port = free_udp_port()
    with UdpLink.listen(("127.0.0.1", port)) as link, \
            stub("--udp", f"127.0.0.1:{port}", "--lockstep", "--signing-key", str(keyfile)):
        plain, signed = UdpClient(link), UdpClient(link, signing_key=KEY)
        signed.wait_for("HEARTBEAT", 20.0)
        arm = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                    1, 0, 0, 0, 0, 0, 0)
        plain.send(arm)
        with pytest.raises(TimeoutError):
            signed.wait_for("COMMAND_ACK", 0.5)
        signed.send(arm)
        assert signed.wait_for("COMMAND_ACK", 5.0).result == mavlink2.MAV_RESULT_ACCEPTED
        assert signed.codec.stats.rejected_signature == 0  # everything the stub sent was signed


def flight_logs_available() -> bool:
    try:
        from flight_logs import FlightLogWriter  # noqa: F401
    except ImportError:
        return False
    return True


def test_log_option_writes_a_flight_log_or_says_why_not(tmp_path):
    port = free_udp_port()
    log_dir = tmp_path / "logs"
    with UdpLink.listen(("127.0.0.1", port)) as link, \
            stub("--udp", f"127.0.0.1:{port}", "--log", str(log_dir), "--duration", "0.5") as proc:
        _, err = proc.communicate(timeout=30)
        if not flight_logs_available():
            assert proc.returncode == 2 and "flight_logs" in err and len(err.strip().splitlines()) == 1
        else:
            assert proc.returncode == 0, err
            [path] = list(Path(log_dir).rglob("*.mcap"))
            from mcap.reader import make_reader
            with open(path, "rb") as f:
                topics = Counter(ch.topic for _, ch, _ in make_reader(f).iter_messages())
            decoded = sum(n for t, n in topics.items() if t.startswith("/mavlink/tx/"))
            # raw /mavlink/tx: one record per datagram, each packing several frames
            assert topics["/sim/ground_truth"] >= 20 and decoded >= 100
            assert 20 <= topics["/mavlink/tx"] < decoded and topics["/mavlink/tx/ODOMETRY"] >= 20
        del link


def test_options_reach_the_configuration(tmp_path):
    params = tmp_path / "p.toml"
    params.write_text("mass_kg = 0.8\nomega_max_rad_s = 500.0\n")
    args = build_parser().parse_args([
        "--params", str(params), "--scenario", "resistant", "--disturb", "8:dz:0.5",
        "--disturb", "9.5:psi:-0.2", "--motor-fault", "3:2:0.5", "--wind", "1,2,3", "--gust", "0.5",
        "--seed", "4", "--lockstep", "--lockstep-period", "0.05", "--rate", "100", "--latency", "0.02",
        "--pos-noise", "0.01", "--offboard-timeout", "0.5", "--motor-lag", "0.02"])
    cfg = config_from_args(args)
    ph = cfg.physics
    assert ph.params.mass_kg == 0.8 and ph.params.omega_max_rad_s == (500.0,) * 4
    assert ph.friction == (2.91, 2.91, 4.36) and ph.noise_variance == 0.0
    assert [(i.time_s, i.state, i.magnitude) for i in ph.impulses] == [(8.0, "dz", 0.5), (9.5, "psi", -0.2)]
    assert [(f.t_s, f.rotor, f.fraction) for f in ph.motor_faults] == [(3.0, 2, 0.5)]
    assert ph.wind_enu_m_s == (1.0, 2.0, 3.0) and ph.gust_sigma_m_s == 0.5
    assert ph.motor_time_constant_s == 0.02
    assert cfg.seed == 4 and cfg.lockstep_period_s == 0.05
    assert cfg.sensors.telemetry_rate_hz == 100 and cfg.sensors.latency_s == 0.02
    assert cfg.sensors.position_noise_m == 0.01 and cfg.autopilot.offboard_timeout_s == 0.5
    assert config_from_args(build_parser().parse_args(["--scenario", "noisy"])).physics.noise_variance == 0.05


def lockstep_process_telemetry(seed: int, steps: int = 15) -> list[tuple]:
    port = free_udp_port()
    with UdpLink.listen(("127.0.0.1", port)) as link, \
            stub("--udp", f"127.0.0.1:{port}", "--lockstep", "--scenario", "noisy", "--seed", str(seed),
                 "--pos-noise", "0.05", "--att-noise", "0.01"):
        gcs = UdpClient(link)
        gcs.wait_for("HEARTBEAT", 20.0)
        gcs.send(gcs.codec.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1]))
        gcs.wait_for("COMMAND_ACK", 5.0)
        out = []
        for k in range(steps):
            gcs.send(rates_setpoint_msg(RatesThrust(np.zeros(3), P.hover_thrust_n * 1.2), SCALES))
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                msgs = gcs.pump(0.05)
                out += [(m.name, m.msg.get_payload()) for m in msgs
                        if m.name in ("ODOMETRY", "LOCAL_POSITION_NED", "ATTITUDE")]
                if any(m.name == "SYSTEM_TIME" and m.msg.time_boot_ms == 100 * (k + 1) for m in msgs):
                    break
        return out


def test_two_lockstep_processes_with_the_same_seed_send_identical_telemetry():
    a, b = lockstep_process_telemetry(3), lockstep_process_telemetry(3)
    assert len(a) == 15 * 5 * 3 and a == b
