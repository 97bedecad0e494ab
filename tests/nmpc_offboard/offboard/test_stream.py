"""SetpointStream: the period's setpoint, its copies through the period (sampled from the plan
for an inner-loop output), the lockstep repeat."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.control.output import OutputMode, command_from_result, idle_command
from nmpc_offboard.model import PHI, hover_state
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


def test_a_command_with_a_plan_is_sampled_afresh_at_every_send():
    """Real time, inner-loop outputs: each copy is the plan at the moment it is sent."""
    params = VehicleParams()
    states = np.stack([hover_state((0.0, 0.0, 1.0)) for _ in range(3)])
    states[:, PHI] = [0.0, 0.1, 0.2]
    result = ControlResult(np.full(4, params.hover_omega_rad_s), np.zeros(5), SolveStatus.OK, 1.0, 1,
                           states, omega_plan_rad_s=np.full((2, 4), params.hover_omega_rad_s))
    command = command_from_result(OutputMode.ATTITUDE, result, params, t0_s=0.0, ts_s=0.1)
    clock, port = FakeClock(), SentSetpoints()
    stream = SetpointStream(port, clock, period_s=0.1, copies=5)
    stream.resample = lambda cmd, host_s: cmd.track.command_at(cmd.mode, host_s - clock.t_s, params)
    stream.send(command, 0)
    for k in range(1, 5):
        stream.send_due_copy(clock.t_s + 0.02 * k + 1e-9)
    rolls = [c.attitude_rad[0] for c, _, _ in port.sent]
    assert rolls == pytest.approx([0.0, 0.02, 0.04, 0.06, 0.08], abs=1e-6)
    stream.resample = None  # lockstep, or an output without an inner loop: the command itself
    stream.send(command, 100)
    assert port.sent[-1][0] is command
