"""One simulated vehicle: physics + autopilot + telemetry + codec, driven by injected time.

Bytes in, bytes out, no sockets and no clock: :meth:`Vehicle.receive` takes one datagram and
returns the frames to send back; :meth:`Vehicle.advance_to` runs the physics (and the
autopilot's loops) up to a sim time and returns the telemetry that fell due. The runners in
:mod:`sitl_stub.clock` connect it to a link and a clock; tests drive it directly.

On the wire the frames of one call go out packed into datagrams of at most
``MAX_DATAGRAM_BYTES`` (:mod:`sitl_stub.datagrams`), handed to :attr:`Vehicle.on_datagram` as
each fills up and when the call ends; the raw ``/mavlink/tx`` log channel holds one record per
such datagram (DESIGN.md §7), the decoded ``/mavlink/tx/<MSG>`` channels one per message.

Recording is deferred (``defer_recording``, the default): each record of a call is noted as a
cheap tuple with its log time taken at once, and written to the recorder when the call's last
datagram has gone out. In lockstep the controller and the stub take turns, so the stub's
logging then runs while the controller works on the step (on the other core) instead of
delaying the step's telemetry. The records, their order and their log times are
those of immediate recording (``defer_recording=False``); only the writer's publish (wall)
times are later, by at most one call.

Lockstep (``config.lockstep_period_s`` set): every setpoint message addressed to us (valid or
not — see :func:`sitl_stub.commands.handle_setpoint`) is applied and then advances the sim by
exactly one period; the replies to that datagram are the telemetry of the period followed by a
SYSTEM_TIME whose ``time_boot_ms`` is the new sim time, the end-of-step marker (the last frame
of the last datagram of the step).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from flight_logs.deferred import DeferredWrites
from flight_logs.recorder import NullRecorder, Recorder
from nmpc_offboard.frames import quaternion_wxyz_from_rotation, rotation_from_euler_zyx
from nmpc_offboard.mavlink.codec import DecodedMessage, MavlinkCodec
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.setpoints import SetpointScales
from nmpc_offboard.model import PHI, PSI, THETA, X, Y, Z
from sitl_stub import commands
from sitl_stub.autopilot import Autopilot, Mode
from sitl_stub.config import StubConfig
from sitl_stub.datagrams import MAX_DATAGRAM_BYTES, DatagramPacker
from sitl_stub.physics import Physics
from sitl_stub.recording import GROUND_TRUTH_TOPIC, SIM_POSE_TOPIC, ground_truth_payload
from sitl_stub.telemetry import Snapshot, Telemetry

US_PER_S = 1_000_000
SETPOINT_NAMES = ("SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET", "HIL_ACTUATOR_CONTROLS")


def setpoint_stamp_us(msg: Any) -> int | None:
    """The time stamp of a setpoint message in µs (``time_usec`` or ``time_boot_ms``), or None."""
    usec = getattr(msg, "time_usec", None)
    if isinstance(usec, int):
        return usec
    ms = getattr(msg, "time_boot_ms", None)
    return ms * 1000 if isinstance(ms, int) else None


class Vehicle:
    """A PX4-like quadcopter on the wire (sysid/compid from the config)."""

    def __init__(self, config: StubConfig, recorder: Recorder | None = None,
                 log_clock_ns: Callable[[], int] | None = None,
                 codec_clock_s: Callable[[], float] | None = None,
                 max_datagram_bytes: int = MAX_DATAGRAM_BYTES, defer_recording: bool = True):
        self.config = config
        seeds = np.random.SeedSequence(config.seed).spawn(2)
        physics_rng, sensor_rng = (np.random.default_rng(s) for s in seeds)
        ap = config.autopilot
        self.system_id, self.component_id = ap.system_id, ap.component_id
        codec_kwargs = {} if codec_clock_s is None else {"clock_s": codec_clock_s}
        self.codec = MavlinkCodec(ap.system_id, ap.component_id, signing_key=config.signing_key,
                                  **codec_kwargs)
        self.physics = Physics(config.physics, physics_rng)
        self.scales = SetpointScales.from_params(config.physics.params)
        self.autopilot = Autopilot(ap, config.physics.params, self.scales)
        self.telemetry = Telemetry(config.sensors, sensor_rng, config.unix_epoch_s)
        self.recorder: Recorder = recorder if recorder is not None else NullRecorder()
        self._recording = getattr(self.recorder, "enabled", True)
        self._log_clock_ns = log_clock_ns or (lambda: self.t_us * 1000)
        self.counters: Counter[str] = Counter()
        # Lockstep: the start time and frames of the last step, to answer a repeated setpoint
        # (see _repeated_step) with the same step instead of a second one.
        self._last_step_start_us: int | None = None
        self._last_step_frames: list[bytes] = []
        self._last_step_datagrams: list[bytes] = []
        self._capture: list[bytes] | None = None  # datagrams of the step in progress
        self._lockstep_us = (None if config.lockstep_period_s is None
                             else round(config.lockstep_period_s * US_PER_S))
        self._gt_interval_us = max(1, round(US_PER_S / config.sensors.telemetry_rate_hz))
        self._gt_next_us = 0
        self._started = False
        # Called with each datagram the moment it is full (before the step that produces it is
        # over) and at the end of each call, frames in the order of the returned lists: a
        # runner streams a lockstep step's telemetry, so the client decodes its first datagrams
        # while the physics still runs.
        self.on_datagram: Callable[[bytes], Any] | None = None
        self._packer = DatagramPacker(self._datagram_out, max_datagram_bytes)
        self._burst_depth = 0
        # (write function, its arguments) of the records of the current call, in call order;
        # None: written at once.
        self._deferred = DeferredWrites(enabled=defer_recording)

    # ---- time ----------------------------------------------------------------------------------
    @property
    def t_us(self) -> int:
        return self.physics.t_us

    @property
    def t_s(self) -> float:
        return self.physics.t_s

    @property
    def lockstep(self) -> bool:
        return self._lockstep_us is not None

    def start(self) -> list[bytes]:
        """The telemetry of t = 0 (every stream is due); call once before anything else."""
        if self._started:
            return []
        self._started = True
        with self._burst():
            return self._emit()

    def advance_to(self, t_us: int) -> list[bytes]:
        """Run physics and autopilot up to ``t_us`` (whole physics steps); return due telemetry."""
        with self._burst():
            out = self.start()
            ph = self.physics
            while ph.t_us + ph.dt_us <= t_us:
                # What fell due goes out before the next stretch is integrated: a lockstep client
                # fuses this instant's telemetry while the stub computes the next one.
                self._packer.flush()
                omega = self.autopilot.control(ph.t_us, ph.x, ph.omega_rad_s, ph.on_ground)
                ph.command(omega)
                ph.advance(self._held_steps(t_us))
                out += self._emit()
            return out

    def _held_steps(self, t_us: int) -> int:
        """Physics steps from now (≥ 1, ending by ``t_us``) in which nothing but the physics
        happens: the autopilot's output is held, and no telemetry and no scheduled event fall due
        before the last one. Step by step, these would call :meth:`Autopilot.control` and
        :meth:`_emit` to no effect; :meth:`Physics.advance` integrates them in one call."""
        ph = self.physics
        held_us = self.autopilot.held_until_us() if ph.fast else None
        if held_us is None:
            return 1
        dt_us, t0_us = ph.dt_us, ph.t_us
        # An impulse or fault is announced (STATUSTEXT) after the step it hits: that step ends a chunk.
        n = min((t_us - t0_us) // dt_us, (held_us - t0_us) // dt_us + 1, ph.steps_before_event())
        emit_us = self.telemetry.next_due_us()
        if self._recording:
            emit_us = self._gt_next_us if emit_us is None else min(emit_us, self._gt_next_us)
        if emit_us is not None:
            n = min(n, -(-(emit_us - t0_us) // dt_us))  # steps starting before emit_us
        return max(1, n)

    def advance_by(self, dt_s: float) -> list[bytes]:
        return self.advance_to(self.t_us + round(dt_s * US_PER_S))

    # ---- incoming ------------------------------------------------------------------------------
    def receive(self, datagram: bytes) -> list[bytes]:
        """Handle one datagram; return the frames to send (replies, and in lockstep the step)."""
        with self._burst():
            out = self.start()
            msgs = self.codec.decode(datagram)
            if self._recording and not msgs:
                self._record(self.recorder.write_mavlink, "rx", bytes(datagram), self._log_clock_ns(),
                             None, None)
            for m in msgs:
                if self._recording:
                    self._record(self._write_rx, m, self._log_clock_ns())
                out += self._dispatch(m)
            return out

    def _dispatch(self, m: DecodedMessage) -> list[bytes]:
        if m.sysid == self.system_id and m.compid == self.component_id:
            return []  # our own frames echoed back
        self.counters["rx_" + m.name] += 1
        if m.name in SETPOINT_NAMES:
            tick = commands.handle_setpoint(self, m)
            if tick and self._lockstep_us is not None:
                if self._repeated_step(m):
                    return self._resend_last_step()
                start_us = self.t_us
                out = self.step_lockstep()
                self._last_step_start_us, self._last_step_frames = start_us, out
                return out
            return []
        if m.name in ("COMMAND_LONG", "COMMAND_INT"):
            replies = commands.handle_command(self, m)
        elif m.name == "TIMESYNC":
            replies = commands.handle_timesync(self, m)
        elif m.name == "SET_MODE":
            replies = commands.handle_set_mode(self, m)
        else:
            replies = []
        return [self._send(msg) for msg in replies] + self._events()

    def step_lockstep(self) -> list[bytes]:
        """One lockstep period: physics, telemetry, then the SYSTEM_TIME end-of-step marker.

        The step's datagrams hold its frames only (what was pending goes out first, the last one
        at the marker) and are kept, so a repeated step resends exactly them."""
        assert self._lockstep_us is not None
        with self._burst():
            self._packer.flush()
            self._capture = []
            try:
                out = self.advance_to(self.t_us + self._lockstep_us)
                out.append(self._send(self.telemetry.build("SYSTEM_TIME", self.snapshot())))
                self._packer.flush()
                self._last_step_datagrams = self._capture
            finally:
                self._capture = None
            return out

    def _repeated_step(self, m: DecodedMessage) -> bool:
        """A lockstep client that lost the end of a step sends its setpoint again, stamped with
        the step's start time (the vehicle time it was computed for, as ours are): that asks
        for the same step, not for a second one. A stamp of 0 (unstamped clients) never does."""
        stamp_us = setpoint_stamp_us(m.msg)
        return (stamp_us is not None and stamp_us > 0 and stamp_us == self._last_step_start_us
                and bool(self._last_step_frames))

    def _resend_last_step(self) -> list[bytes]:
        """The last step's frames again (its telemetry and end-of-step marker), sim time unmoved."""
        self.counters["lockstep_repeats"] += 1
        with self._burst():
            for data in self._last_step_datagrams:
                self._datagram_out(data)
        return list(self._last_step_frames)

    def beacon(self) -> list[bytes]:
        """A HEARTBEAT and EXTENDED_SYS_STATE now: a lockstep vehicle waiting for setpoints still
        announces itself. Before the first step (t = 0) the state messages of t = 0 are repeated
        too, for a client that started listening late."""
        with self._burst():
            out = self.start()
            snap = self.snapshot()
            names = ["HEARTBEAT", "EXTENDED_SYS_STATE"]
            if snap.t_us == 0:
                names += ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY"]
            return out + [self._send(self.telemetry.build(name, snap)) for name in names]

    # ---- outgoing ------------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        ph, ap = self.physics, self.autopilot
        return Snapshot(t_us=ph.t_us, x=ph.x.copy(), omega_rad_s=ph.omega_rad_s.copy(),
                        accel_enu_m_s2=None, accel_fn=ph.acceleration_enu_m_s2, armed=ap.armed,
                        mode=ap.mode, failsafe=ap.failsafe, landed=bool(ph.on_ground),
                        errors_comm=self.codec.stats.bad_crc + self.codec.stats.rejected_signature,
                        gravity_m_s2=ph.params.gravity_m_s2)

    def heartbeat(self) -> Any:
        return self.telemetry.build("HEARTBEAT", self.snapshot())

    def _emit(self) -> list[bytes]:
        t_us = self.t_us
        snaps: list[Snapshot] = []

        def snapshot() -> Snapshot:  # one per instant, shared by telemetry and ground truth
            if not snaps:
                snaps.append(self.snapshot())
            return snaps[0]

        out = [self._send(msg) for msg in self.telemetry.collect(t_us, snapshot)]
        if self._recording and t_us >= self._gt_next_us:
            self._gt_next_us = (t_us // self._gt_interval_us + 1) * self._gt_interval_us
            self._write_ground_truth(snapshot())
        return out + self._events()

    def _events(self) -> list[bytes]:
        if not self.physics.events and not self.autopilot.events:
            return []
        notes = [(mavlink2.MAV_SEVERITY_NOTICE, text) for text in self.physics.events]
        self.physics.events.clear()
        autopilot_notes = self.autopilot.pop_events()
        out = []
        for severity, text in notes + autopilot_notes:
            out.append(self._send(mavlink2.MAVLink_statustext_message(
                severity, text.encode("ascii", "replace")[:50], 0, 0)))
        if autopilot_notes:  # arming/mode/failsafe changed: announce it now, as PX4 does
            out.append(self._send(self.heartbeat()))
        return out

    def _send(self, msg: Any) -> bytes:
        frame = self.codec.encode(msg)
        if self._recording:  # the raw bytes are recorded per datagram (_datagram_out)
            self._record(self._write_tx, msg, self._log_clock_ns())
        self._packer.add(frame)
        return frame

    def _datagram_out(self, data: bytes) -> None:
        self.counters["datagrams_sent"] += 1  # one raw /mavlink/tx record each
        if self._capture is not None:
            self._capture.append(data)
        if self._recording:
            self._record(self.recorder.write_mavlink, "tx", data, self._log_clock_ns(), None, None)
        if self.on_datagram is not None:
            self.on_datagram(data)

    # ---- recording -----------------------------------------------------------------------------
    def _record(self, write: Callable[..., Any], *args: Any) -> None:
        """Write one record now, or note it for the end of the call (log time already taken)."""
        self._deferred.note(write, *args)

    def _flush_records(self) -> None:
        """Write the noted records in call order (after the call's datagrams went out)."""
        self._deferred.flush()

    def _write_rx(self, m: DecodedMessage, t_ns: int) -> None:
        self.recorder.write_mavlink("rx", m.frame, t_ns, m.msg.to_dict(), m.name)

    def _write_tx(self, msg: Any, t_ns: int) -> None:
        name = msg.get_type()
        self.recorder.write_json(f"/mavlink/tx/{name}", msg.to_dict(), t_ns, schema_name=f"mavlink.{name}")

    @contextmanager
    def _burst(self) -> Iterator[None]:
        """Frames sent inside share datagrams; the last one goes out when the outermost ends,
        then the burst's records are written (deferred recording)."""
        self._burst_depth += 1
        try:
            yield
        finally:
            self._burst_depth -= 1
            if self._burst_depth == 0:
                try:
                    self._packer.flush()
                finally:
                    self._flush_records()

    def _write_ground_truth(self, snap: Snapshot) -> None:
        # The snapshot holds copies; the disturbance changes with time: taken now.
        self._record(self._write_ground_truth_now, snap, self.physics.disturbance.as_list(),
                     self._log_clock_ns())

    def _write_ground_truth_now(self, snap: Snapshot, disturbance: list[float], t_ns: int) -> None:
        payload = ground_truth_payload(snap.t_us * 1000, snap.x, snap.omega_rad_s, snap.mode.name,
                                       snap.armed, snap.landed, disturbance)
        self.recorder.write_json(GROUND_TRUTH_TOPIC, payload, t_ns)
        write_pose = getattr(self.recorder, "write_pose", None)
        if write_pose is not None:  # Foxglove's 3-D panel picks up the true pose
            x = snap.x
            q = quaternion_wxyz_from_rotation(rotation_from_euler_zyx(x[PHI], x[THETA], x[PSI]))
            write_pose(SIM_POSE_TOPIC, [float(x[X]), float(x[Y]), float(x[Z])], [float(v) for v in q],
                       "world", t_ns)

    # ---- convenience for tests and reports ---------------------------------------------------------
    @property
    def mode(self) -> Mode:
        return self.autopilot.mode

    def stats(self) -> dict[str, int]:
        """Every counter: codec, setpoints, commands, ignored messages."""
        out = dict(self.codec.stats.as_dict())
        c = self.autopilot.counters
        out.update(setpoints_accepted=c.accepted, setpoints_clamped=c.clamped,
                   setpoints_rejected=c.rejected)
        out.update(self.counters)
        return out
