"""flight_logs.live: the drop-oldest queue, the sink that publishes what the log gets, the tee and
live-only recorders, the endpoint errors; flight_logs.playback: the recorded pace."""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from flight_logs.errors import UsageError
from flight_logs.live import LiveQueue, LiveView, LiveViewError
from flight_logs.playback import play_log
from flight_logs.reader import open_log
from flight_logs.tee import LiveRecorder
from flight_logs.topics import NMPC_SOLVER_STATS
from flight_logs.writer import FlightLogWriter
from tests.support.foxglove_client import connect_when_up
from tests.support.processes import REPO_ROOT

SAMPLE = REPO_ROOT / "flight_logs" / "samples" / "demo-rotors-controller.mcap"


def _entry(i: int, queued_ns: int = 0) -> tuple:
    return (f"/t/{i}", i, queued_ns, b"{}")


def test_a_full_queue_drops_its_oldest_entries_and_counts_them():
    q = LiveQueue(3)
    for i in range(5):
        q.put(_entry(i))
    assert q.dropped == 2 and len(q) == 3
    assert [q.take()[1] for _ in range(3)] == [2, 3, 4]  # the newest kept, in order
    assert q.take() is None and q.dropped == 2 and q.taken == 3


def test_the_queue_leaves_entries_younger_than_the_due_time():
    q = LiveQueue(4)
    q.put(_entry(0, queued_ns=100))
    q.put(_entry(1, queued_ns=200))
    assert q.take(due_before_ns=100) is None  # queued at 100: not before 100
    assert q.take(due_before_ns=150)[1] == 0 and q.take(due_before_ns=150) is None
    assert q.take()[1] == 1


def test_producers_never_block_and_the_counts_stay_exact_across_threads():
    q = LiveQueue(50)

    def produce() -> None:
        for i in range(2000):
            q.put(_entry(i))

    threads = [threading.Thread(target=produce) for _ in range(4)]
    for t in threads:
        t.start()
    taken = 0
    while any(t.is_alive() for t in threads) or len(q):
        taken += q.take() is not None
    for t in threads:
        t.join()
    assert q.put_count == 8000 and taken + q.dropped == 8000 and len(q) == 0


def test_a_queue_needs_room():
    with pytest.raises(UsageError):
        LiveQueue(0)


def _port_in_use() -> tuple[socket.socket, int]:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


def test_a_taken_port_or_a_foreign_host_is_a_live_view_error_naming_them():
    s, port = _port_in_use()
    with s, pytest.raises(LiveViewError, match=f"127.0.0.1:{port}: .*in use"):
        LiveView("127.0.0.1", port)
    with pytest.raises(LiveViewError, match="192.0.2.1:0"):  # TEST-NET-1: not this machine's
        LiveView("192.0.2.1", 0)
    with pytest.raises(LiveViewError, match="0 to 65535"):
        LiveView("127.0.0.1", 70000)


def test_a_client_gets_the_logged_bytes_of_every_channel_and_the_file_is_unchanged(tmp_path):
    with LiveView("127.0.0.1", 0, "test") as view:
        writer = FlightLogWriter.create(tmp_path)
        recorder = view.recorder(writer)
        assert recorder.writer is writer and recorder.path == writer.path
        client = connect_when_up(view.port, 10)
        recorder.write_json(NMPC_SOLVER_STATS, {"status": "ok", "solve_ms": 1.0, "iterations": 1}, 5)
        assert client.pump(lambda c: bool(c.subscriptions), 10)
        for k in range(20):
            recorder.write_json(NMPC_SOLVER_STATS, {"status": "ok", "solve_ms": 0.5 * k, "iterations": k},
                                1_000 + k)
            recorder.write_mavlink("rx", bytes([0xFD, k]), 2_000 + k)
        assert client.pump(lambda c: len(c.messages) >= 40, 10)
        recorder.close()
        client.close()
        stats = view.stats()
    with open_log(writer.path) as log:
        logged = {(m.topic, m.log_time_ns): m.data for m in log.messages()}
    assert all(logged[(topic, t)] == data for topic, t, data in client.messages)  # the same bytes
    advertised = {c.topic: c for c in client.channels.values()}
    assert advertised[NMPC_SOLVER_STATS].schema_name == "nmpc_offboard.SolverStats"
    assert (advertised["/mavlink/rx"].encoding, advertised["/mavlink/rx"].schema_name) == ("mavlink", "")
    assert stats["published"] == 41 and stats["dropped"] == 0 and stats["errors"] == 0


def test_without_a_log_the_view_alone_is_the_recorder_and_the_owner_can_publish_in_its_waits():
    with LiveView("127.0.0.1", 0) as view:
        recorder = view.recorder(None)
        assert isinstance(recorder, LiveRecorder) and recorder.writer is None and recorder.path is None
        recorder.owner_delay_s = 60.0  # the thread leaves the recent entries to the producer
        for k in range(10):
            recorder.write_log("info", f"line {k}", "test", 1_000 + k)
        time.sleep(0.1)
        assert view.sink.published == 0 and len(view.sink.queue) == 10
        assert recorder.write_queued(4) == 4 and recorder.write_queued(100) == 6
        assert recorder.write_queued(4) == 0 and view.sink.published == 10


class _Spy:
    """A Mirror that keeps what it gets, with the wall time of each message."""

    def __init__(self, clock) -> None:
        self.clock = clock
        self.declared: list[str] = []
        self.messages: list[tuple[float, str, int]] = []

    def declare(self, topic, encoding, schema_name, schema, metadata) -> None:
        assert schema is None or json.loads(schema)
        self.declared.append(topic)

    def put(self, topic, log_time_ns, publish_ns, data) -> None:
        self.messages.append((self.clock.now, topic, log_time_ns))


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def sleep(self, s: float) -> None:
        self.now += s

    def monotonic(self) -> float:
        return self.now


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_a_playback_hands_over_every_message_at_its_log_time_over_speed(speed):
    clock = _Clock()
    spy = _Spy(clock)
    ready = []
    with open_log(SAMPLE) as log:
        result = play_log(log, spy, speed, ready=lambda: ready.append(len(spy.messages)),
                          sleep=clock.sleep, monotonic=clock.monotonic)
        first = log.start_ns
        assert result.messages == log.message_count == len(spy.messages)
        assert sorted(spy.declared) == sorted(log.topics()) and ready == [0]  # all before the first
        assert result.log_duration_s == pytest.approx(log.duration_s)
    for wall_s, _, log_time_ns in spy.messages:
        assert wall_s <= (log_time_ns - first) / 1e9 / speed + 1e-9  # never late to the pace ...
        assert wall_s >= (log_time_ns - first) / 1e9 / speed - 0.0021  # ... nor early (by a sleep step)
    assert result.wall_s == pytest.approx(log.duration_s / speed, abs=0.003) and not result.interrupted


def test_a_playback_speed_must_be_positive():
    with open_log(SAMPLE) as log, pytest.raises(UsageError):
        play_log(log, _Spy(_Clock()), 0.0)
