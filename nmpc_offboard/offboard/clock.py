"""The offboard loop's waiting and clocks: the first HEARTBEAT, the next tick (real time or
lockstep), catching up after a stall, and the vehicle clock as the loop knows it.

A mixin of :class:`~nmpc_offboard.offboard.loop.OffboardLoop` (see :mod:`nmpc_offboard.offboard.link`
for why not a collaborator object): waiting is receiving (``_receive``, patched on the loop by
tests and benches), and a tick moves the control time every other part reads. It holds no state:
it writes the loop's ``_tick``, ``_t_ctrl_s``, ``_stalled``, ``_last_rx_host_s``,
``_last_tick_host_s`` and the skipped-tick counters; the lockstep markers and the clock offset it
reads are kept by the receiver (:mod:`nmpc_offboard.offboard.link`).
"""

from __future__ import annotations

import math

from nmpc_offboard.errors import LinkError
from nmpc_offboard.offboard.config import LOCKSTEP_MARKERS, Phase

# A vehicle timestamp further ahead of the vehicle clock as we know it is not believed (in
# lockstep, plus two periods: the vehicle may be one step ahead of the control time). Leads of a
# few tenths of a second already push the control time past the telemetry (stale estimate).
MAX_VEHICLE_TIME_LEAD_S = 0.25
# Datagrams taken at most from the socket before the link is called lost (see _catch_up): more
# than a second of the vehicle's telemetry and a 500/s flood together.
CATCH_UP_DATAGRAMS = 2000


class ClockMixin:
    """Waiting for the vehicle and for ticks, and the control clock (no state of its own)."""

    def _wait_for_vehicle(self) -> None:
        deadline = self._host_start_s + self.config.heartbeat_timeout_s
        while self.vehicle.heartbeats == 0:
            left = deadline - self.clock.monotonic_s()
            if left <= 0:
                who = "" if self.config.target_system is None else f" (system {self.config.target_system})"
                raise LinkError(
                    f"no HEARTBEAT from a vehicle{who} on {self.address} within "
                    f"{self.config.heartbeat_timeout_s:g} s; is it running and sending to this address?")
            self._receive(min(left, 0.2))
        self._last_rx_host_s = self._heard_host_s = self.clock.monotonic_s()
        self.log.log("info", f"vehicle system {self.target_system} heard on {self.address}, "
                     f"mode {self.vehicle.mode_name}", self._log_ns())

    def _wait_tick(self) -> bool:
        """Receive until the next tick is due; False when the link is lost."""
        period = self.config.period_s
        if self.config.lockstep:
            return self._wait_lockstep(period)
        due = self._host_start_s + (self._tick + 1) * period
        now = self.clock.monotonic_s()
        if now > due + period:  # more than a whole period late: skip the missed ticks
            missed = int((now - self._host_start_s) / period) - self._tick
            self._tick += missed
            if self.phase is Phase.FLYING:
                self.record.skipped_ticks += missed
                self._recent.extend(["skipped"] * missed)
            due = self._host_start_s + (self._tick + 1) * period
        while True:
            now = self.clock.monotonic_s()
            if now - self._last_rx_host_s > self.config.telemetry_timeout_s and not self._catch_up():
                return False
            if now >= due:
                break
            self._resend_setpoint(now)
            self._receive(min(due - now, self._next_resend_host_s - now, 0.05))
        self._tick += 1
        self._t_ctrl_s = self._vehicle_now_s(self.clock.monotonic_s())
        return True

    def _wait_lockstep(self, period: float) -> bool:
        """Lockstep: wait for telemetry stamped at least one period after the last tick."""
        first = self._tick == 0
        target = self._t_ctrl_s + period - 1e-6
        settle_until: float | None = None
        while True:
            have = [self._marker_t.get(k, -math.inf) for k in LOCKSTEP_MARKERS]
            now = self.clock.monotonic_s()
            if first or min(have) >= target:
                break
            if now - self._last_rx_host_s > self.config.telemetry_timeout_s and not self._catch_up():
                return False
            stepped_s = max(self._last_progress_host_s, self._last_tick_host_s)
            # twice the link timeout: a vehicle that died is reported as a lost link first
            if now - stepped_s > 2.0 * self.config.telemetry_timeout_s:
                self._stalled = True  # heard (heartbeats) but not stepping
                return False
            if min(have) > self._t_ctrl_s:  # the vehicle advanced, but by less than a period
                settle_until = settle_until or now + self.config.lockstep_settle_s
                if now >= settle_until:
                    break
            elif now - self._setpoint_sent_host_s >= self.config.lockstep_repeat_s:
                self._repeat_lockstep_setpoint(now)  # nothing of the step came: lost on the way
            self._receive_or_write_log(0.05)
        self._last_tick_host_s = self.clock.monotonic_s()
        have_t = min(self._marker_t.get(k, -math.inf) for k in LOCKSTEP_MARKERS)
        self._t_ctrl_s = max(self._t_ctrl_s, have_t) if math.isfinite(have_t) else self._t_ctrl_s
        self._tick += 1
        return True

    def _catch_up(self) -> bool:
        """Before calling the link lost, take what is waiting in the socket; True if the vehicle
        was heard in it.

        A process descheduled for most of a second (a loaded machine) wakes up with the silence
        over the timeout and the vehicle's telemetry of that second queued behind hostile or
        foreign datagrams: that is a late loop, not a lost link. At most ``CATCH_UP_DATAGRAMS``
        are taken (a flood must not hold the loop here)."""
        heard_s = self._last_rx_host_s
        for _ in range(CATCH_UP_DATAGRAMS):
            if not self._receive(0.0):
                return False
            if self._last_rx_host_s != heard_s:
                return True
        return False

    def _vehicle_now_s(self, host_s: float) -> float:
        if self._clock_offset_s is None:
            return host_s - self._host_start_s
        return host_s - self._clock_offset_s

    def _plausible_vehicle_time(self, t_vehicle_s: float, now_host_s: float) -> bool:
        """False for a timestamp more than MAX_VEHICLE_TIME_LEAD_S ahead of the vehicle clock as
        we know it (lockstep: the newest step marker or control time, plus two periods; else host
        time mapped by the clock offset). One such frame would otherwise move the control clock
        ahead for good (the offset is a running minimum; markers a running maximum)."""
        if self.config.lockstep:
            known = max(self._t_ctrl_s, *self._marker_t.values()) if self._marker_t else self._t_ctrl_s
            known += 2.0 * self.config.period_s
        elif self._clock_offset_s is None:
            return True
        else:
            known = self._vehicle_now_s(now_host_s)
        return t_vehicle_s <= known + MAX_VEHICLE_TIME_LEAD_S

    def _log_ns(self) -> int:
        if self.config.lockstep:
            return max(0, round(self._t_ctrl_s * 1e9))
        return self.clock.wall_ns()

    def _stalled_message(self) -> str:
        stalled_s = 2 * self.config.telemetry_timeout_s
        return (f"the lockstep vehicle (system {self.target_system} on {self.address}) stopped "
                f"advancing: no end-of-step SYSTEM_TIME for {stalled_s:g} s although "
                f"it is heard; are the setpoints rejected (check --signing-key on both sides) or is "
                f"it not in lockstep?")

    def _link_lost_message(self) -> str:
        silent = self.clock.monotonic_s() - self._last_rx_host_s
        return (f"link lost: nothing from system {self.target_system} on {self.address} "
                f"for {silent:.1f} s (timeout {self.config.telemetry_timeout_s:g} s); stopped "
                f"commanding, the vehicle's offboard-loss failsafe takes over")
