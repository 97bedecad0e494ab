"""The offboard loop's side of the link: frames in (receive, dispatch by message) and out
(telemetry requests, commands, the setpoint and its copies).

A mixin of :class:`~nmpc_offboard.offboard.loop.OffboardLoop`, not a collaborator object: receiving
moves the control clock, the phase machine and the fault detector (:meth:`_dispatch`), and the
loop's tests and benches patch ``_receive`` and ``_dispatch`` on the loop itself. Composition
would need a shared state object handed to every piece plus callbacks for each of those cross
calls; a mixin with no state of its own (everything lives in ``OffboardLoop.__init__``) keeps
the code as it was, moved, not rewritten. Reads and writes: ``link``, ``wire``, ``record``,
``log``, ``target_system``, the pending stream frames, the last-heard time, the clock offset, the
lockstep markers, the resend schedule and (once, when the control clock switches to the
vehicle's) the preflight and heartbeat timers.
"""

from __future__ import annotations

import math
from typing import Any

from flight_logs.deferred import receive_while_writing
from nmpc_offboard.control.output import VehicleCommand
from nmpc_offboard.mavlink.commands import MAV_CMD_SET_MESSAGE_INTERVAL
from nmpc_offboard.mavlink.streams import MSG_ID, UNUSED_STREAMS, vehicle_time_s
from nmpc_offboard.mavlink.vehicle import is_vehicle_heartbeat
from nmpc_offboard.offboard.config import LOCKSTEP_MARKERS
from nmpc_offboard.offboard.report import quoted


class LinkMixin:
    """Receiving and sending for :class:`~nmpc_offboard.offboard.loop.OffboardLoop` (no state of its own)."""

    def _receive(self, timeout_s: float) -> bool:
        """Take one datagram, or one frame of a stream (or time out); False on timeout.

        A stream chunk (TCP, serial) may hold several frames or part of one: its frames are
        queued and handed over one per call, each counted and logged as one ``/mavlink/rx``
        record. The loop then sees a stream exactly as a datagram link of one frame per
        datagram (what the stub sends), which is also how ``flight-log replay`` feeds the log
        back: a lockstep tick falls between the same two frames in both.
        """
        if self._pending_rx:
            data, messages = self._pending_rx.popleft()
        else:
            data = self.link.recv(max(0.0, timeout_s))
            if data is None:
                return False
            messages = self.wire.decode(data)
            if getattr(self.wire, "stream", False):
                if not messages:
                    return True  # bytes came, no whole frame yet
                self._pending_rx.extend((dm.frame, [dm]) for dm in messages[1:])
                data, messages = messages[0].frame, messages[:1]
        now = self.clock.monotonic_s()
        self.record.frames_rx += 1
        self.log.rx(data, messages, self._log_ns())
        vouched = False
        for dm in messages:
            if self.target_system is not None and dm.sysid != self.target_system:
                self.record.ignored_messages += 1
                continue
            self._last_rx_host_s = now
            self._dispatch(dm, now)
            vouched = vouched or dm.sysid == self.target_system
        if vouched:
            # Only a datagram that decoded into a valid (and, if keyed, signed) message of the
            # vehicle may move a listening link's peer; a stranger's datagram must not.
            confirm = getattr(self.link, "confirm_sender", None)
            if confirm is not None:
                confirm()
        return True

    def _receive_or_write_log(self, timeout_s: float) -> bool:
        """Lockstep waiting: take what has arrived; while nothing has, write a few queued log
        records (the writer thread would contend for the GIL once the loop computes again),
        then wait up to ``timeout_s``. A datagram waits for at most one batch of records; a
        backlog is written over several calls (False in between), so the caller's timeouts and
        repeats still run."""
        return bool(receive_while_writing(self._receive, self.log.write_idle, timeout_s))

    def _dispatch(self, dm: Any, now_host_s: float) -> None:
        msg = dm.msg
        name = dm.name
        if name == "HEARTBEAT":
            if not is_vehicle_heartbeat(msg):
                return
            if self.target_system is None:
                self.target_system = dm.sysid
            self.vehicle.update(msg)
            self._on_vehicle_heartbeat()
            return
        if name == "COMMAND_ACK":
            cmd = self.commands.on_ack(msg, self._t_ctrl_s)
            if cmd is not None:
                self.log.log("info", f"{cmd.name}: {cmd.result_name}", self._log_ns())
            return
        if name in ("EXTENDED_SYS_STATE", "STATUSTEXT"):
            self.vehicle.update(msg)
            if name == "STATUSTEXT":
                self.log.log("info", f"vehicle: {quoted(self.vehicle.last_statustext)}", self._log_ns())
            return
        t_vehicle = vehicle_time_s(msg)
        if t_vehicle is not None and not self._plausible_vehicle_time(t_vehicle, now_host_s):
            self.record.ignored_messages += 1  # forged or corrupt: would move our clock for good
            return
        if t_vehicle is not None:
            offset = now_host_s - t_vehicle
            if self._clock_offset_s is None and not self.config.lockstep:
                # The control clock switches from host time to the vehicle's: restart the
                # preflight timer on it (no telemetry before, so nothing else was timed yet).
                self._phase_t_s = t_vehicle
                self._last_heartbeat_s = -math.inf
            if self._clock_offset_s is None or offset < self._clock_offset_s:
                self._clock_offset_s = offset
            if name in LOCKSTEP_MARKERS:
                if t_vehicle > self._marker_t.get(name, -math.inf):
                    self._last_progress_host_s = now_host_s
                self._marker_t[name] = max(self._marker_t.get(name, -math.inf), t_vehicle)
        if name == "ACTUATOR_OUTPUT_STATUS":
            self._check_rotors(msg)
        self.estimator.on_message(msg)

    def _request_telemetry(self) -> None:
        """Ask for the streams the loop uses; in lockstep also stop those it does not read.

        A lockstep vehicle is a simulator on a link of its own: every frame on it costs both
        processes an encode, a decode and two log records per step (a third of the demo's wire
        traffic went to streams nobody read). A real vehicle's link may feed a ground station
        too, so there its other streams are left as they are.
        """
        interval_us = 1e6 / self.config.telemetry_rate_hz
        requests = [(name, interval_us) for name in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                                                      "ACTUATOR_OUTPUT_STATUS")]
        if self.config.lockstep:
            requests += [(name, -1.0) for name in UNUSED_STREAMS]  # -1: stop the stream
        for name, interval in requests:
            self._send(*self.wire.command_long(self.target_system or 1, self.config.target_component,
                                               MAV_CMD_SET_MESSAGE_INTERVAL,
                                               (float(MSG_ID[name]), interval), 0))
        self._send(*self.wire.command_long(self.target_system or 1, self.config.target_component,
                                           MAV_CMD_SET_MESSAGE_INTERVAL,
                                           (float(MSG_ID["EXTENDED_SYS_STATE"]), 1e6), 0))

    def _send_due_commands(self) -> None:
        for cmd in self.commands.due(self._t_ctrl_s):
            self._send(*self.wire.command_long(self.target_system or 1, self.config.target_component,
                                               cmd.command, cmd.params, cmd.attempts - 1))

    def _send_setpoint(self, command: VehicleCommand, time_boot_ms: int) -> None:
        """Send the period's setpoint; in real time schedule its copies (:meth:`_resend_setpoint`)."""
        self._send(*self.wire.setpoint(command, self.target_system or 1, self.config.target_component,
                                       time_boot_ms))
        copies = 1 if self.config.lockstep else self.config.setpoint_copies
        self._setpoint_sent_host_s = self.clock.monotonic_s()
        self._resend = (command, time_boot_ms)
        self._resends_left = copies - 1
        self._next_resend_host_s = (self.clock.monotonic_s() + self.config.period_s / copies
                                    if copies > 1 else math.inf)

    def _repeat_lockstep_setpoint(self, now_host_s: float) -> None:
        """Lockstep over a lossy link: the setpoint or the end of the step was lost. Send the
        setpoint again with the same stamp; the vehicle answers a setpoint stamped with its last
        step's start by sending that step again, so nothing is stepped twice (sitl_stub.vehicle)."""
        if self._resend is not None:
            self._send_setpoint_again()
            self._setpoint_sent_host_s = now_host_s

    def _resend_setpoint(self, now_host_s: float) -> None:
        """Send the current setpoint again, ``setpoint_copies`` times a period in all.

        The vehicle holds the last setpoint it got: a lost datagram would keep the previous
        period's rotor speeds for a whole extra period (a torque held twice as long), and the
        estimator would believe the new ones. With copies, a loss delays the new setpoint by a
        fraction of the period only.
        """
        if self._resend is None or now_host_s < self._next_resend_host_s:
            return
        self._send_setpoint_again()
        self._resends_left -= 1
        copies = self.config.setpoint_copies
        self._next_resend_host_s = (self._next_resend_host_s + self.config.period_s / copies
                                    if self._resends_left > 0 else math.inf)

    def _send_setpoint_again(self) -> None:
        """The current setpoint once more, encoded afresh (new sequence number and signature
        timestamp: a repeated frame would be rejected as a replay), counted as a resend."""
        assert self._resend is not None
        command, time_boot_ms = self._resend
        self._send(*self.wire.setpoint(command, self.target_system or 1, self.config.target_component,
                                       time_boot_ms))
        self.record.setpoint_resends += 1

    def _send(self, frame: bytes, msg: Any) -> None:
        try:
            sent = self.link.send(frame)
        except OSError as exc:  # a refused datagram (peer gone) shows up as silence: keep going
            sent, self.record.last_send_error = False, str(exc)
        if sent is False:
            self.record.send_errors += 1
            return
        self.record.frames_tx += 1
        self.log.tx(frame, msg, self._log_ns())
