"""flight_logs writer + reader: every channel round-trips, frames byte-exact, JSON valid."""

from __future__ import annotations

import json
import os
import re
import threading
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

import flight_logs
from flight_logs import FlightLogWriter, NullRecorder, Recorder, sink, topics
from flight_logs.errors import LogWriteError, PayloadError
from flight_logs.reader import open_log
from tests.support.flight_log_data import STEPS, write_flight

Flight = tuple[Path, Path, dict]


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    return write_flight(tmp_path_factory.mktemp("flight"))


def test_file_name_has_role_utc_time_and_pid(flight: Flight) -> None:
    ctl, stub, _ = flight
    assert re.fullmatch(rf"controller-\d{{8}}-\d{{6}}-{os.getpid()}\.mcap", ctl.name)
    assert re.fullmatch(rf"stub-\d{{8}}-\d{{6}}-{os.getpid()}(-\d+)?\.mcap", stub.name)


def test_every_channel_round_trips_with_its_count(flight: Flight) -> None:
    ctl, stub, _ = flight
    with open_log(ctl) as log:
        counts = {c.topic: c.message_count for c in log.channels()}
        assert counts == {
            "/mavlink/rx": STEPS, "/mavlink/rx/ATTITUDE": STEPS, "/mavlink/tx": STEPS,
            "/mavlink/tx/HIL_ACTUATOR_CONTROLS": STEPS, topics.ESTIMATOR_STATE: STEPS,
            topics.NMPC_REFERENCE: STEPS, topics.NMPC_PREDICTION: STEPS, topics.NMPC_SOLVER_STATS: STEPS,
            topics.ESTIMATOR_POSE: STEPS, topics.NMPC_PREDICTED_PATH: STEPS, topics.LOG: 3}
        assert log.verify() == sum(counts.values())
        assert log.duration_s == pytest.approx((STEPS - 1) * 0.02)
    with open_log(stub) as log:
        assert {c.topic for c in log.channels()} == {
            "/mavlink/tx", "/mavlink/tx/ATTITUDE", "/mavlink/rx", "/mavlink/rx/HIL_ACTUATOR_CONTROLS",
            topics.SIM_GROUND_TRUTH, topics.SIM_POSE}


def test_raw_frames_are_byte_exact_and_decode_with_pymavlink(flight: Flight) -> None:
    ctl, _, sent = flight
    with open_log(ctl) as log:
        rx = [m.data for m in log.messages("/mavlink/rx")]
        tx = [m.data for m in log.messages("/mavlink/tx")]
        decoded_rx = [m.payload for m in log.messages("/mavlink/rx/ATTITUDE")]
        channel = next(c for c in log.channels() if c.topic == "/mavlink/rx")
    assert rx == sent["rx_frames"] and tx == sent["tx_frames"]
    assert channel.message_encoding == "mavlink" and channel.schema_name is None
    parser = mavlink.MAVLink(None)
    msgs = [parser.decode(bytearray(frame)) for frame in rx]
    assert all(m.get_type() == "ATTITUDE" for m in msgs)
    # the decoded JSON channel carries the same fields as pymavlink's decoding of the raw bytes
    for m, payload in zip(msgs, decoded_rx, strict=True):
        assert payload["time_boot_ms"] == m.time_boot_ms
        assert payload["yaw"] == pytest.approx(m.yaw)
    hil = parser.decode(bytearray(tx[5]))
    assert hil.get_type() == "HIL_ACTUATOR_CONTROLS" and hil.get_srcSystem() == 255


def test_every_json_message_validates_against_its_channel_schema(flight: Flight) -> None:
    for path in flight[:2]:
        with open_log(path) as log:
            validators = {c.topic: jsonschema.Draft202012Validator(c.schema) for c in log.channels()
                          if c.message_encoding == "json"}
            assert validators, "no JSON channels"
            for schema in (c.schema for c in log.channels() if c.schema):
                jsonschema.Draft202012Validator.check_schema(schema)
            checked = 0
            for m in log.messages(list(validators)):
                validators[m.topic].validate(m.payload)
                checked += 1
            assert checked > 0


def test_foxglove_channels_use_the_well_known_schema_names_and_fields(flight: Flight) -> None:
    ctl, _, _ = flight
    with open_log(ctl) as log:
        names = {c.topic: c.schema_name for c in log.channels()}
        assert names[topics.ESTIMATOR_POSE] == "foxglove.PoseInFrame"
        assert names[topics.NMPC_PREDICTED_PATH] == "foxglove.PosesInFrame"
        assert names[topics.LOG] == "foxglove.Log"
        pose = next(log.messages(topics.ESTIMATOR_POSE)).payload
        path = next(log.messages(topics.NMPC_PREDICTED_PATH)).payload
        line = next(log.messages(topics.LOG)).payload
    assert pose["frame_id"] == "world" and set(pose["pose"]["orientation"]) == {"x", "y", "z", "w"}
    assert pose["pose"]["orientation"]["w"] == 1.0  # input was w, x, y, z = 1, 0, 0, 0
    assert len(path["poses"]) == 11
    assert line["level"] == 2 and line["message"] == "step 0" and line["name"] == "nmpc"
    assert pose["timestamp"] == {"sec": 0, "nsec": 0}


def test_json_has_no_nan_and_stamps_are_sec_nsec(flight: Flight) -> None:
    ctl, _, _ = flight
    with open_log(ctl) as log:
        msgs = list(log.messages(topics.ESTIMATOR_STATE))
        stats = next(log.messages(topics.NMPC_SOLVER_STATS)).payload
    for m in msgs:
        json.loads(m.data, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
        assert m.payload["stamp"] == {"sec": m.log_time_ns // 10**9, "nsec": m.log_time_ns % 10**9}
    assert msgs[3].payload["P_diag"][0] is None and msgs[4].payload["P_diag"][0] == 1e-3
    assert len(msgs[0].payload["x"]) == 12
    assert stats["iterations"] == 1 and stats["status"] == "OK"  # numpy int64 accepted


def test_log_time_is_callers_and_publish_time_is_wall_clock(flight: Flight) -> None:
    ctl, _, _ = flight
    with open_log(ctl) as log:
        msgs = list(log.messages(topics.ESTIMATOR_STATE))
        start_ns = int(log.metadata()["run"]["start_time_ns"])
    assert [m.log_time_ns for m in msgs] == [k * 20_000_000 for k in range(STEPS)]
    assert all(start_ns <= m.publish_time_ns < start_ns + 60 * 10**9 for m in msgs)
    assert [m.sequence for m in msgs] == list(range(1, STEPS + 1))


def test_run_metadata_and_attachments(flight: Flight) -> None:
    ctl, _, _ = flight
    with open_log(ctl) as log:
        run = log.metadata()["run"]
        attachments = log.attachments()
    for key in ("role", "python", "numpy", "casadi", "pymavlink", "mcap", "hostname", "pid", "start_time"):
        assert run[key], key
    assert run["role"] == "controller" and run["pid"] == str(os.getpid())
    assert run["seed"] == "7" and json.loads(run["config"]) == {"horizon": 10, "weights": [1.0, 2.0]}
    assert [(a.name, a.media_type, a.data) for a in attachments] == [
        ("params.toml", "application/toml", b"mass_kg = 0.65\n")]


def test_explicit_schema_and_derived_schema(tmp_path: Path) -> None:
    custom = {"type": "object", "properties": {"v": {"type": "number"}}, "required": ["v"]}
    with FlightLogWriter.create(tmp_path) as log:
        log.write_json("/custom/explicit", {"v": 1.5}, 1, schema_name="my.Explicit", schema=custom)
        log.write_json("/custom/derived", {"a": np.float32(2.0), "b": [1, 2], "c": {"d": "s"},
                                           "e": True, "f": float("inf")}, 2)
        log.write_json("/custom/derived", {"a": float("nan"), "b": [], "c": {"d": "t"}, "e": False,
                                           "f": 3.0}, 3)
    with open_log(log.path) as r:
        chans = {c.topic: c for c in r.channels()}
        assert chans["/custom/explicit"].schema_name == "my.Explicit"
        assert chans["/custom/explicit"].schema == custom
        assert chans["/custom/derived"].schema_name == "custom.derived"
        validator = jsonschema.Draft202012Validator(chans["/custom/derived"].schema)
        payloads = [m.payload for m in r.messages("/custom/derived")]
    for p in payloads:
        validator.validate(p)
    assert payloads[0]["f"] is None and payloads[1]["a"] is None and payloads[0]["a"] == 2.0
    with pytest.raises(jsonschema.ValidationError):
        validator.validate({"a": "not a number"})


def test_decoded_messages_with_nan_log_the_same_json_as_the_converting_path(tmp_path: Path) -> None:
    """The first NaN-carrying ODOMETRY fails the fast path; the next ones of that type take the
    flat conversion directly, finite ones included: every record is the converting path's."""
    from flight_logs.encoding import encode_json, stamp_from_ns, to_json_value

    nan = float("nan")
    sent = [{"x": 1.0, "pose_covariance": [nan] + [0.0] * 20, "q": [1.0, 0.0, 0.0, 0.0]},
            {"x": float("inf"), "pose_covariance": [nan] * 21, "q": [1.0, 0.0, 0.0, 0.0]},
            {"x": 2.0, "pose_covariance": [0.5] * 21, "q": [1.0, 0.0, 0.0, 0.0]}]
    with FlightLogWriter.create(tmp_path) as log:
        for k, fields in enumerate(sent):
            log.write_mavlink("rx", b"\xfd", 10 + k, dict(fields), "ODOMETRY")
    with open_log(log.path) as r:
        records = [m.data for m in r.messages("/mavlink/rx/ODOMETRY")]
    expected = [encode_json(to_json_value({**f, "stamp": stamp_from_ns(10 + k)}))
                for k, f in enumerate(sent)]
    assert records == expected


def test_bad_payloads_raise_payload_error(tmp_path: Path) -> None:
    with FlightLogWriter.create(tmp_path) as log:
        with pytest.raises(PayloadError, match="direction"):
            log.write_mavlink("up", b"\xfd", 0)
        with pytest.raises(PayloadError, match="log_time_ns"):
            log.write_json("/a", {}, -1)
        with pytest.raises(PayloadError, match="log_time_ns"):
            log.write_json("/a", {}, 1.5)
        with pytest.raises(PayloadError, match="cannot encode"):
            log.write_json("/a", {"o": object()}, 0)
        with pytest.raises(PayloadError, match="level"):
            log.write_log("loud", "m", "n", 0)
        with pytest.raises(PayloadError, match="finite"):
            log.write_pose("/p", (np.nan, 0, 0), (1, 0, 0, 0), "world", 0)
        with pytest.raises(PayloadError, match="msg_name"):
            log.write_mavlink("rx", b"\xfd", 0, decoded={"x": 1}, msg_name="bad name")


def test_directory_below_a_file_gives_log_write_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(LogWriteError, match="cannot write"):
        FlightLogWriter.create(blocker / "sub")


def test_read_only_directory_gives_log_write_error(tmp_path: Path) -> None:
    readonly = tmp_path / "ro"
    readonly.mkdir()
    readonly.chmod(0o500)
    try:
        if os.access(readonly, os.W_OK):  # root ignores permissions
            pytest.skip("running as root: permission bits are not enforced")
        with pytest.raises(LogWriteError):
            FlightLogWriter.create(readonly)
    finally:
        readonly.chmod(0o700)


def test_two_writers_in_one_second_get_distinct_files(tmp_path: Path) -> None:
    with FlightLogWriter.create(tmp_path) as a, FlightLogWriter.create(tmp_path) as b:
        assert a.path != b.path


def test_close_is_idempotent_and_later_writes_are_dropped(tmp_path: Path) -> None:
    log = FlightLogWriter.create(tmp_path)
    log.write_log("info", "one", "t", 1)
    log.close()
    log.close()
    log.write_log("info", "two", "t", 2)
    assert log.stats()["dropped"] == 1 and log.stats()["written"] == 1
    with open_log(log.path) as r:
        assert [m.payload["message"] for m in r.messages("/log")] == ["one"]


def test_full_queue_counts_drops_instead_of_blocking(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    release = threading.Event()
    original = sink.LogSink._drain

    def stalled_drain(self: sink.LogSink) -> None:
        release.wait(5.0)  # the disk "hangs" until released
        original(self)

    monkeypatch.setattr(sink.LogSink, "_drain", stalled_drain)
    log = FlightLogWriter.create(tmp_path, max_queued=50)
    for i in range(200):
        log.write_json("/a", {"i": i}, i)
    stats = log.stats()
    assert stats["queued"] == 50 - 2 and stats["dropped"] == 200 - 48  # run metadata + channel queued first
    release.set()
    log.close()
    with open_log(log.path) as r:
        assert [m.payload["i"] for m in r.messages("/a")] == list(range(48))


def test_concurrent_producers_of_a_new_topic_lose_nothing(tmp_path: Path) -> None:
    with FlightLogWriter.create(tmp_path) as log:
        def produce(offset: int) -> None:
            for i in range(500):
                log.write_json("/shared", {"i": i}, offset + i)
        threads = [threading.Thread(target=produce, args=(k * 1000,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert log.stats()["written"] == 2000 and log.stats()["dropped"] == 0
    with open_log(log.path) as r:
        assert r.verify() == 2000


def test_enqueue_is_cheap(tmp_path: Path) -> None:
    """The control loop's cost per message (reported by stats()); bound generous for a busy box."""
    m = mavlink.MAVLink(None)
    att = mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    frame, decoded = att.pack(m), att.to_dict()
    x = np.linspace(0, 1, 12)
    with FlightLogWriter.create(tmp_path) as log:
        for k in range(2000):
            log.write_mavlink("rx", frame, k, decoded, "ATTITUDE")
            log.write_json(topics.ESTIMATOR_STATE, {"x": x, "P_diag": x}, k)
        cost_us = log.stats()["mean_enqueue_us"]
    print(f"mean enqueue cost: {cost_us:.1f} µs per call")
    assert 0 < cost_us < 500


def test_null_recorder_and_writer_satisfy_the_recorder_protocol(tmp_path: Path) -> None:
    null = NullRecorder()
    assert isinstance(null, Recorder)
    with FlightLogWriter.create(tmp_path) as log:
        assert isinstance(log, Recorder)
    null.write_mavlink("rx", b"x", 0)
    null.write_json("/a", {}, 0)
    null.write_pose("/p", (0, 0, 0), (1, 0, 0, 0), "world", 0)
    null.write_poses("/p", [(0, 0, 0)], [(1, 0, 0, 0)], "world", 0)
    null.write_log("info", "m", "n", 0)
    null.add_metadata("m", {})
    null.add_attachment("a", b"", "text/plain")
    assert null.stats()["written"] == 0
    null.close()


def test_flight_logs_imports_nothing_of_the_other_packages() -> None:
    root = Path(flight_logs.__file__).parent
    for path in root.glob("*.py"):
        text = path.read_text()
        assert not re.search(r"^\s*(from|import)\s+(nmpc_offboard|sitl_stub)", text, re.M), path


def test_an_idle_writer_does_not_spin(tmp_path: Path) -> None:
    import time

    with FlightLogWriter.create(tmp_path) as log:
        log.write_log("info", "one line, then nothing", "t", 0)
        time.sleep(0.2)
        cpu0 = time.process_time()
        time.sleep(1.5)  # spans a flush deadline with nothing to flush
        cpu_s = time.process_time() - cpu0
    assert cpu_s < 0.3


def test_bad_metadata_fails_before_a_file_is_created(tmp_path: Path) -> None:
    with pytest.raises(PayloadError):
        FlightLogWriter.create(tmp_path / "d", metadata={"bad": object()})
    with pytest.raises(PayloadError):
        FlightLogWriter.create(tmp_path / "d", attachments={"a.txt": "not bytes"})
    assert not (tmp_path / "d").exists()


def test_the_owner_writes_the_recent_records_and_the_thread_only_what_waited(tmp_path: Path) -> None:
    """owner_delay_s (the lockstep loops): the writer thread leaves fresh records to the
    producer's write_queued, in queue order, and takes those that waited longer than the delay."""
    with FlightLogWriter.create(tmp_path) as log:
        log.owner_delay_s = 0.5
        assert log.owner_delay_s == 0.5
        for i in range(20):
            log.write_json("/a", {"i": i}, i)
        pause = threading.Event()
        for _ in range(100):  # the thread writes the run metadata and the channel: always due
            if len(log._sink._queue) == 20:
                break
            pause.wait(0.02)
        pause.wait(3 * sink._POLL_S)  # and it polled again: it left the records queued
        assert log.stats()["written"] == 0 and len(log._sink._queue) == 20
        assert log.write_queued(8) == 8 and log.stats()["written"] == 8  # on this thread, now
        deadline = threading.Event()
        for _ in range(250):  # the rest waited past the delay: the thread writes them
            if log.stats()["written"] == 20:
                break
            deadline.wait(0.02)
        assert log.stats()["written"] == 20 and log.write_queued(8) == 0
        with pytest.raises(flight_logs.errors.UsageError):
            log.owner_delay_s = -1.0
    with open_log(log.path) as r:
        assert [m.payload["i"] for m in r.messages("/a")] == list(range(20))


def test_owner_and_thread_writing_together_keep_the_order(tmp_path: Path) -> None:
    with FlightLogWriter.create(tmp_path) as log:
        log.owner_delay_s = 0.0  # the thread writes everything at once, the owner competes
        for i in range(3000):
            log.write_json("/a", {"i": i}, i)
            if i % 3 == 0:
                log.write_queued(2)
    with open_log(log.path) as r:
        assert [m.payload["i"] for m in r.messages("/a")] == list(range(3000))
        assert r.verify() == 3000


def test_the_owner_does_not_wait_for_a_busy_writer_thread(tmp_path: Path) -> None:
    """While the writer thread holds the file (a flush compressing a chunk), write_queued
    returns at once with nothing written rather than block the control loop."""
    with FlightLogWriter.create(tmp_path) as log:
        log.owner_delay_s = 1.0
        for i in range(5):
            log.write_json("/a", {"i": i}, i)
        with log._sink._write_lock:  # the thread's flush in progress
            assert log.write_queued(8) == 0
        # the records, and the run metadata and channel unless the thread wrote them already
        assert 5 <= log.write_queued(8) <= 5 + 2
    with open_log(log.path) as r:
        assert [m.payload["i"] for m in r.messages("/a")] == list(range(5))
