"""The offboard loop's end of the link: frames in (the frame source) and out, counted and logged.

:meth:`LinkPort.receive` takes one datagram (or one frame of a stream), logs it, and hands over
the messages of the vehicle: those of another system are counted and dropped, and the first
vehicle HEARTBEAT names the vehicle when no ``target_system`` was given. What the messages mean
is the loop's business. Sending encodes through the wire, counts, and logs every frame as it
went out.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from nmpc_offboard.control.output import VehicleCommand
from nmpc_offboard.mavlink.commands import MAV_CMD_SET_MESSAGE_INTERVAL, Command
from nmpc_offboard.mavlink.streams import MSG_ID, UNUSED_STREAMS
from nmpc_offboard.mavlink.vehicle import is_vehicle_heartbeat
from nmpc_offboard.offboard.config import Clock, Link, Wire
from nmpc_offboard.offboard.flightrecord import FlightRecord, TickRecorder

# The streams the loop reads, requested at the telemetry rate; the landed state at 1 Hz.
USED_STREAMS = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ACTUATOR_OUTPUT_STATUS")


@dataclass(frozen=True)
class Inbound:
    """What one receive handed over: the vehicle's messages, received at host time ``host_s``
    (none: garbage, strangers, or part of a stream frame)."""

    messages: Sequence[Any]
    host_s: float


class LinkPort:
    """Frames to and from the vehicle over ``link`` and ``wire``.

    Parameters
    ----------
    record : counts frames, ignored messages, resends and send errors.
    log : the flight log (raw and decoded frames); ``log_ns`` gives the log time.
    target_system : the vehicle's system id, or None to take the first vehicle heard.
    heard_host_s : host time the vehicle counts as last heard before anything came.
    """

    def __init__(self, link: Link, wire: Wire, host: Clock, record: FlightRecord, log: TickRecorder,
                 log_ns: Callable[[], int], target_system: int | None, target_component: int,
                 heard_host_s: float):
        self.link = link
        self.wire = wire
        self.host = host
        self.record = record
        self.log = log
        self.log_ns = log_ns
        self.target_system = target_system
        self.target_component = target_component
        self.heard_host_s = heard_host_s  # when a message of the vehicle last came
        self._pending: deque[tuple[bytes, list[Any]]] = deque()  # decoded stream frames not yet taken

    # ---- in ----------------------------------------------------------------------------------
    def receive(self, timeout_s: float) -> Inbound | None:
        """Take one datagram, or one frame of a stream; None when ``timeout_s`` passed first.

        A stream chunk (TCP, serial) may hold several frames or part of one: its frames are
        queued and handed over one per call, each counted and logged as one ``/mavlink/rx``
        record. The loop then sees a stream exactly as a datagram link of one frame per
        datagram (what the stub sends), which is also how ``flight-log replay`` feeds the log
        back: a lockstep tick falls between the same two frames in both.
        """
        if self._pending:
            data, messages = self._pending.popleft()
        else:
            data = self.link.recv(max(0.0, timeout_s))
            if data is None:
                return None
            messages = self.wire.decode(data)
            if getattr(self.wire, "stream", False):
                if not messages:
                    return Inbound((), self.heard_host_s)  # bytes came, no whole frame yet
                self._pending.extend((dm.frame, [dm]) for dm in messages[1:])
                data, messages = messages[0].frame, messages[:1]
        now = self.host.monotonic_s()
        self.record.frames_rx += 1
        self.log.rx(data, messages, self.log_ns())
        return Inbound(self._of_the_vehicle(messages, now), now)

    def _of_the_vehicle(self, messages: list[Any], now_host_s: float) -> list[Any]:
        """The messages of the vehicle; a datagram with one of them vouches for its sender."""
        kept: list[Any] = []
        for dm in messages:
            if self.target_system is not None and dm.sysid != self.target_system:
                self.record.ignored_messages += 1
                continue
            self.heard_host_s = now_host_s
            if self.target_system is None and dm.name == "HEARTBEAT" and is_vehicle_heartbeat(dm.msg):
                self.target_system = dm.sysid
            kept.append(dm)
        if any(dm.sysid == self.target_system for dm in kept):
            # Only a datagram that decoded into a valid (and, if keyed, signed) message of the
            # vehicle may move a listening link's peer; a stranger's datagram must not.
            confirm = getattr(self.link, "confirm_sender", None)
            if confirm is not None:
                confirm()
        return kept

    def write_idle(self) -> int:
        """Nothing to receive: write a few queued log records now (how many)."""
        return self.log.write_idle()

    # ---- out ---------------------------------------------------------------------------------
    def send(self, frame_msg: tuple[bytes, Any]) -> None:
        """Send one encoded frame; a refused datagram (peer gone) is counted, not raised: it
        shows up as silence, which the link timeout handles."""
        frame, msg = frame_msg
        try:
            sent = self.link.send(frame)
        except OSError as exc:
            sent, self.record.last_send_error = False, str(exc)
        if sent is False:
            self.record.send_errors += 1
            return
        self.record.frames_tx += 1
        self.log.tx(frame, msg, self.log_ns())

    def send_message(self, msg: Any) -> None:
        """Any other message to the vehicle (a PARAM_REQUEST_READ)."""
        self.send(self.wire.message(msg))

    def send_heartbeat(self) -> None:
        self.send(self.wire.heartbeat())

    def send_command(self, cmd: Command) -> None:
        """One (re)transmission of a tracked command; ``confirmation`` counts the earlier ones."""
        self.send(self.wire.command_long(self.target_system or 1, self.target_component, cmd.command,
                                         cmd.params, cmd.attempts - 1))

    def send_setpoint(self, command: VehicleCommand, time_boot_ms: int, copy: bool = False) -> None:
        """A setpoint, encoded afresh (a repeated frame would be rejected as a replay: new
        sequence number and signature timestamp); ``copy`` counts it as a resend."""
        self.send(self.wire.setpoint(command, self.target_system or 1, self.target_component, time_boot_ms))
        if copy:
            self.record.setpoint_resends += 1

    def request_telemetry(self, rate_hz: float, stop_unused: bool) -> None:
        """Ask for the streams the loop uses; with ``stop_unused`` also stop those it does not
        read (a lockstep simulator on a link of its own: every frame costs both processes an
        encode, a decode and two log records per step; a real vehicle's link may feed a ground
        station too, so there its other streams are left as they are)."""
        requests = [(name, 1e6 / rate_hz) for name in USED_STREAMS]
        if stop_unused:
            requests += [(name, -1.0) for name in UNUSED_STREAMS]  # -1: stop the stream
        requests.append(("EXTENDED_SYS_STATE", 1e6))
        for name, interval_us in requests:
            params = (float(MSG_ID[name]), interval_us)
            self.send(self.wire.command_long(self.target_system or 1, self.target_component,
                                             MAV_CMD_SET_MESSAGE_INTERVAL, params, 0))
