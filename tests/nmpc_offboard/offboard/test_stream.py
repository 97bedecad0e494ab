"""SetpointStream: the period's setpoint, its copies through the period, the lockstep repeat."""

from __future__ import annotations

import math

import pytest

from nmpc_offboard.control.output import OutputMode, idle_command
from nmpc_offboard.offboard.stream import SetpointStream
from nmpc_offboard.params import VehicleParams
from tests.support.fake_vehicle import FakeClock

IDLE = idle_command(OutputMode.ROTORS, VehicleParams())


class SentSetpoints:
    """A port that keeps (command, time_boot_ms, copy) of each setpoint sent."""

    def __init__(self) -> None:
        self.sent: list[tuple[object, int, bool]] = []

    def send_setpoint(self, command, time_boot_ms: int, copy: bool = False) -> None:
        self.sent.append((command, time_boot_ms, copy))


def test_copies_are_spread_evenly_through_the_period_with_the_same_stamp():
    clock, port = FakeClock(), SentSetpoints()
    stream = SetpointStream(port, clock, period_s=0.09, copies=3)
    stream.send(IDLE, 1200)
    assert port.sent == [(IDLE, 1200, False)] and stream.sent_host_s == clock.t_s
    assert stream.next_copy_host_s == pytest.approx(clock.t_s + 0.03)
    stream.send_due_copy(clock.t_s + 0.029)  # not yet
    assert len(port.sent) == 1
    stream.send_due_copy(clock.t_s + 0.031)
    stream.send_due_copy(clock.t_s + 0.061)
    stream.send_due_copy(clock.t_s + 0.089)  # all copies out: none more this period
    assert port.sent[1:] == [(IDLE, 1200, True), (IDLE, 1200, True)]
    assert stream.next_copy_host_s == math.inf


def test_a_single_copy_stream_sends_once_and_repeats_only_when_asked():
    clock, port = FakeClock(), SentSetpoints()
    stream = SetpointStream(port, clock, period_s=0.1, copies=1)
    stream.repeat(clock.t_s)  # nothing to repeat yet
    assert port.sent == []
    stream.send(IDLE, 300)
    assert stream.next_copy_host_s == math.inf
    stream.send_due_copy(clock.t_s + 10.0)
    assert len(port.sent) == 1
    stream.repeat(clock.t_s + 0.3)
    assert port.sent[-1] == (IDLE, 300, True) and stream.sent_host_s == clock.t_s + 0.3
