"""When the offboard loop ticks: one tick source per timing, real time and lockstep.

In real time the ticks follow the host's monotonic clock: a tick is due every period from the
start, the control time is the vehicle clock mapped from host time, a step may overrun its
period and a late loop skips the ticks it missed. In lockstep (PX4 lockstep SITL, the stub with
``--lockstep``) the vehicle advances one period per setpoint: a tick happens when the telemetry
of the next step has arrived, the control time is the vehicle's own, and computing takes no
vehicle time at all. Everything that follows from that difference is a property or method of
the tick source, so the loop never asks which timing it runs on.

Both wait by receiving (the loop's receive, which also acts on what came), keep the setpoint
stream alive meanwhile, and tell a lost link (nothing heard for ``telemetry_timeout_s``) from a
late loop by first reading what waits in the socket.
"""

from __future__ import annotations

import abc
import enum
import math
from collections.abc import Callable

from flight_logs.deferred import receive_while_writing
from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.errors import LinkError
from nmpc_offboard.offboard.clock import VehicleClock
from nmpc_offboard.offboard.config import Clock, ExitReason, OffboardConfig
from nmpc_offboard.offboard.link import LinkPort
from nmpc_offboard.offboard.stream import SetpointStream

# Datagrams taken at most from the socket before the link is called lost (see catch_up): more
# than a second of the vehicle's telemetry and a 500/s flood together.
CATCH_UP_DATAGRAMS = 2000
# Longest single wait in a receive: the stop request, copies and timeouts are looked at between.
MAX_WAIT_S = 0.05
# Real time, inner-loop outputs (rates, attitude): setpoints a second at least, each sampled from
# the current plan (the autopilot's loops act on every one of them within milliseconds).
INNER_LOOP_SETPOINT_HZ = 50.0

Receive = Callable[[float], bool]


class TickWait(enum.Enum):
    """How a wait for the next tick ended."""

    TICK = "tick"
    LINK_LOST = "link_lost"  # nothing from the vehicle for the telemetry timeout
    STALLED = "vehicle_stalled"  # lockstep: heard, but the vehicle stopped stepping

    @property
    def exit_reason(self) -> ExitReason:
        return ExitReason.VEHICLE_STALLED if self is TickWait.STALLED else ExitReason.LINK_LOST


class TickSource(abc.ABC):
    """What both timings share: the tick count, catching up, the end-of-wait messages."""

    defers_records = False  # the tick's log records wait until its setpoint is out
    inputs_exact = False  # each setpoint applies exactly at its tick (no latency to learn)
    stops_unused_streams = False  # the link is the simulator's alone
    starts_on_host_time = False  # the control clock is host time until the vehicle's is heard

    def __init__(self, config: OffboardConfig, host: Clock, clock: VehicleClock):
        self.config = config
        self.host = host
        self.clock = clock
        self.count = 0  # ticks so far (real time: including the skipped ones)
        self.setpoint_copies = 1

    def wait_for_vehicle(self, receive: Receive, port: LinkPort, heard: Callable[[], bool],
                         address: str) -> float:
        """Receive until ``heard()`` (the vehicle's first HEARTBEAT), at most
        ``heartbeat_timeout_s`` from the start; the host time it was heard, from which the link
        timeout runs. No vehicle: :class:`~nmpc_offboard.errors.LinkError` naming the address."""
        cfg = self.config
        deadline_s = self.clock.host_start_s + cfg.heartbeat_timeout_s
        while not heard():
            left_s = deadline_s - self.host.monotonic_s()
            if left_s <= 0:
                who = "" if cfg.target_system is None else f" (system {cfg.target_system})"
                raise LinkError(f"no HEARTBEAT from a vehicle{who} on {address} within "
                                f"{cfg.heartbeat_timeout_s:g} s; is it running and sending to this address?")
            receive(min(left_s, 0.2))
        port.heard_host_s = self.host.monotonic_s()
        return port.heard_host_s

    def copies_for(self, output: OutputMode | None) -> int:
        """Setpoints a period for ``output`` (the period's own and its copies)."""
        return self.setpoint_copies

    def samples_between_steps(self, output: OutputMode | None) -> bool:
        """Whether each copy is sampled afresh from the plan (rather than repeated)."""
        return False

    @abc.abstractmethod
    def start(self) -> None:
        """The handshake begins: the control clock starts."""

    def skip_missed(self) -> int:
        """Give up the ticks already missed entirely; how many (they count as flown late)."""
        return 0

    @abc.abstractmethod
    def wait(self, receive: Receive, port: LinkPort, stream: SetpointStream) -> TickWait:
        """Receive until the next tick is due; the control time is then the tick's."""

    def log_ns(self) -> int:
        """The log time of what happens now."""
        return self.host.wall_ns()

    def applied_at_s(self, t_s: float) -> float:
        """When the setpoint of the tick at control time ``t_s`` applies on the vehicle."""
        return t_s

    def command_lead_s(self, delay_s: Callable[[], float]) -> float:
        """How far ahead of the tick to plan: ``delay_s()`` is the expected step time plus the
        link latency, when computing and sending take vehicle time."""
        return 0.0

    def overran(self, step_s: float) -> bool:
        """Whether a controller step of ``step_s`` (host time) missed its period."""
        return False

    def rotor_lookback_s(self, latency_s: float) -> float:
        """How far back a rotor report may reflect an older command (uncertain timing)."""
        return 0.0

    @abc.abstractmethod
    def plausible(self, t_vehicle_s: float, now_host_s: float) -> bool:
        """Whether a vehicle timestamp received at ``now_host_s`` may be believed."""

    def link_lost(self, receive: Receive, port: LinkPort, now_host_s: float) -> bool:
        """Nothing heard for the timeout, and nothing of the vehicle waiting in the socket."""
        silent_s = now_host_s - port.heard_host_s
        return silent_s > self.config.telemetry_timeout_s and not self.catch_up(receive, port)

    def catch_up(self, receive: Receive, port: LinkPort) -> bool:
        """Before calling the link lost, take what is waiting in the socket; True if the vehicle
        was heard in it.

        A process descheduled for most of a second (a loaded machine) wakes up with the silence
        over the timeout and the vehicle's telemetry of that second queued behind hostile or
        foreign datagrams: that is a late loop, not a lost link. At most ``CATCH_UP_DATAGRAMS``
        are taken (a flood must not hold the loop here)."""
        heard_s = port.heard_host_s
        for _ in range(CATCH_UP_DATAGRAMS):
            if not receive(0.0):
                return False
            if port.heard_host_s != heard_s:
                return True
        return False

    def explain(self, wait: TickWait, port: LinkPort, address: str) -> str:
        """Why the run ends after ``wait`` (the summary's message)."""
        timeout_s = self.config.telemetry_timeout_s
        if wait is TickWait.STALLED:
            return (f"the lockstep vehicle (system {port.target_system} on {address}) stopped "
                    f"advancing: no end-of-step SYSTEM_TIME for {2 * timeout_s:g} s although "
                    f"it is heard; are the setpoints rejected (check --signing-key on both sides) or is "
                    f"it not in lockstep?")
        silent_s = self.host.monotonic_s() - port.heard_host_s
        return (f"link lost: nothing from system {port.target_system} on {address} "
                f"for {silent_s:.1f} s (timeout {timeout_s:g} s); stopped "
                f"commanding, the vehicle's offboard-loss failsafe takes over")


class RealTimeTicks(TickSource):
    """Ticks every period of host time, on a vehicle that runs by itself."""

    starts_on_host_time = True

    def __init__(self, config: OffboardConfig, host: Clock, clock: VehicleClock):
        super().__init__(config, host, clock)
        self.setpoint_copies = config.setpoint_copies
        # The tick grid: ticks every period of vehicle time, i.e. period / rate of host time from
        # the grid's origin (taken afresh when the vehicle clock's rate changes).
        self._grid_host_s = clock.host_start_s
        self._grid_count = 0
        self._grid_rate = 1.0
        self._tick_host_s = clock.host_start_s  # host time of the last tick

    def copies_for(self, output: OutputMode | None) -> int:
        if output is not None and output.inner_loop:
            return max(self.setpoint_copies, math.ceil(INNER_LOOP_SETPOINT_HZ * self.config.period_s - 1e-9))
        return self.setpoint_copies

    def samples_between_steps(self, output: OutputMode | None) -> bool:
        return output is not None and output.inner_loop

    def start(self) -> None:
        self.clock.t_s = self.clock.now_s(self.host.monotonic_s())

    def _host_period_s(self) -> float:
        if self.clock.rate != self._grid_rate:  # a vehicle faster (or slower) than real time
            self._grid_host_s, self._grid_count = self._tick_host_s, self.count
            self._grid_rate = self.clock.rate
        return self.config.period_s / self._grid_rate

    def _due_host_s(self) -> float:
        return self._grid_host_s + (self.count + 1 - self._grid_count) * self._host_period_s()

    def skip_missed(self) -> int:
        host_period_s = self._host_period_s()
        now = self.host.monotonic_s()
        if now <= self._due_host_s() + host_period_s:
            return 0
        missed = int((now - self._grid_host_s) / host_period_s) - (self.count - self._grid_count)
        self.count += missed
        return missed

    def wait(self, receive: Receive, port: LinkPort, stream: SetpointStream) -> TickWait:
        due = self._due_host_s()
        while True:
            now = self.host.monotonic_s()
            if self.link_lost(receive, port, now):
                return TickWait.LINK_LOST
            if now >= due:
                break
            stream.send_due_copy(now)
            receive(min(due - now, stream.next_copy_host_s - now, MAX_WAIT_S))
        self.count += 1
        self._tick_host_s = self.host.monotonic_s()
        self.clock.t_s = self.clock.now_s(self._tick_host_s)
        return TickWait.TICK

    def applied_at_s(self, t_s: float) -> float:
        # The vehicle applies the setpoint when it arrives: after this step's computation, not at
        # the tick (a 10-30 ms error shows in the attitude innovations).
        return max(t_s, self.clock.now_s(self.host.monotonic_s()))

    def command_lead_s(self, delay_s: Callable[[], float]) -> float:
        return delay_s() * self.clock.rate  # host seconds of computing are rate × vehicle seconds

    def overran(self, step_s: float) -> bool:
        return step_s * self.clock.rate > self.config.period_s

    def rotor_lookback_s(self, latency_s: float) -> float:
        # The learned latency plus half a period (jitter, a lost first copy of the setpoint). A
        # command still in force beyond that is no evidence either: the report equals it.
        return latency_s + 0.5 * self.config.period_s

    def plausible(self, t_vehicle_s: float, now_host_s: float) -> bool:
        known_s = None if self.clock.offset_s is None else self.clock.now_s(now_host_s)
        return self.clock.plausible(t_vehicle_s, known_s)


class LockstepTicks(TickSource):
    """Ticks when the vehicle has stepped one period: its end-of-step markers say so."""

    defers_records = True
    inputs_exact = True
    stops_unused_streams = True

    def __init__(self, config: OffboardConfig, host: Clock, clock: VehicleClock):
        super().__init__(config, host, clock)
        self.last_tick_host_s = -math.inf

    def start(self) -> None:
        pass  # the control time is the vehicle's from its first step on

    def wait(self, receive: Receive, port: LinkPort, stream: SetpointStream) -> TickWait:
        """Wait for the markers of the step after the last tick; a vehicle that advanced by less
        is given ``lockstep_settle_s``; a setpoint unanswered for ``lockstep_repeat_s`` is sent
        again; no step for twice the link timeout while heard is a stalled vehicle."""
        cfg, clock = self.config, self.clock
        first = self.count == 0
        target_s = clock.t_s + cfg.period_s - 1e-6
        settle_until_s: float | None = None
        while True:
            have_s = clock.step_end_s
            now = self.host.monotonic_s()
            if first or have_s >= target_s:
                break
            if self.link_lost(receive, port, now):
                return TickWait.LINK_LOST
            # twice the link timeout: a vehicle that died is reported as a lost link first
            if now - max(clock.stepped_host_s, self.last_tick_host_s) > 2.0 * cfg.telemetry_timeout_s:
                return TickWait.STALLED
            if have_s > clock.t_s:  # the vehicle advanced, but by less than a period
                settle_until_s = settle_until_s or now + cfg.lockstep_settle_s
                if now >= settle_until_s:
                    break
            elif now - stream.sent_host_s >= cfg.lockstep_repeat_s:
                stream.repeat(now)  # nothing of the step came: lost on the way
            self.receive_or_write_log(receive, port, MAX_WAIT_S)
        self.last_tick_host_s = self.host.monotonic_s()
        have_s = clock.step_end_s
        clock.t_s = max(clock.t_s, have_s) if math.isfinite(have_s) else clock.t_s
        self.count += 1
        return TickWait.TICK

    def receive_or_write_log(self, receive: Receive, port: LinkPort, timeout_s: float) -> bool:
        """Take what has arrived; while nothing has, write a few queued log records (the writer
        thread would contend for the GIL once the loop computes again), then wait up to
        ``timeout_s``. A datagram waits for at most one batch of records; a backlog is written
        over several calls (False in between), so the caller's timeouts and repeats still run."""
        return bool(receive_while_writing(receive, port.write_idle, timeout_s))

    def log_ns(self) -> int:
        return max(0, round(self.clock.t_s * 1e9))

    def plausible(self, t_vehicle_s: float, now_host_s: float) -> bool:
        # the vehicle may be one step ahead of the control time: two periods of slack
        return self.clock.plausible(t_vehicle_s, self.clock.newest_s + 2.0 * self.config.period_s)


def tick_source(config: OffboardConfig, host: Clock, clock: VehicleClock) -> TickSource:
    """The tick source of ``config``'s timing."""
    return (LockstepTicks if config.lockstep else RealTimeTicks)(config, host, clock)
