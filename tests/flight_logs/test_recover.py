"""Crash safety: a writer killed with SIGKILL leaves a file that ``recover`` turns into a valid,
indexed log missing at most about the last second."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from flight_logs import FlightLogWriter, topics
from flight_logs.errors import LogReadError
from flight_logs.reader import open_log
from flight_logs.recover import recover
from tests.support.processes import child_env

# Writes a message every ~2 ms with log_time = ns since start, and prints each log_time it has
# handed to the recorder (so the parent knows what the child believed was written).
CHILD = r"""
import sys, time
from flight_logs import FlightLogWriter
log = FlightLogWriter.create(sys.argv[1], role="stub", metadata={"seed": 1},
                             attachments={"params.toml": b"mass_kg = 0.65"})
t0 = time.monotonic_ns()
print("started", log.path, flush=True)
i = 0
while True:
    t_ns = time.monotonic_ns() - t0
    log.write_json("/sim/ground_truth", {"x": [i * 1e-3] * 12, "omega_rad_s": [225.7] * 4,
                                         "mode": "OFFBOARD"}, t_ns)
    log.write_mavlink("tx", bytes([0xFD, i % 256]) * 10, t_ns)
    print(t_ns, flush=True)
    i += 1
    time.sleep(0.002)
"""

MAX_LOSS_S = 1.25  # flush every 1.0 s, plus polling and scheduling slack on a shared machine


def test_sigkill_then_recover_loses_at_most_about_one_second(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE,
                            text=True, env=child_env())
    try:
        first = proc.stdout.readline().split()
        assert first[0] == "started", first
        path = Path(first[1])
        # 2.6 s: between two flushes (they come every 1.0 s from the start), so a real part of
        # a second is unflushed when the kill lands
        deadline = time.monotonic() + 2.6
        lines = []
        while time.monotonic() < deadline:
            lines.append(proc.stdout.readline())
        proc.send_signal(signal.SIGKILL)
        rest = (lines[-1] + proc.stdout.read()).split()
    finally:
        proc.kill()
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    last_reported_ns = int(rest[-1]) if rest else 0
    assert last_reported_ns > 2.3e9

    with pytest.raises(LogReadError, match="recover"):
        open_log(path)  # the indexed reader refuses the unfinished file ...
    report = recover(path)  # ... the stream reader salvages it
    assert report.output == path.with_name(path.stem + "-recovered.mcap")
    assert not report.had_footer and report.messages > 0
    lost_s = (last_reported_ns - report.last_log_time_ns) / 1e9
    print(f"SIGKILL after {last_reported_ns / 1e9:.2f} s: recovered {report.messages} messages, "
          f"lost the last {lost_s:.3f} s")
    assert 0 <= lost_s <= MAX_LOSS_S
    assert report.last_log_time_ns > 1.5e9  # the flushes at 1 s and 2 s are in

    with open_log(report.output) as log:
        assert log.verify() == report.messages
        counts = {c.topic: c.message_count for c in log.channels()}
        assert abs(counts[topics.SIM_GROUND_TRUTH] - counts["/mavlink/tx"]) <= 1
        assert log.metadata()["run"]["role"] == "stub"
        assert [a.name for a in log.attachments()] == ["params.toml"]
        times = [m.log_time_ns for m in log.messages(topics.SIM_GROUND_TRUTH)]
    assert times == sorted(times) and times[0] < 0.1e9  # nothing lost at the start


def test_recover_keeps_every_message_of_a_finished_log(tmp_path: Path) -> None:
    with FlightLogWriter.create(tmp_path, chunk_size=2048) as log:
        for i in range(500):
            log.write_json("/a", {"i": i}, i)
    out = tmp_path / "copy.mcap"
    report = recover(log.path, out)
    assert report.had_footer and report.messages == 500 and report.bad_chunks == 0
    with open_log(out) as r:
        assert [m.payload["i"] for m in r.messages("/a")] == list(range(500))


def test_recover_skips_a_damaged_chunk_and_keeps_the_others(tmp_path: Path) -> None:
    with FlightLogWriter.create(tmp_path, chunk_size=4096) as log:
        for i in range(2000):
            log.write_json("/a", {"i": i, "pad": "x" * 20}, i)
    with open(log.path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 4
    victim = chunks[3]
    data = bytearray(log.path.read_bytes())
    middle = victim.chunk_start_offset + victim.chunk_length // 2
    data[middle:middle + 16] = bytes(16)  # inside the chunk's compressed data
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    with open_log(broken) as r, pytest.raises(LogReadError, match="corrupt.*try: flight-log recover"):
        r.verify()
    report = recover(broken, tmp_path / "fixed.mcap")
    lost = victim.message_end_time - victim.message_start_time + 1  # log_time_ns == i
    assert report.bad_chunks == 1 and report.messages == 2000 - lost
    with open_log(report.output) as r:
        kept = [m.payload["i"] for m in r.messages("/a")]
    assert kept == [i for i in range(2000)
                    if not victim.message_start_time <= i <= victim.message_end_time]


@pytest.mark.parametrize("content", [b"", b"hello world, not an mcap file"])
def test_recover_refuses_empty_and_non_mcap_files(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(LogReadError) as info:
        recover(path)
    assert not info.value.recoverable and "try: flight-log recover" not in str(info.value)


def test_a_process_that_forgets_close_still_leaves_a_finished_file(tmp_path: Path) -> None:
    script = ("import sys\nfrom flight_logs import FlightLogWriter\n"
              "log = FlightLogWriter.create(sys.argv[1])\n"
              "for i in range(100):\n    log.write_json('/a', {'i': i}, i)\nprint(log.path)\n")
    result = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True,
                            text=True, env=child_env(), timeout=60)
    assert result.returncode == 0, result.stderr
    with open_log(result.stdout.strip()) as log:
        assert log.verify() == 100


def test_flush_makes_everything_so_far_recoverable_without_close(tmp_path: Path) -> None:
    log = FlightLogWriter.create(tmp_path, flush_interval_s=3600.0)
    try:
        for i in range(300):
            log.write_json("/a", {"i": i}, i)
        log.flush()
        deadline = time.monotonic() + 5.0
        while log.stats()["written"] < 300 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.1)  # the flush item follows the messages
        snapshot = tmp_path / "snapshot.mcap"
        snapshot.write_bytes(log.path.read_bytes())  # what a SIGKILL right now would leave
    finally:
        log.close()
    report = recover(snapshot, tmp_path / "out.mcap")
    assert report.messages == 300 and report.metadata == 1
