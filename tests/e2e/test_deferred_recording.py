"""Deferred recording: the stub writes a call's records after its datagrams went out,
the lockstep loop writes a tick's records after its setpoint went out; either way the log gets
exactly the records of immediate recording (topics, payloads, log times, order)."""

from __future__ import annotations

import pickle
from typing import Any

import numpy as np
import pytest

from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.setpoints import RotorSpeeds, rotors_setpoint_msg
from nmpc_offboard.offboard.flightrecord import MAX_DEFERRED_RECORDS, NMPC_SOLVER_STATS, TickRecorder
from sitl_stub.config import StubConfig
from sitl_stub.recording import GROUND_TRUTH_TOPIC
from sitl_stub.vehicle import Vehicle
from tests.support import bridge_harness


class SpyRecorder:
    """Every recorder call, its arguments frozen (pickled) when it is made."""

    enabled = True

    def __init__(self) -> None:
        self.calls: list[tuple[str, bytes]] = []

    def _keep(self, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        if method == "write_json" and args[0] == NMPC_SOLVER_STATS:
            payload = dict(args[1])
            payload.pop("solve_ms")  # a wall-clock measurement: differs from run to run
            args = (args[0], payload, *args[2:])
        self.calls.append((method, pickle.dumps((args, sorted(kwargs.items())))))

    def write_mavlink(self, *args: Any, **kwargs: Any) -> None:
        self._keep("write_mavlink", args, kwargs)

    def write_json(self, *args: Any, **kwargs: Any) -> None:
        self._keep("write_json", args, kwargs)

    def write_pose(self, *args: Any, **kwargs: Any) -> None:
        self._keep("write_pose", args, kwargs)

    def write_poses(self, *args: Any, **kwargs: Any) -> None:
        self._keep("write_poses", args, kwargs)

    def write_log(self, *args: Any, **kwargs: Any) -> None:
        self._keep("write_log", args, kwargs)

    def close(self) -> None:
        return None

    def topics(self) -> list[str]:
        out = []
        for method, blob in self.calls:
            args, _ = pickle.loads(blob)
            if method == "write_log":
                out.append("/log")
            else:
                out.append(f"/mavlink/{args[0]}" if method == "write_mavlink" else str(args[0]))
        return out


# ---- the stub --------------------------------------------------------------------------------------
def fly_stub(defer: bool, steps: int = 40) -> tuple[SpyRecorder, list[tuple[int, int]]]:
    """A short lockstep flight of the stub (arm, rotor setpoints, OFFBOARD, a bad datagram);
    returns the records and, per datagram sent, how many records had been written when its
    call began and when it was sent."""
    spy = SpyRecorder()
    config = StubConfig(lockstep_period_s=0.1, seed=3)
    vehicle = Vehicle(config, recorder=spy, defer_recording=defer)
    sends: list[tuple[int, int]] = []
    call_start = [0]
    vehicle.on_datagram = lambda data: sends.append((call_start[0], len(spy.calls)))
    codec = MavlinkCodec(255, 190)

    def call(fn: Any, *args: Any) -> None:
        call_start[0] = len(spy.calls)
        fn(*args)

    call(vehicle.start)
    call(vehicle.receive, codec.encode(codec.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1])))
    hover = vehicle.config.physics.params.hover_omega_rad_s
    for k in range(steps):
        omega = np.full(4, hover * (1.05 if k < 20 else 0.97))
        call(vehicle.receive, codec.encode(rotors_setpoint_msg(RotorSpeeds(omega), vehicle.scales)))
        if k == 5:
            call(vehicle.receive, codec.encode(codec.command_long(1, 1, mavlink2.MAV_CMD_DO_SET_MODE,
                                                                  [1, 6, 0])))
        if k == 12:
            call(vehicle.receive, b"\xfd garbage that decodes to nothing")
    call(vehicle.beacon)
    return spy, sends


def test_stub_deferred_records_equal_immediate_ones() -> None:
    deferred, _ = fly_stub(defer=True)
    immediate, _ = fly_stub(defer=False)
    assert len(deferred.calls) > 40 * 10  # every step: telemetry, datagrams, ground truth, poses
    topics = set(deferred.topics())
    assert {GROUND_TRUTH_TOPIC, "/mavlink/tx", "/mavlink/rx", "/mavlink/tx/SYSTEM_TIME"} <= topics
    assert deferred.calls == immediate.calls  # same records, payloads, log times and order


def test_stub_writes_a_calls_records_after_its_datagrams() -> None:
    _, sends_deferred = fly_stub(defer=True)
    _, sends_immediate = fly_stub(defer=False)
    assert len(sends_deferred) == len(sends_immediate) > 40
    # Deferred: when a datagram leaves, nothing of its call has been written yet; immediate:
    # a step's records are written while it runs, before its datagram leaves.
    assert all(at_send == at_start for at_start, at_send in sends_deferred)
    assert sum(at_send > at_start for at_start, at_send in sends_immediate) >= 40


# ---- the controller ---------------------------------------------------------------------------------
def fly_loop(defer: bool, monkeypatch: pytest.MonkeyPatch) -> tuple[SpyRecorder, list[int], dict]:
    """The real loop (EKF, NMPC, codecs) against the stub's vehicle in-process, in lockstep; the
    loop's recorder is a spy. Returns the records, the records waiting at each datagram sent,
    and the summary."""
    pending_at_send: list[int] = []
    spies: list[SpyRecorder] = []
    loops: list[Any] = []
    real_init = TickRecorder.__init__

    def init(self: TickRecorder, recorder: Any, defer: bool = False) -> None:
        spy = SpyRecorder()
        spies.append(spy)
        real_init(self, spy, defer=defer)

    real_send = bridge_harness.InProcessLink.send

    def send(self: Any, data: bytes) -> bool:
        pending_at_send.append(loops[0].log.pending if loops else 0)
        return real_send(self, data)

    real_run = bridge_harness.OffboardLoop.run

    def run(self: Any) -> dict:
        loops.append(self)
        self.log.defer = defer
        return real_run(self)

    monkeypatch.setattr(TickRecorder, "__init__", init)
    monkeypatch.setattr(bridge_harness.InProcessLink, "send", send)
    monkeypatch.setattr(bridge_harness.OffboardLoop, "run", run)
    flight = bridge_harness.fly_in_process(duration_s=2.0)
    monkeypatch.undo()
    assert len(spies) == 1
    assert loops[0].log.pending == 0  # nothing left behind at the end of the run
    return spies[0], pending_at_send, flight.summary


def test_loop_deferred_records_equal_immediate_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    deferred, pending_deferred, summary = fly_loop(True, monkeypatch)
    immediate, pending_immediate, _ = fly_loop(False, monkeypatch)
    assert summary["ok"] and summary["steps"] >= 19
    topics = set(deferred.topics())
    assert {"/mavlink/rx", "/mavlink/tx", "/estimator/state", "/nmpc/prediction", NMPC_SOLVER_STATS,
            "/log"} <= topics
    assert deferred.calls == immediate.calls  # same records, payloads, log times and order
    # Deferred: when a setpoint leaves, the tick's received frames and its step records still
    # wait (they are written while the vehicle computes); immediate: nothing ever waits.
    assert max(pending_immediate) == 0
    assert sum(p > 0 for p in pending_deferred) >= summary["steps"]


def test_tick_recorder_defers_until_flushed_and_is_bounded() -> None:
    spy = SpyRecorder()
    log = TickRecorder(spy, defer=True)
    log.log("info", "one", 1)
    log.link_stats({"frames_rx": 3}, 2)
    assert spy.calls == [] and log.pending == 2
    log.flush()
    assert [m for m, _ in spy.calls] == ["write_log", "write_json"] and log.pending == 0
    for k in range(MAX_DEFERRED_RECORDS + 5):
        log.log("info", f"flood {k}", k)
    assert log.pending < MAX_DEFERRED_RECORDS  # written anyway once the bound is reached
    assert len(spy.calls) >= MAX_DEFERRED_RECORDS


def test_tick_recorder_counts_a_failing_deferred_record_and_writes_the_rest() -> None:
    class Failing(SpyRecorder):
        def write_log(self, *args: Any, **kwargs: Any) -> None:
            raise OSError("disk full")

    spy = Failing()
    log = TickRecorder(spy, defer=True)
    log.log("info", "lost", 1)
    log.link_stats({"frames_rx": 1}, 2)
    log.flush()
    assert log.errors == 1 and [m for m, _ in spy.calls] == ["write_json"]
