"""Log directory faults during a flight: a full disk or a deleted log file is an error status
(said once, flagged, in the summary) while control goes on; nothing hangs or raises.

The disk is made "full" deterministically: the writer's file is wrapped so that writes past a
byte budget raise OSError(ENOSPC), exactly what the kernel does on a full file system.
"""

from __future__ import annotations

import errno
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from flight_logs import writer as writer_module
from flight_logs.errors import LogWriteError
from flight_logs.writer import FlightLogWriter
from nmpc_offboard.offboard.loop import OffboardConfig, OffboardLoop
from nmpc_offboard.offboard.telemetry import TelemetryEstimator
from nmpc_offboard.offboard.ticks import LockstepTicks
from nmpc_offboard.params import VehicleParams
from tests.support.fake_vehicle import (
    FakeClock,
    FakeController,
    FakeLink,
    FakeVehicle,
    FakeWire,
    HoldReference,
)

PARAMS = VehicleParams()
ENOSPC_TEXT = os.strerror(errno.ENOSPC)


class FullDisk:
    """A binary file that takes ``budget`` bytes, then fails every write and flush with ENOSPC."""

    def __init__(self, raw: Any, budget: int):
        self.raw = raw
        self.budget = budget
        self.failures = 0

    def write(self, data: Any) -> int:
        if len(data) > self.budget:
            self.failures += 1
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        self.budget -= len(data)
        return self.raw.write(data)

    def flush(self) -> None:
        self.raw.flush()

    def fileno(self) -> int:
        return self.raw.fileno()

    def tell(self) -> int:
        return self.raw.tell()

    def close(self) -> None:
        self.raw.close()


@pytest.fixture
def full_disk(monkeypatch: pytest.MonkeyPatch):
    """``FlightLogWriter.create`` gets a file with a byte budget (the budget is the argument)."""
    budget = {"bytes": 4096}
    opened: list[FullDisk] = []
    original = writer_module._open_new_file

    def open_full(out_dir: Path, role: str, start_time_ns: int):
        path, stream = original(out_dir, role, start_time_ns)
        opened.append(FullDisk(stream, budget["bytes"]))
        return path, opened[-1]

    monkeypatch.setattr(writer_module, "_open_new_file", open_full)

    def set_budget(n_bytes: int) -> list[FullDisk]:
        budget["bytes"] = n_bytes
        return opened

    return set_budget


def _wait_for(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


# ---- the writer ------------------------------------------------------------------------------------

def test_a_full_disk_becomes_the_writers_error_said_once_and_raised_at_close(tmp_path, full_disk):
    opened = full_disk(20_000)
    said: list[str] = []
    log = FlightLogWriter.create(tmp_path, chunk_size=2048, flush_interval_s=0.05, on_error=said.append)
    assert log.error is None
    for i in range(3000):  # ~100 kB of JSON through 2 kB chunks: the disk fills on the way
        log.write_json("/a", {"i": i, "pad": "x" * 20}, i)  # never raises at the producer
        if i % 100 == 0:
            time.sleep(0.005)
    assert _wait_for(lambda: log.error is not None)
    assert ENOSPC_TEXT in log.error and str(log.path) in log.error
    assert _wait_for(lambda: len(said) == 1)
    for i in range(100):  # after the failure: still no exception, messages dropped and counted
        log.write_json("/a", {"i": i}, 10_000 + i)
    t0 = time.monotonic()
    with pytest.raises(LogWriteError, match=ENOSPC_TEXT):
        log.close()
    assert time.monotonic() - t0 < 5.0  # no hang on a full disk
    assert said == [log.error] and opened[0].failures >= 1
    assert log.stats()["dropped"] > 0
    log.close()  # idempotent, does not raise twice


def test_a_log_file_deleted_under_the_writer_is_reported_as_an_error(tmp_path):
    said: list[str] = []
    log_dir = tmp_path / "logs"
    log = FlightLogWriter.create(log_dir, flush_interval_s=0.05, on_error=said.append)
    log.write_log("info", "before", "t", 1)
    os.unlink(log.path)
    os.rmdir(log_dir)  # the directory removed mid-flight
    log.write_log("info", "after", "t", 2)
    assert _wait_for(lambda: log.error is not None)
    assert "deleted" in log.error and said == [log.error]
    with pytest.raises(LogWriteError, match="deleted"):
        log.close()


def test_a_failing_error_callback_does_not_stop_the_writer_thread(tmp_path, full_disk):
    full_disk(3000)

    def broken(message: str) -> None:
        raise RuntimeError("callback bug")

    log = FlightLogWriter.create(tmp_path, chunk_size=1024, flush_interval_s=0.05, on_error=broken)
    for i in range(500):
        log.write_json("/a", {"i": i, "pad": "y" * 30}, i)
    assert _wait_for(lambda: log.error is not None)
    with pytest.raises(LogWriteError):
        log.close()


# ---- the offboard loop -----------------------------------------------------------------------------

def _loop_with(recorder: Any, duration_s: float = 3.0) -> tuple[OffboardLoop, list[str], list[str]]:
    clock = FakeClock()
    vehicle = FakeVehicle(clock, lockstep=True)
    config = OffboardConfig(arm=True, lockstep=True, duration_s=duration_s)
    statuses: list[str] = []
    warnings: list[str] = []
    loop = OffboardLoop(config, FakeLink(vehicle, clock), FakeWire(), TelemetryEstimator(),
                        FakeController(PARAMS, clock), HoldReference(), PARAMS, recorder, clock,
                        on_status=statuses.append, address=FakeLink.description,
                        on_warning=warnings.append)
    return loop, statuses, warnings


class FailingRecorder:
    """A recorder whose disk fills after ``after_calls`` writes (as FlightLogWriter reports it)."""

    def __init__(self, after_calls: int):
        self.after_calls = after_calls
        self.calls = 0
        self.error: str | None = None

    def _write(self, *args: Any, **kwargs: Any) -> None:
        self.calls += 1
        if self.calls >= self.after_calls and self.error is None:
            self.error = f"cannot write /logs/controller.mcap: {ENOSPC_TEXT}"

    write_mavlink = write_json = write_pose = write_poses = write_log = _write

    def close(self) -> None:
        if self.error:
            raise LogWriteError("/logs/controller.mcap", ENOSPC_TEXT)


def test_the_loop_flies_on_when_the_log_fails_and_says_so_once_on_status_and_summary():
    recorder = FailingRecorder(after_calls=300)  # mid-flight
    loop, statuses, warnings = _loop_with(recorder)
    summary = loop.run()
    assert summary["exit_reason"] == "completed" and summary["ok"]
    assert summary["steps"] >= 29  # the whole 3 s mission was flown
    assert summary["log_error"] == recorder.error
    assert len(warnings) == 1 and ENOSPC_TEXT in warnings[0] and "control continues" in warnings[0]
    assert any("LOG-ERROR" in s for s in statuses)
    assert "LOG-ERROR" not in statuses[0]  # only once it happened


def test_a_healthy_log_leaves_no_error_in_the_summary():
    loop, statuses, warnings = _loop_with(FailingRecorder(after_calls=10**9), duration_s=1.0)
    summary = loop.run()
    assert summary["log_error"] is None and warnings == []
    assert not any("LOG-ERROR" in s for s in statuses)


def test_the_loop_with_a_real_writer_on_a_full_disk_completes_and_reports_enospc(tmp_path, full_disk):
    full_disk(200)  # the fake link's frames are objects, not bytes: the run metadata fills it
    recorder = FlightLogWriter.create(tmp_path, chunk_size=4096, flush_interval_s=0.02)
    loop, _statuses, warnings = _loop_with(recorder, duration_s=3.0)
    orig_tick = loop.tick

    def slowed_tick() -> None:  # give the writer thread real time to reach the full disk
        orig_tick()
        time.sleep(0.005)

    loop.tick = slowed_tick  # type: ignore[method-assign]
    summary = loop.run()
    assert summary["exit_reason"] == "completed"
    assert summary["log_error"] is not None and ENOSPC_TEXT in summary["log_error"]
    assert len(warnings) == 1
    with pytest.raises(LogWriteError):
        recorder.close()


def test_fly_close_recorder_turns_a_close_failure_into_a_message():
    from nmpc_offboard.cli.fly import close_recorder

    bad = FailingRecorder(after_calls=0)
    bad._write()
    assert ENOSPC_TEXT in (close_recorder(bad) or "")
    assert close_recorder(FailingRecorder(after_calls=10**9)) is None


# ---- the stub ----------------------------------------------------------------------------------------

def test_the_stub_runs_on_with_a_full_disk_warns_once_and_reports_it(tmp_path, full_disk, capsys):
    from sitl_stub.cli import main

    full_disk(20_000)
    # the stub sends to a port nobody listens on: it runs its 1.5 s of real time regardless
    rc = main(["--udp", "127.0.0.1:9", "--log", str(tmp_path), "--duration", "1.5"])
    err = capsys.readouterr().err
    assert rc == 0
    assert "Traceback" not in err
    warnings = [ln for ln in err.splitlines() if "warning: flight log failed" in ln]
    assert len(warnings) == 1 and ENOSPC_TEXT in warnings[0]
    stats = json.loads(err.strip().splitlines()[-1].split("; ", 1)[1])
    assert ENOSPC_TEXT in stats["log_error"]
    assert stats["frames_sent"] > 100  # it kept sending telemetry after the disk filled


def test_threads_are_not_left_behind(tmp_path, full_disk):
    full_disk(1000)
    before = threading.active_count()
    log = FlightLogWriter.create(tmp_path, chunk_size=512, flush_interval_s=0.02)
    for i in range(200):
        log.write_json("/a", {"i": i}, i)
    with pytest.raises(LogWriteError):
        log.close()
    assert threading.active_count() == before


# ---- at start ------------------------------------------------------------------------------------------

def test_an_unwritable_log_directory_is_one_line_and_exit_2_before_flying(tmp_path, capsys):
    from nmpc_offboard.cli import main as controller_main
    from sitl_stub.cli import main as stub_main

    blocker = tmp_path / "file"
    blocker.write_text("x")  # a directory below a file cannot be created, even by root
    rc = controller_main(["fly", "--udp", "127.0.0.1:0", "--log", str(blocker / "logs"),
                          "--heartbeat-timeout", "1", "--quiet", "--estimator", "telemetry"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert err.strip().splitlines() == [f"nmpc-offboard: error: --log {blocker / 'logs'}: cannot write "
                                        f"{blocker / 'logs'}: Not a directory"]
    rc = stub_main(["--udp", "127.0.0.1:9", "--log", str(blocker / "logs"), "--duration", "0.1"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Not a directory" in err


def test_lockstep_waiting_writes_the_log_until_a_datagram_arrives() -> None:
    """While nothing has arrived the loop writes a batch of queued records, looks at the socket
    again, and blocks only when nothing is left to write."""
    loop, _, _ = _loop_with(FailingRecorder(after_calls=10**9))
    ticks = loop.ticks
    assert isinstance(ticks, LockstepTicks)
    calls: list[tuple] = []
    arrivals = iter([False, False, True])
    loop.log.write_idle = lambda: calls.append(("write",)) or 4
    assert ticks.receive_or_write_log(lambda t: calls.append(("rx", t)) or next(arrivals), loop.port, 0.05)
    assert calls == [("rx", 0.0), ("write",), ("rx", 0.0), ("write",), ("rx", 0.0)]
    calls.clear()
    loop.log.write_idle = lambda: calls.append(("write",)) or 0  # nothing queued
    assert ticks.receive_or_write_log(lambda t: calls.append(("rx", t)) or False, loop.port, 0.05) is False
    assert calls == [("rx", 0.0), ("write",), ("rx", 0.05)]


def test_a_lockstep_loop_shares_the_writing_and_the_log_is_complete(tmp_path: Path) -> None:
    from flight_logs.deferred import OWNER_DELAY_S
    from flight_logs.reader import open_log

    log = FlightLogWriter.create(tmp_path)
    loop, _, _ = _loop_with(log, duration_s=2.0)
    assert log.owner_delay_s == OWNER_DELAY_S  # the writer thread leaves the loop the fresh records
    summary = loop.run()
    log.close()
    assert summary["exit_reason"] == "completed" and summary["log_error"] is None
    with open_log(log.path) as r:
        assert r.verify() == log.stats()["written"] > 100
        stamps = [m.log_time_ns for m in r.messages("/nmpc/solver_stats")]
    assert len(stamps) >= 19 and stamps == sorted(stamps)


def test_a_failing_idle_write_is_counted_not_raised() -> None:
    from nmpc_offboard.offboard.flightrecord import TickRecorder

    class Broken(FailingRecorder):
        def write_queued(self, n: int) -> int:
            raise OSError("no")

    rec = TickRecorder(Broken(after_calls=10**9), defer=True)
    assert rec.write_idle() == 0 and rec.errors == 1
    assert TickRecorder(FailingRecorder(after_calls=10**9), defer=True).write_idle() == 0  # no queue


def test_a_log_backlog_is_written_over_several_waits() -> None:
    """With records always left to write and nothing arriving, a wait returns after
    IDLE_WRITE_ROUNDS batches without blocking: the loop's timeouts and repeats still run."""
    from flight_logs.deferred import IDLE_WRITE_ROUNDS, receive_while_writing

    calls: list[tuple] = []
    got = receive_while_writing(lambda t: calls.append(("rx", t)) or None,
                                lambda: calls.append(("write",)) or 4, 0.05)
    assert got is None and ("rx", 0.05) not in calls
    assert calls.count(("write",)) == IDLE_WRITE_ROUNDS
    assert receive_while_writing(lambda t: b"", lambda: 4, 0.05) == b""  # an empty datagram is one
