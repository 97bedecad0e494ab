"""Stream links: TCP (a GCS client on PX4's TCP port) and serial (pyserial on a pty pair).

Loopback servers and relays live in this file; the end-to-end flight runs the real controller
process over TCP against the UDP stub through a test-side TCP↔UDP relay thread.
"""

from __future__ import annotations

import itertools
import json
import os
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest

from nmpc_offboard.errors import LinkError
from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.transport import SerialLink, TcpLink, open_link
from nmpc_offboard.offboard.wire import OffboardWire
from nmpc_offboard.params import VehicleParams
from tests.support.processes import REPO_ROOT, child_env, free_udp_port

VEHICLE = MavlinkCodec(1, 1)


def heartbeat_frame() -> bytes:
    from pymavlink.dialects.v20 import common as mavlink2

    msg = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                             0, 0, mavlink2.MAV_STATE_STANDBY, 3)
    return VEHICLE.encode(msg)


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def tcp_server(serve: Callable[[socket.socket], None]) -> Iterator[tuple[str, int]]:
    """A loopback TCP server accepting one client and running ``serve(conn)`` in a thread."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(5.0)

    def run() -> None:
        try:
            conn, _ = srv.accept()
        except OSError:
            return
        with conn:
            serve(conn)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield srv.getsockname()[:2]
    finally:
        srv.close()
        thread.join(timeout=5.0)


def read_until(link, wire_or_codec, count: int, timeout_s: float = 5.0) -> list:
    out: list = []
    t_end = time.monotonic() + timeout_s
    while len(out) < count and time.monotonic() < t_end:
        data = link.recv(0.1)
        if data is not None:
            out += (wire_or_codec.decode(data) if isinstance(wire_or_codec, OffboardWire)
                    else wire_or_codec.feed(data))
    return out


def echo(conn: socket.socket) -> None:
    conn.settimeout(5.0)
    while True:
        try:
            data = conn.recv(4096)
        except OSError:
            return
        if not data:
            return
        conn.sendall(data)


def test_tcp_link_round_trips_frames_through_an_echo_server():
    frames = [heartbeat_frame() for _ in range(3)]
    with tcp_server(echo) as addr, TcpLink(addr) as link:
        assert link.is_stream and link.address == f"tcp {addr[0]}:{addr[1]}"
        for f in frames:
            assert link.send(f)
        got = read_until(link, MavlinkCodec(255, 191), 3)
        assert [m.frame for m in got] == frames
        assert all(m.name == "HEARTBEAT" and m.sysid == 1 for m in got)
        assert link.sent == 3 and link.send_errors == 0


def test_a_frame_split_across_chunks_decodes_once_through_the_stream_wire():
    frames = [heartbeat_frame(), heartbeat_frame()]
    blob = b"".join(frames)
    cuts = [0, 3, 11, len(frames[0]) + 2, len(blob)]  # inside the header, inside the payload, ...

    def serve(conn: socket.socket) -> None:
        for a, b in itertools.pairwise(cuts):
            conn.sendall(blob[a:b])
            time.sleep(0.05)  # separate chunks on the client side
        time.sleep(0.5)

    stream_wire = OffboardWire(MavlinkCodec(255, 191), VehicleParams(), stream=True)
    with tcp_server(serve) as addr, TcpLink(addr) as link:
        got = read_until(link, stream_wire, 2)
        assert link.received >= 3  # really arrived in pieces
        assert [m.frame for m in got] == frames
        assert stream_wire.codec.stats.truncated == 0 and stream_wire.codec.stats.garbage_bytes == 0
    # the datagram wire on the same pieces: each is a truncated frame, nothing decodes
    dgram_wire = OffboardWire(MavlinkCodec(255, 191), VehicleParams())
    assert sum(len(dgram_wire.decode(blob[a:b])) for a, b in itertools.pairwise(cuts)) == 0
    assert dgram_wire.codec.stats.truncated > 0


def test_a_broken_connection_is_counted_not_raised():
    with tcp_server(lambda conn: None) as addr, TcpLink(addr) as link:  # accepts, then closes
        t_end = time.monotonic() + 5.0
        while not link.broken and time.monotonic() < t_end:
            assert link.recv(0.1) is None
        assert link.broken
        assert link.send(heartbeat_frame()) is False
        assert link.send_errors >= 1
        assert link.recv(0.0) is None


def test_connect_failure_is_a_link_error_naming_the_address():
    port = free_tcp_port()  # nothing listens there
    with pytest.raises(LinkError, match=f"cannot connect to tcp 127.0.0.1:{port}"):
        TcpLink(("127.0.0.1", port), connect_timeout_s=1.0)
    with pytest.raises(LinkError, match=f"tcp 127.0.0.1:{port}"):
        open_link(f"tcp:127.0.0.1:{port}")
    with pytest.raises(LinkError, match="tcp:HOST:PORT"):
        open_link("carrier-pigeon:1")


def test_fly_tcp_without_a_vehicle_gives_one_line_and_exit_2():
    port = free_tcp_port()
    proc = subprocess.run([sys.executable, "-m", "nmpc_offboard", "fly", "--tcp", f"127.0.0.1:{port}",
                           "--estimator", "telemetry", "--horizon", "2", "--quiet"],
                          cwd=REPO_ROOT, env=child_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"cannot connect to tcp 127.0.0.1:{port}" in proc.stderr
    # one error line; with a cold cache the NMPC build announces its compilation before it
    lines = [ln for ln in proc.stderr.strip().splitlines() if " compil" not in ln]
    assert len(lines) == 1 and "Traceback" not in proc.stderr


# ---- serial ------------------------------------------------------------------------------------
@pytest.fixture
def pty_pair() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


def test_serial_link_decodes_frames_written_in_pieces_on_a_pty(pty_pair):
    master, device = pty_pair
    frames = [heartbeat_frame(), heartbeat_frame()]
    blob = b"".join(frames)
    with SerialLink(device, 115200) as link:
        assert link.is_stream and device in link.address
        os.write(master, blob[:7])
        codec = MavlinkCodec(255, 191)
        first = read_until(link, codec, 1, timeout_s=0.3)
        assert first == []  # half a header: kept, not decoded, not counted as garbage
        os.write(master, blob[7:])
        got = first + read_until(link, codec, 2)
        assert [m.frame for m in got] == frames and codec.stats.garbage_bytes == 0
        # and the other way: what the controller sends comes out of the master side
        assert link.send(frames[0])
        ready, _, _ = select.select([master], [], [], 2.0)
        assert ready and os.read(master, 4096) == frames[0]


def test_serial_errors_are_link_errors(tmp_path, monkeypatch):
    missing = str(tmp_path / "ttyNOPE")
    with pytest.raises(LinkError, match="cannot open serial .*ttyNOPE"):
        SerialLink(missing, 57600)
    monkeypatch.setitem(sys.modules, "serial", None)  # as if pyserial were not installed
    with pytest.raises(LinkError, match="pyserial is not installed"):
        SerialLink(missing, 57600)


# ---- end to end: fly --tcp through a TCP↔UDP relay to the UDP stub ------------------------------
class TcpUdpRelay(threading.Thread):
    """The controller's TCP server on one side, the stub's UDP peer on the other.

    TCP bytes are split into frames (``feed``) and sent one frame per datagram, as the stub
    expects; datagrams from the stub are written to the TCP stream as they are.
    """

    def __init__(self, udp_port: int):
        super().__init__(daemon=True)
        from nmpc_offboard.mavlink.transport import UdpLink

        self.udp = UdpLink.listen(("127.0.0.1", udp_port))
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.address = self.srv.getsockname()[:2]
        self.splitter = MavlinkCodec(0, 0)
        self.stop = threading.Event()

    def run(self) -> None:
        self.srv.settimeout(60.0)
        try:
            conn, _ = self.srv.accept()
        except OSError:
            return
        with conn:
            conn.setblocking(True)
            while not self.stop.is_set():
                ready, _, _ = select.select([conn, self.udp.fileno()], [], [], 0.1)
                if conn in ready:
                    data = conn.recv(4096)
                    if not data:
                        return
                    for m in self.splitter.feed(data):
                        self.udp.send(m.frame)
                if self.udp.fileno() in ready:
                    datagram = self.udp.recv(0.0)
                    if datagram:
                        conn.sendall(datagram)

    def close(self) -> None:
        self.stop.set()
        self.srv.close()
        self.join(timeout=5.0)
        self.udp.close()


def test_fly_over_tcp_completes_a_hover_logs_one_frame_per_record_and_replays(tmp_path):
    from flight_logs.reader import open_log

    udp_port = free_udp_port()
    relay = TcpUdpRelay(udp_port)
    relay.start()
    stub = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--udp", f"127.0.0.1:{udp_port}",
                             "--lockstep"], cwd=REPO_ROOT, env=child_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        host, port = relay.address
        proc = subprocess.run([sys.executable, "-m", "nmpc_offboard", "fly", "--tcp", f"{host}:{port}",
                               "--trajectory", "hover", "--duration", "1", "--lockstep", "--arm",
                               "--quiet", "--json", "--log", str(tmp_path)],
                              cwd=REPO_ROOT, env=child_env(), capture_output=True, text=True, timeout=120)
    finally:
        stub.kill()
        stub.wait(timeout=10)
        relay.close()
    assert proc.returncode == 0, proc.stderr[-800:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["exit_reason"] == "completed" and summary["ok"]
    assert summary["steps"] >= 9 and summary["rotor_bound_violations"] == 0
    assert summary["codec"]["truncated"] == 0 and summary["codec"]["garbage_bytes"] == 0
    logs = sorted(tmp_path.rglob("*.mcap"))
    assert logs, "no controller log"
    codec = MavlinkCodec(255, 191)
    with open_log(logs[-1]) as log:
        records = [m for m in log.messages("/mavlink/rx")]
    assert len(records) == summary["frames_rx"] > 0
    for rec in records:  # each record is exactly one whole frame
        data = bytes(rec.data)
        decoded = codec.decode(data)
        assert len(decoded) == 1 and decoded[0].frame == data
    # the loop takes a stream one frame at a time, as replay feeds the log: bit-identical replay
    replay = subprocess.run([sys.executable, "-m", "flight_logs", "replay", str(logs[-1]), "--json"],
                            cwd=REPO_ROOT, env=child_env(), capture_output=True, text=True, timeout=120)
    assert replay.returncode == 0, replay.stdout[-500:] + replay.stderr[-500:]
    result = json.loads(replay.stdout.strip().splitlines()[-1])
    assert result["identical"] and result["exit_reason"] == "completed"
    assert result["rx_frames_used"] == summary["frames_rx"]
