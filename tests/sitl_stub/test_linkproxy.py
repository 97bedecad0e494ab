"""The lossy loopback link proxy: rates, delays, reordering, cuts, bounds, shutdown, loopback only."""

from __future__ import annotations

import itertools
import math
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from nmpc_offboard.errors import LinkError
from nmpc_offboard.mavlink.transport import UdpLink
from sitl_stub.link_faults import DOWN, UP, FaultSchedule, LinkFaults
from sitl_stub.linkproxy import LinkProxy
from tests.support.processes import child_env

PACKET = struct.Struct("<Id")  # sequence number, send time (monotonic s)


def _pair(faults: LinkFaults, seed: int = 0, **kw: object) -> tuple[LinkProxy, UdpLink, UdpLink]:
    controller = UdpLink.listen(("127.0.0.1", 0))
    proxy = LinkProxy(controller.local_address, faults=faults, seed=seed, **kw).start()
    vehicle = UdpLink.connect(proxy.listen_address)
    return proxy, vehicle, controller


def _close(*things: object) -> None:
    for t in things:
        t.close()  # type: ignore[attr-defined]


def _drain(link: UdpLink, out: list[tuple[int, float, float]], timeout_s: float = 0.0) -> None:
    data = link.recv(timeout_s)
    while data is not None:
        seq, sent = PACKET.unpack(data)
        out.append((seq, sent, time.monotonic()))
        data = link.recv(0.0)


def _stream(vehicle: UdpLink, controller: UdpLink, n: int, gap_s: float, settle_s: float,
            burst: int = 1) -> list[tuple[int, float, float]]:
    """Send n numbered datagrams (``burst`` at a time, bursts ``gap_s`` apart); collect arrivals."""
    got: list[tuple[int, float, float]] = []
    t0 = time.monotonic()
    for i in range(n):
        vehicle.send(PACKET.pack(i, time.monotonic()))
        if (i + 1) % burst == 0:
            next_s = t0 + (i + 1) // burst * gap_s
            while True:
                left = next_s - time.monotonic()
                _drain(controller, got, max(0.0, left))
                if left <= 0:
                    break
    end = time.monotonic() + settle_s
    while time.monotonic() < end:
        _drain(controller, got, 0.02)
    return got


def _binomial_ok(count: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


# ---- the schedule alone ------------------------------------------------------------------------
def test_schedule_is_a_function_of_seed_direction_and_index():
    f = LinkFaults(loss=0.3, latency_s=0.02, jitter_s=0.01, duplicate=0.2, reorder=0.1)
    a, b, c = FaultSchedule(f, 7), FaultSchedule(f, 7), FaultSchedule(f, 8)
    fa = [a.fate(UP) for _ in range(500)]
    # Interleaving the other direction does not shift the schedule of this one.
    fb = []
    for _ in range(500):
        b.fate(DOWN)
        fb.append(b.fate(UP))
    fc = [c.fate(UP) for _ in range(500)]
    assert fa == fb
    assert fa != fc


def test_schedule_rates_match_configuration():
    n = 20_000
    f = LinkFaults(loss=0.05, latency_s=0.02, jitter_s=0.01, duplicate=0.03, reorder=0.02)
    s = FaultSchedule(f, 1)
    fates = [s.fate(UP) for _ in range(n)]
    lost = sum(not x.delays_s for x in fates)
    dups = sum(len(x.delays_s) == 2 for x in fates)
    held = sum(x.held_back for x in fates)
    assert _binomial_ok(lost, n, 0.05)
    assert _binomial_ok(dups, n - lost, 0.03)
    assert _binomial_ok(held, n - lost, 0.02)
    plain = np.array([x.delays_s[0] for x in fates if x.delays_s and not x.held_back])
    assert plain.min() >= 0.01 - 1e-12 and plain.max() <= 0.03 + 1e-12
    assert abs(plain.mean() - 0.02) < 0.0005  # uniform on [0.01, 0.03]


def test_bad_fault_values_are_refused_with_the_field_name():
    with pytest.raises(ValueError, match="loss"):
        LinkFaults(loss=1.5)
    with pytest.raises(ValueError, match="jitter_s"):
        LinkFaults(jitter_s=math.nan)


# ---- through real sockets ----------------------------------------------------------------------
def test_measured_loss_and_duplication_follow_the_seeded_schedule_exactly():
    n, faults, seed = 2000, LinkFaults(loss=0.2, duplicate=0.1), 3
    proxy, vehicle, controller = _pair(faults, seed)
    try:
        got = _stream(vehicle, controller, n, gap_s=0.005, settle_s=0.3, burst=20)
        stats = proxy.stats()["up"]
    finally:
        _close(proxy, vehicle, controller)
    expected = FaultSchedule(faults, seed)
    want = np.array([len(expected.fate(UP).delays_s) for _ in range(n)])
    have = np.bincount([seq for seq, _, _ in got], minlength=n)
    assert stats["received"] == n
    assert np.array_equal(have, want)  # nothing lost by the OS, nothing invented
    assert _binomial_ok(int(np.sum(want == 0)), n, 0.2)
    assert _binomial_ok(int(np.sum(want == 2)), int(np.sum(want > 0)), 0.1)
    assert stats["lost"] == int(np.sum(want == 0)) and stats["duplicated"] == int(np.sum(want == 2))
    assert stats["delivered"] == len(got)


def test_latency_and_jitter_stay_within_their_bounds():
    proxy, vehicle, controller = _pair(LinkFaults(latency_s=0.03, jitter_s=0.01))
    try:
        got = _stream(vehicle, controller, 80, gap_s=0.005, settle_s=0.2)
    finally:
        _close(proxy, vehicle, controller)
    delay = np.array([rx - tx for _, tx, rx in got])
    assert len(delay) == 80
    assert delay.min() >= 0.02 - 0.001  # never earlier than latency − jitter
    assert 0.022 <= float(np.median(delay)) <= 0.06  # centred on the latency (+ scheduling)
    assert np.percentile(delay, 90) <= 0.04 + 0.06  # latency + jitter + loaded-machine slack


def test_jitter_larger_than_the_gap_reorders_and_no_jitter_keeps_order():
    proxy, vehicle, controller = _pair(LinkFaults(latency_s=0.01, jitter_s=0.01))
    try:
        jittered = [seq for seq, _, _ in _stream(vehicle, controller, 200, 0.002, 0.15, burst=2)]
    finally:
        _close(proxy, vehicle, controller)
    proxy, vehicle, controller = _pair(LinkFaults(latency_s=0.01))
    try:
        steady = [seq for seq, _, _ in _stream(vehicle, controller, 200, 0.002, 0.15, burst=2)]
    finally:
        _close(proxy, vehicle, controller)
    inversions = sum(b < a for a, b in itertools.pairwise(jittered))
    assert sorted(jittered) == list(range(200))
    assert inversions >= 10
    assert steady == list(range(200))


def test_held_back_datagrams_arrive_after_their_successors():
    proxy, vehicle, controller = _pair(LinkFaults(reorder=0.2, reorder_delay_s=0.15), seed=5)
    try:
        got = [seq for seq, _, _ in _stream(vehicle, controller, 200, 0.002, 0.4)]
        held = proxy.stats()["up"]["reordered"]
    finally:
        _close(proxy, vehicle, controller)
    assert sorted(got) == list(range(200))
    assert held > 10 and sum(b < a for a, b in itertools.pairwise(got)) >= held // 2


def test_a_cut_drops_everything_for_its_duration_then_the_link_returns():
    proxy, vehicle, controller = _pair(LinkFaults())
    got: list[tuple[int, float, float]] = []
    sent: list[tuple[int, float]] = []
    try:
        t0 = time.monotonic()
        cut_at, cut_s = t0 + 0.3, 0.4
        i = 0
        while time.monotonic() < t0 + 1.0:
            now = time.monotonic()
            if now >= cut_at and not proxy.is_cut and i and sent[-1][1] < cut_at:
                proxy.cut(cut_s)
                cut_at = now
            vehicle.send(PACKET.pack(i, now))
            sent.append((i, now))
            i += 1
            _drain(controller, got, 0.005)
        _drain(controller, got, 0.1)
    finally:
        _close(proxy, vehicle, controller)
    arrived = {seq for seq, _, _ in got}
    margin = 0.05  # sender stamp vs the proxy's receive time, on a loaded machine
    during = [s for s, t in sent if cut_at + margin < t < cut_at + cut_s - margin]
    outside = [s for s, t in sent if t < cut_at - margin or t > cut_at + cut_s + margin]
    assert len(during) >= 5 and len(outside) >= 10  # enough traffic on either side (loaded machine)
    assert not arrived.intersection(during)
    assert set(outside) <= arrived


def test_a_cut_also_loses_datagrams_in_flight():
    proxy, vehicle, controller = _pair(LinkFaults(latency_s=0.1))
    try:
        for i in range(10):
            vehicle.send(PACKET.pack(i, time.monotonic()))
        time.sleep(0.02)
        proxy.cut(0.3)
        got = _stream(vehicle, controller, 0, 0.0, 0.25)
        stats = proxy.stats()["up"]
    finally:
        _close(proxy, vehicle, controller)
    assert got == [] and stats["cut"] == 10


def test_replies_go_back_to_the_vehicle_with_their_own_faults():
    controller = UdpLink.listen(("127.0.0.1", 0))
    proxy = LinkProxy(controller.local_address, faults=LinkFaults(),
                      faults_down=LinkFaults(loss=1.0)).start()
    vehicle = UdpLink.connect(proxy.listen_address)
    try:
        vehicle.send(b"hello")
        assert controller.recv(1.0) == b"hello"
        assert controller.peer == proxy.controller_side_address
        proxy.set_faults(LinkFaults(), LinkFaults(loss=1.0))
        controller.send(b"lost")
        assert vehicle.recv(0.1) is None
        proxy.set_faults(LinkFaults())
        controller.send(b"reply")
        assert vehicle.recv(1.0) == b"reply"
        time.sleep(0.05)  # the counter is updated just after the send
        stats = proxy.stats()
    finally:
        _close(proxy, vehicle, controller)
    assert stats["down"]["lost"] == 1 and stats["down"]["delivered"] == 1


def test_the_delay_line_is_bounded():
    proxy, vehicle, controller = _pair(LinkFaults(latency_s=0.2), max_queue=10)
    try:
        for i in range(50):
            vehicle.send(PACKET.pack(i, 0.0))
        time.sleep(0.1)
        stats = proxy.stats()["up"]
        got = _stream(vehicle, controller, 0, 0.0, 0.3)
    finally:
        _close(proxy, vehicle, controller)
    assert stats["overflow"] == 40 and len(got) == 10


def test_close_stops_the_thread_promptly_and_is_idempotent():
    proxy, vehicle, controller = _pair(LinkFaults(latency_s=5.0))
    vehicle.send(b"x")
    t0 = time.monotonic()
    proxy.close()
    assert time.monotonic() - t0 < 0.5
    assert proxy._thread is not None and not proxy._thread.is_alive()
    proxy.close()
    _close(vehicle, controller)


@pytest.mark.parametrize("target, listen", [(("10.1.2.3", 9), ("127.0.0.1", 0)),
                                             (("127.0.0.1", 9), ("0.0.0.0", 0)),
                                             (("example.com", 9), ("127.0.0.1", 0))])
def test_only_loopback_addresses_are_accepted(target, listen):
    with pytest.raises(LinkError, match="loopback only"):
        LinkProxy(target, listen)


def test_cli_relays_then_prints_its_counters_and_refuses_bad_options():
    controller = UdpLink.listen(("127.0.0.1", 0))
    try:
        port = controller.local_address[1]
        proc = subprocess.Popen([sys.executable, "-m", "sitl_stub.linkproxy", "--listen", "127.0.0.1:0",
                                 "--target", f"127.0.0.1:{port}", "--duration", "1.5", "--seed", "1"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=child_env())
        try:
            first = proc.stdout.readline()  # type: ignore[union-attr]
            addr = first.split("vehicle side ")[1].split(" ")[0]
            host, p = addr.rsplit(":", 1)
            with UdpLink.connect((host, int(p))) as v:
                v.send(b"ping")
                assert controller.recv(1.0) == b"ping"
            out, err = proc.communicate(timeout=5)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    finally:
        controller.close()
    assert proc.returncode == 0, err
    assert '"received": 1' in out
    bad = subprocess.run([sys.executable, "-m", "sitl_stub.linkproxy", "--loss", "-1"],
                         capture_output=True, text=True, env=child_env(), timeout=20)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "loss" in bad.stderr and "Traceback" not in bad.stderr
