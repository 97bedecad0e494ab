"""The setpoint stream: each period's setpoint, its copies within the period, and its repeat.

The vehicle holds the last setpoint it got. In real time a lost datagram would keep the previous
period's command for a whole extra period (a torque held twice as long) while the estimator
believes the new one; sent ``copies`` times a period, a loss delays the new setpoint by a
fraction of the period only. A lockstep vehicle advances one step per setpoint: a lost setpoint
(or a lost end of step) stalls both sides, so the setpoint is sent once and repeated, with the
same stamp, only when the step does not come; the vehicle answers a setpoint stamped with its
last step's start by sending that step again, so nothing is stepped twice (sitl_stub.vehicle).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from nmpc_offboard.control.output import VehicleCommand
from nmpc_offboard.offboard.config import Clock
from nmpc_offboard.offboard.link import LinkPort


class SetpointStream:
    """The current setpoint and when it goes out again.

    Parameters
    ----------
    port : where setpoints are sent (each copy encoded afresh and counted as a resend).
    host : host time; a setpoint's copies are spaced from the moment it went out.
    period_s : the control period.
    copies : sends per period (1: no copies, the lockstep stream).
    """

    def __init__(self, port: LinkPort, host: Clock, period_s: float, copies: int):
        # Sampling each send afresh from the command's plan (real time, inner-loop outputs): host
        # time → the command to send then. None: the period's command, repeated.
        self.resample: Callable[[VehicleCommand, float], VehicleCommand] | None = None
        self.port = port
        self.host = host
        self.period_s = period_s
        self.copies = copies
        self._current: tuple[VehicleCommand, int] | None = None  # (setpoint, its time_boot_ms)
        self.sent_host_s = math.inf  # when the current setpoint last went out
        self.next_copy_host_s = math.inf  # when its next copy is due (inf: none left)
        self._copies_left = 0

    def send(self, command: VehicleCommand, time_boot_ms: int) -> None:
        """The period's setpoint, now; its copies are due at even spacing through the period."""
        self.sent_host_s = self.host.monotonic_s()
        self.port.send_setpoint(self._sampled(command, self.sent_host_s), time_boot_ms)
        self._current = (command, time_boot_ms)
        self._copies_left = self.copies - 1
        self.next_copy_host_s = (self.sent_host_s + self.period_s / self.copies
                                 if self.copies > 1 else math.inf)

    def send_due_copy(self, now_host_s: float) -> None:
        """Send the next copy of the current setpoint if it is due by ``now_host_s``."""
        if self._current is None or now_host_s < self.next_copy_host_s:
            return
        command, stamp = self._current
        self.port.send_setpoint(self._sampled(command, now_host_s), stamp, copy=True)
        self._copies_left -= 1
        self.next_copy_host_s = (self.next_copy_host_s + self.period_s / self.copies
                                 if self._copies_left > 0 else math.inf)

    def _sampled(self, command: VehicleCommand, host_s: float) -> VehicleCommand:
        if self.resample is None or command.track is None:
            return command
        return self.resample(command, host_s)

    def repeat(self, now_host_s: float) -> None:
        """Send the current setpoint again with its stamp (the lockstep step did not come)."""
        if self._current is not None:
            self.port.send_setpoint(*self._current, copy=True)
            self.sent_host_s = now_host_s
