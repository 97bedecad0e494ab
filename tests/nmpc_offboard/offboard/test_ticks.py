"""Tick sources: real time (host periods, copies, skipped ticks, catch-up) and lockstep (end-of-step
markers, settle, repeat, stall), each with what its timing implies."""

from __future__ import annotations

import math

import pytest

from nmpc_offboard.control.output import OutputMode, idle_command
from nmpc_offboard.errors import LinkError
from nmpc_offboard.offboard.clock import VehicleClock
from nmpc_offboard.offboard.config import ExitReason, OffboardConfig
from nmpc_offboard.offboard.stream import SetpointStream
from nmpc_offboard.offboard.ticks import (
    CATCH_UP_DATAGRAMS,
    LockstepTicks,
    RealTimeTicks,
    TickWait,
    tick_source,
)
from nmpc_offboard.params import VehicleParams
from tests.nmpc_offboard.offboard.test_stream import SentSetpoints
from tests.support.fake_vehicle import FakeClock

IDLE = idle_command(OutputMode.ROTORS, VehicleParams())


class Port(SentSetpoints):
    """The link's end as a tick source sees it: when the vehicle was last heard."""

    def __init__(self, heard_host_s: float) -> None:
        super().__init__()
        self.heard_host_s = heard_host_s
        self.target_system = 1
        self.idle_writes = 0

    def write_idle(self) -> int:
        self.idle_writes += 1
        return 0


def source(lockstep: bool, **config):
    """A tick source on a fake host clock, with the port and the setpoint stream it waits with."""
    host = FakeClock()
    clock = VehicleClock(host.t_s)
    ticks = tick_source(OffboardConfig(lockstep=lockstep, **config), host, clock)
    port = Port(host.t_s)
    return ticks, host, clock, port, SetpointStream(port, host, ticks.config.period_s, ticks.setpoint_copies)


def real_time(**config):
    return source(False, **config)


def lockstep(**config):
    return source(True, **config)


def test_each_timing_says_what_it_implies():
    rt, host, clock, *_ = real_time()
    ls, *_ = lockstep()
    assert isinstance(rt, RealTimeTicks) and isinstance(ls, LockstepTicks)
    assert (rt.setpoint_copies, ls.setpoint_copies) == (3, 1)
    assert ls.defers_records and ls.inputs_exact and ls.stops_unused_streams and not ls.starts_on_host_time
    assert not (rt.defers_records or rt.inputs_exact or rt.stops_unused_streams) and rt.starts_on_host_time
    assert (rt.command_lead_s(lambda: 0.03), ls.command_lead_s(lambda: 0.03)) == (0.03, 0.0)
    assert rt.overran(0.11) and not rt.overran(0.09) and not ls.overran(10.0)
    assert (rt.rotor_lookback_s(0.02), ls.rotor_lookback_s(0.02)) == (pytest.approx(0.07), 0.0)
    host.t_s += 0.5
    assert rt.applied_at_s(0.2) == pytest.approx(0.5) and ls.applied_at_s(0.2) == 0.2
    assert rt.log_ns() == host.wall_ns()


def test_real_time_ticks_every_period_and_sends_the_copies_while_waiting():
    ticks, host, clock, port, stream = real_time()
    ticks.start()
    stream.send(IDLE, 0)
    waits: list[float] = []

    def receive(timeout_s: float) -> bool:
        waits.append(timeout_s)
        host.t_s += timeout_s
        port.heard_host_s = host.t_s  # telemetry keeps coming
        return True

    assert ticks.wait(receive, port, stream) is TickWait.TICK
    assert ticks.count == 1 and host.t_s == pytest.approx(100.1)
    assert clock.t_s == pytest.approx(0.1)  # no telemetry yet: host time since the start
    assert [copy for *_, copy in port.sent] == [False, True, True]  # copies a third of a period apart
    assert max(waits) <= 0.05


def test_a_late_real_time_loop_skips_the_ticks_it_missed():
    ticks, host, *_ = real_time()
    host.t_s += 0.15  # within a period of the first tick: nothing skipped
    assert ticks.skip_missed() == 0
    host.t_s += 0.4
    assert ticks.skip_missed() == 5 and ticks.count == 5


def test_silence_over_the_timeout_is_a_lost_link_unless_the_socket_holds_the_vehicle():
    ticks, host, clock, port, stream = real_time(telemetry_timeout_s=1.0)
    host.t_s += 1.5
    calls = []
    assert ticks.wait(lambda t: calls.append(t) or False, port, stream) is TickWait.LINK_LOST
    assert calls == [0.0]  # the socket was empty
    assert TickWait.LINK_LOST.exit_reason is ExitReason.LINK_LOST
    said = ticks.explain(TickWait.LINK_LOST, port, "udp")
    assert "nothing from system 1 on udp for 1.5 s (timeout 1 s)" in said
    backlog = [False, False, True]  # strangers' datagrams, then the vehicle

    def late(timeout_s: float) -> bool:
        if backlog.pop(0):
            port.heard_host_s = host.t_s
        return True

    assert ticks.catch_up(late, port) and backlog == []  # a late loop: read on


def test_a_flood_cannot_hold_the_catch_up():
    ticks, host, clock, port, stream = real_time()
    calls = []
    assert not ticks.catch_up(lambda t: calls.append(t) or True, port)
    assert len(calls) == CATCH_UP_DATAGRAMS


def test_real_time_believes_timestamps_up_to_a_lead_of_the_host_mapped_clock():
    ticks, host, clock, *_ = real_time()
    assert ticks.plausible(1e6, host.t_s)  # no offset yet
    clock.observe("ATTITUDE_QUATERNION", 20.0, host.t_s)
    assert ticks.plausible(20.2, host.t_s) and not ticks.plausible(20.3, host.t_s)


def test_lockstep_ticks_when_every_marker_reached_the_next_step():
    ticks, host, clock, port, stream = lockstep()
    assert ticks.wait(lambda t: False, port, stream) is TickWait.TICK  # the first tick: at once
    stream.send(IDLE, 0)

    def step(timeout_s: float) -> bool:
        clock.observe("SYSTEM_TIME", 0.1, host.t_s)
        port.heard_host_s = host.t_s
        return True

    assert ticks.wait(step, port, stream) is TickWait.TICK
    assert (ticks.count, clock.t_s, ticks.log_ns()) == (2, pytest.approx(0.1), 100_000_000)
    assert port.idle_writes == 0  # the marker was there at the first look


def test_lockstep_repeats_an_unanswered_setpoint_and_settles_on_a_partial_step():
    ticks, host, clock, port, stream = lockstep(lockstep_repeat_s=0.3, lockstep_settle_s=0.25)
    ticks.wait(lambda t: False, port, stream)
    stream.send(IDLE, 0)

    def silence(timeout_s: float) -> bool:
        host.t_s += timeout_s
        port.heard_host_s = host.t_s  # heartbeats still come
        if host.t_s > 100.5:
            clock.observe("SYSTEM_TIME", 0.05, host.t_s)  # half a step
        return False

    assert ticks.wait(silence, port, stream) is TickWait.TICK
    assert [copy for *_, copy in port.sent] == [False, True]  # repeated once after 0.3 s
    assert clock.t_s == pytest.approx(0.05) and host.t_s == pytest.approx(100.8, abs=0.06)
    assert port.idle_writes > 0  # nothing arrived: the log was written meanwhile


def test_a_heard_lockstep_vehicle_that_stops_stepping_is_stalled():
    ticks, host, clock, port, stream = lockstep(telemetry_timeout_s=0.5)
    ticks.wait(lambda t: False, port, stream)

    def beacons(timeout_s: float) -> bool:
        host.t_s += timeout_s
        port.heard_host_s = host.t_s
        return False

    assert ticks.wait(beacons, port, stream) is TickWait.STALLED
    assert host.t_s - 100.0 == pytest.approx(1.0, abs=0.06)
    assert "stopped advancing" in ticks.explain(TickWait.STALLED, port, "udp")
    assert TickWait.STALLED.exit_reason is ExitReason.VEHICLE_STALLED


def test_lockstep_believes_timestamps_up_to_two_periods_and_a_lead_past_the_newest_step():
    ticks, host, clock, *_ = lockstep()
    clock.observe("SYSTEM_TIME", 1.0, host.t_s)
    assert ticks.plausible(1.45, host.t_s) and not ticks.plausible(1.46, host.t_s)
    assert not math.isinf(clock.step_end_s)


def test_waiting_for_the_vehicle_ends_when_it_is_heard_or_names_the_address_after_the_timeout():
    ticks, host, clock, port, stream = real_time(heartbeat_timeout_s=1.0, target_system=3)
    beats = []

    def receive(timeout_s: float) -> bool:
        host.t_s += timeout_s
        beats.append(host.t_s)
        return True

    heard = ticks.wait_for_vehicle(receive, port, lambda: len(beats) >= 2, "udp:x")
    assert heard == port.heard_host_s == host.t_s == pytest.approx(100.4)
    with pytest.raises(LinkError, match=r"no HEARTBEAT from a vehicle \(system 3\) on udp:x within 1 s"):
        ticks.wait_for_vehicle(receive, port, lambda: False, "udp:x")
