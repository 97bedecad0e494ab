"""``--foxglove``: a Foxglove WebSocket client of a lockstep demo receives the log's records, value
for value; a client that stops reading or vanishes changes nothing of the flight; bad endpoints
and taken ports are one line and exit 2; ``flight-log replay --foxglove`` plays a log."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flight_logs.reader import open_log
from flight_logs.topics import (
    ESTIMATOR_POSE,
    NMPC_PREDICTED_PATH,
    NMPC_SOLVER_STATS,
    NMPC_STATE_BOUNDS,
)
from tests.support.foxglove_client import FoxgloveClient, connect_when_up
from tests.support.processes import REPO_ROOT, child_env, end_process, free_tcp_port, free_udp_port

pytestmark = pytest.mark.sitl

SAMPLE = REPO_ROOT / "flight_logs" / "samples" / "demo-rotors-controller.mcap"
COMPARED = (ESTIMATOR_POSE, NMPC_PREDICTED_PATH, NMPC_SOLVER_STATS, NMPC_STATE_BOUNDS)
RUN_TIMEOUT_S = 240.0
CONNECT_TIMEOUT_S = 120.0  # the demo builds the NMPC before it serves (a first build compiles)


def _demo(out: Path, duration_s: float | None, port: int | None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "nmpc_offboard", "demo", "--no-plots", "--quiet", "--json",
           "--out", str(out)]
    if duration_s is not None:
        cmd += ["--duration", str(duration_s)]
    if port is not None:
        cmd += ["--foxglove", f"127.0.0.1:{port}", "--foxglove-wait", str(CONNECT_TIMEOUT_S)]
    return subprocess.Popen(cmd, cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _summary(proc: subprocess.Popen) -> dict:
    try:
        stdout, stderr = proc.communicate(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        stdout, stderr = end_process(proc)
        pytest.fail(f"the demo did not finish in {RUN_TIMEOUT_S} s: {stderr[-2000:]}")
    assert proc.returncode == 0, stderr[-2000:]
    return json.loads(stdout)


def _logged(path: str, topics: tuple[str, ...]) -> dict[str, dict[int, dict]]:
    with open_log(path) as log:
        return {t: {m.log_time_ns: m.payload for m in log.messages(t)} for t in topics}


def test_a_client_of_a_lockstep_demo_decodes_what_the_log_holds_value_for_value(tmp_path: Path) -> None:
    port = free_tcp_port()
    # 10 s of mission: the per-step channels are advertised with their first message, and a
    # client on a loaded machine may subscribe only after a 3 s lockstep demo's last one
    proc = _demo(tmp_path / "out", 10.0, port)
    try:
        client = connect_when_up(port, CONNECT_TIMEOUT_S)
        assert client.ws.subprotocol in ("foxglove.websocket.v1", "foxglove.sdk.v1")
        client.pump(timeout_s=RUN_TIMEOUT_S)  # until the demo stops its server
        client.close()
        summary = _summary(proc)
    finally:
        end_process(proc)
    logged = _logged(summary["logs"]["controller"], COMPARED)
    for topic in COMPARED:
        received = client.received(topic)
        assert received, f"nothing received on {topic}"
        for log_time_ns, data in received:  # the same record, value for value
            assert json.loads(data) == logged[topic][log_time_ns], topic
    steps = summary["offboard"]["steps"]
    # Subscribed before the flight (--foxglove-wait); a channel's very first message may go out
    # before the client's subscription to it (advertised with that message) reaches the server.
    assert len(client.received(NMPC_SOLVER_STATS)) >= steps - 2
    poses = [json.loads(d) for _, d in client.received(NMPC_PREDICTED_PATH)]
    assert all(len(p["poses"]) == 11 and p["frame_id"] == "world" for p in poses)  # X_0..X_10
    scene = next(c for c in client.channels.values() if c.topic == "/scene")
    assert (scene.schema_name, scene.encoding) == ("foxglove.SceneUpdate", "protobuf")
    assert client.received("/scene")  # at most 20 a second of wall time: a few in a lockstep flight
    live = summary["offboard"]["foxglove"]
    assert live["dropped"] == 0 and live["errors"] == 0 and live["subscriptions"] >= len(COMPARED)


def _stalled_and_vanishing_clients(port: int) -> tuple[FoxgloveClient, FoxgloveClient]:
    """One client that subscribes to every channel and then stops reading (a tiny receive buffer,
    one frame of read-ahead), one that subscribes and goes away without closing."""
    stalled = connect_when_up(port, CONNECT_TIMEOUT_S, receive_buffer_bytes=4096, max_queue=1)
    gone = connect_when_up(port, CONNECT_TIMEOUT_S)
    for client in (stalled, gone):  # subscribed to what is advertised before the flight
        assert client.pump(lambda c: bool(c.subscriptions), CONNECT_TIMEOUT_S)
    # Once the flight streams, take the advertisements for a moment, then stop reading.
    assert stalled.pump(lambda c: NMPC_SOLVER_STATS in c.topics(), CONNECT_TIMEOUT_S)
    gone.ws.socket.shutdown(socket.SHUT_RDWR)
    return stalled, gone


def test_a_client_that_stops_reading_or_vanishes_changes_nothing_of_the_flight(tmp_path: Path) -> None:
    # The whole mission: megabytes for the stalled client, more than the socket buffers hold.
    baseline = _demo(tmp_path / "plain", None, None)
    try:
        plain = _summary(baseline)
    finally:
        end_process(baseline)
    port = free_tcp_port()
    proc = _demo(tmp_path / "watched", None, port)
    try:
        stalled, gone = _stalled_and_vanishing_clients(port)
        watched = _summary(proc)
    finally:
        end_process(proc)
    stalled.close()
    gone.close()
    for key in ("steps", "exit_reason", "frames_tx", "fallbacks", "overruns"):
        assert watched["offboard"][key] == plain["offboard"][key], key
    assert watched["rmse_pos"] == plain["rmse_pos"]  # lockstep: the same flight to the bit
    live = watched["offboard"]["foxglove"]
    assert live["dropped"] == 0  # the SDK's per-client backlog took it
    assert live["server_stopped"] in (True, False)  # a stalled client may hold the server's stop, not the run


def _one_line_exit_2(cmd: list[str], timeout_s: float = 120.0) -> str:
    result = subprocess.run(cmd, cwd=REPO_ROOT, env=child_env(), capture_output=True, text=True,
                            timeout=timeout_s)
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert result.returncode == 2, result.stderr[-2000:]
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    return lines[0]


@pytest.mark.parametrize("spec", ["abc", "127.0.0.1:70000", "::1:8765", ":8765", "host:"])
def test_a_bad_foxglove_endpoint_is_one_line_and_exit_2(spec: str) -> None:
    line = _one_line_exit_2([sys.executable, "-m", "nmpc_offboard", "demo", "--foxglove", spec])
    assert "--foxglove" in line and "[HOST:]PORT" in line


@pytest.fixture()
def taken_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_a_taken_port_is_one_line_and_exit_2_for_the_stub_the_replay_and_fly(taken_port: int) -> None:
    spec = f"127.0.0.1:{taken_port}"
    commands = [
        [sys.executable, "-m", "sitl_stub", "--udp", f"127.0.0.1:{free_udp_port()}", "--lockstep",
         "--foxglove", spec],
        [sys.executable, "-m", "flight_logs", "replay", str(SAMPLE), "--foxglove", spec],
        [sys.executable, "-m", "nmpc_offboard", "fly", "--udp", f"127.0.0.1:{free_udp_port()}", "--quiet",
         "--foxglove", spec],
    ]
    for cmd in commands:
        line = _one_line_exit_2(cmd)
        assert spec in line and "in use" in line, line


def test_replay_plays_a_log_to_a_client_at_the_asked_pace(tmp_path: Path) -> None:
    port = free_tcp_port()
    speed = 10.0
    proc = subprocess.Popen([sys.executable, "-m", "flight_logs", "replay", str(SAMPLE), "--foxglove",
                             f"127.0.0.1:{port}", "--foxglove-wait", "60", "--speed", str(speed), "--json"],
                            cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        client = connect_when_up(port, 60)
        start = time.monotonic()
        client.pump(timeout_s=120)
        wall_s = time.monotonic() - start
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        end_process(proc)
    assert proc.returncode == 0, stderr[-2000:]
    result = json.loads(stdout)
    with open_log(SAMPLE) as log:
        messages = log.message_count
        span_s = log.duration_s
        logged = {m.log_time_ns: m.payload for m in log.messages(NMPC_SOLVER_STATS)}
    assert result["messages"] == messages and result["speed"] == speed
    assert result["wall_s"] >= span_s / speed * 0.95  # paced, not as fast as it can
    assert wall_s >= span_s / speed * 0.9
    received = client.received(NMPC_SOLVER_STATS)
    assert len(received) >= len(logged) - 2
    assert all(json.loads(d) == logged[t] for t, d in received)
    assert client.received("/scene"), "the scene is rebuilt from the log's records"


def test_the_stub_serves_its_ground_truth_and_frames_live() -> None:
    port = free_tcp_port()
    wanted = {"/sim/ground_truth", "/sim/pose", "/mavlink/tx/ATTITUDE"}
    # Real time: the stub streams telemetry (and records its truth) with no controller there; a
    # bound socket takes its datagrams, so its sends never fail for want of a listener.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.bind(("127.0.0.1", 0))
        cmd = [sys.executable, "-m", "sitl_stub", "--udp", f"127.0.0.1:{peer.getsockname()[1]}",
               "--foxglove", f"127.0.0.1:{port}"]
        with subprocess.Popen(cmd, cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) as proc:
            try:
                client = connect_when_up(port, 60, wanted=wanted)
                got = client.pump(lambda c: all(c.received(t) for t in wanted), 60)
                client.close()
            finally:
                _, stderr = end_process(proc)
    assert got, f"received {sorted({t for t, _, _ in client.messages})}"
    truth = json.loads(client.received("/sim/ground_truth")[-1][1])
    assert len(truth["x"]) == 12 and len(truth["omega_rad_s"]) == 4
    assert '"foxglove"' in stderr and '"dropped": 0' in stderr  # the final stats line counts it
