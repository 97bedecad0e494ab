"""Runners: connect a :class:`~sitl_stub.vehicle.Vehicle` to a link and a clock.

Real time (default): sim time = ``speed`` × wall time since start. Before each received
datagram is handled the physics catches up to "now", so a setpoint takes effect when it
arrives and controller latency matters; telemetry goes out as it falls due.

Lockstep (``--lockstep``), like PX4's lockstep SITL — what a client must do:

1. Wait for the stub's HEARTBEAT (it sends one at start, with the full telemetry of t = 0, and
   repeats a HEARTBEAT every second of wall time while it waits for setpoints).
2. Commands (arm, mode, message intervals, requests) are answered at once (COMMAND_ACK, then a
   HEARTBEAT with the new state for arm/mode) without advancing sim time.
3. Each setpoint message (SET_ATTITUDE_TARGET / SET_ACTUATOR_CONTROL_TARGET /
   HIL_ACTUATOR_CONTROLS, addressed to the vehicle) is applied and advances the sim by exactly
   ``--lockstep-period`` (default 0.1 s). The stub then sends the telemetry due in that period
   in time order, and finally a SYSTEM_TIME whose ``time_boot_ms`` is the new sim time: the
   end-of-step marker. With zero latency the state messages stamped at the new time come
   before the marker. The frames come packed into datagrams of up to ~1400 bytes, one or more
   per telemetry instant (as PX4 sends what each pass of its loop produced): decode every
   frame of each datagram; the marker is the last frame of the step.
4. So a client loops: send one setpoint → read frames until the SYSTEM_TIME marker with
   ``time_boot_ms`` = previous + period → compute the next setpoint. To enter OFFBOARD, stream
   a few setpoints first (≥ 3 within the last second of sim time), then send the mode command.
5. A lossy link: a client that gets no end of step sends its setpoint again, stamped as before
   (``time_usec`` / ``time_boot_ms`` = the step's start, the vehicle time it was computed for).
   A setpoint stamped with the last step's start (not 0) is answered with that step's frames
   again and does not advance the sim; any other setpoint is a new step.
6. Sim time does not advance without setpoints, so there is no offboard-loss failsafe in
   lockstep unless the client's setpoints stop while it keeps stepping (it cannot); test the
   failsafe in real time.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from flight_logs.deferred import receive_while_writing, share_writing, write_while_idle
from nmpc_offboard.mavlink.transport import Link
from sitl_stub.vehicle import US_PER_S, Vehicle

IDLE_BEACON_S = 1.0
LOCKSTEP_POLL_S = 0.1


def run_realtime(vehicle: Vehicle, link: Link, speed: float = 1.0, duration_s: float | None = None,
                 should_stop: Callable[[], bool] = lambda: False,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
    """Free-running sim paced by the wall clock (× ``speed``) until stopped or ``duration_s``.

    The vehicle hands its datagrams to the link itself (``Vehicle.on_datagram``): the frames of
    one call (a catch-up, the replies to one datagram) share datagrams."""
    vehicle.on_datagram = link.send
    t0 = monotonic()
    end_us = None if duration_s is None else round(duration_s * US_PER_S)
    poll_s = max(0.0005, vehicle.physics.dt_us / US_PER_S / speed)

    def now_us() -> int:
        t = int((monotonic() - t0) * speed * US_PER_S)
        return t if end_us is None else min(t, end_us)

    vehicle.start()
    while not should_stop():
        vehicle.advance_to(now_us())
        if end_us is not None and vehicle.t_us + vehicle.physics.dt_us > end_us:
            return
        data = link.recv(poll_s)
        while data is not None:
            vehicle.advance_to(now_us())
            vehicle.receive(data)
            data = link.recv(0.0)


def run_lockstep(vehicle: Vehicle, link: Link, duration_s: float | None = None,
                 should_stop: Callable[[], bool] = lambda: False,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
    """Sim time advances one period per received setpoint (see the module docstring).

    Datagrams go out at each telemetry instant (``Vehicle.on_datagram``), not when the step is
    over: the same frames in the same order, but the client works on the first ones while the
    rest are computed. While no datagram waits, the log's queued records are written here (a
    few at a time) rather than by its writer thread, which would compete with the next step.
    """
    end_us = None if duration_s is None else round(duration_s * US_PER_S)
    vehicle.on_datagram = link.send
    recorder = vehicle.recorder
    share_writing(recorder, True)
    vehicle.start()
    last_activity = monotonic()
    while not should_stop():
        if end_us is not None and vehicle.t_us >= end_us:
            return
        data = receive_while_writing(link.recv, lambda: _write_some(recorder), LOCKSTEP_POLL_S)
        if data is not None:
            t_before = vehicle.t_us
            vehicle.receive(data)  # its frames are already sent
            if vehicle.t_us != t_before:
                last_activity = monotonic()
        elif monotonic() - last_activity >= IDLE_BEACON_S:
            vehicle.beacon()
            last_activity = monotonic()


def _write_some(recorder: object) -> int:
    """A few of the log's queued records written now; 0 also if writing raised (the writer
    reports its own failures: the simulation goes on)."""
    try:
        return write_while_idle(recorder)
    except Exception:
        return 0
