"""The vehicle's clock as the offboard loop knows it, and the control time.

Estimation runs on the vehicle's clock (``time_boot_ms``/``time_usec``, DESIGN.md §2), deadlines
on the host's. :class:`VehicleClock` relates the two from the telemetry: the rate (vehicle
seconds per host second: 1 for a real vehicle, the speed factor of a simulator run faster than
real time, e.g. PX4's ``PX4_SIM_SPEED_FACTOR``), the offset (the running minimum of host −
vehicle time / rate: the least delayed frame is the best estimate), the newest end-of-step
marker of a lockstep vehicle, and the control time of the current tick. It also says which
timestamps not to believe: one forged far-future frame would otherwise move the offset or a
marker for good.

The rate is the slope of the line that bounds vehicle time over host time from above, as
close as it can (a timestamp is only ever late: it left the vehicle before it was read, and
frames that waited in the socket while the loop was busy are later still; the least delayed
ones lie on that line): the edge of the points' upper convex hull that minimises the summed
delay, the clock-skew estimate of Moon, Skelly and Towsley (1999). One point per
``RATE_SAMPLE_S`` of host time (its least delayed stamp), once ``RATE_MIN_SPAN_S`` have passed;
within ``RATE_SNAP`` of 1 the rate is 1 exactly (a vehicle in real time only jitters).
"""

from __future__ import annotations

import collections
import itertools
import math

from nmpc_offboard.offboard.config import LOCKSTEP_MARKERS

# A vehicle timestamp further ahead of the vehicle clock as we know it is not believed (in
# lockstep, plus two periods: the vehicle may be one step ahead of the control time). Leads of a
# few tenths of a second already push the control time past the telemetry (stale estimate).
MAX_VEHICLE_TIME_LEAD_S = 0.25
RATE_SAMPLE_S = 0.25  # host time each sample of the fit stands for (its least delayed stamp)
RATE_MIN_SPAN_S = 4.0  # host time the samples must span before the rate is used
RATE_SNAP = 0.05  # a rate within 5 % of 1 is a vehicle in real time (speed factors are larger)
RATE_SAMPLES = 240  # the fit's window: a minute of host time
RECENT = 256  # timestamps the offset is taken over when the rate changes


class VehicleClock:
    """Host ↔ vehicle time, the end-of-step markers and the control time of one run.

    Parameters
    ----------
    host_start_s : host monotonic time the run began; until the first vehicle timestamp the
        vehicle clock is taken as host time since then.
    fit_rate : measure the rate (real time); a lockstep vehicle steps when told, its time is
        not a clock that runs (rate 1, and the control time is its own).
    """

    def __init__(self, host_start_s: float, fit_rate: bool = True):
        self.fit_rate = fit_rate
        self.host_start_s = host_start_s
        self.offset_s: float | None = None  # min(host − vehicle) over telemetry
        self.t_s = 0.0  # control time: the current tick's instant on the vehicle's clock
        self.markers_s: dict[str, float] = {}  # newest vehicle time of each end-of-step marker
        self.stepped_host_s = -math.inf  # host time a marker last advanced (the vehicle stepped)
        self.rate = 1.0  # vehicle seconds per host second
        self._rate_samples: collections.deque[tuple[float, float]] = collections.deque(maxlen=RATE_SAMPLES)
        self._recent: collections.deque[tuple[float, float]] = collections.deque(maxlen=RECENT)
        self._window: tuple[float, float, float] | None = None

    def now_s(self, host_s: float) -> float:
        """The vehicle time at host time ``host_s`` (host time since the start before telemetry)."""
        if self.offset_s is None:
            return host_s - self.host_start_s
        return (host_s - self.offset_s) * self.rate

    def host_at(self, t_vehicle_s: float) -> float:
        """The host time at which the vehicle clock reads ``t_vehicle_s`` (the inverse of
        :meth:`now_s`)."""
        if self.offset_s is None:
            return t_vehicle_s + self.host_start_s
        return t_vehicle_s / self.rate + self.offset_s

    def observe(self, name: str, t_vehicle_s: float, now_host_s: float) -> bool:
        """Take in a (believed) timestamp of message ``name`` received at ``now_host_s``; True
        for the run's first one, when the vehicle clock stops being host time."""
        first = self.offset_s is None
        self._recent.append((now_host_s, t_vehicle_s))
        if self.fit_rate:
            self._sample_rate(now_host_s, t_vehicle_s)
        offset = now_host_s - t_vehicle_s / self.rate
        if self.offset_s is None or offset < self.offset_s:
            self.offset_s = offset
        if name in LOCKSTEP_MARKERS:
            if t_vehicle_s > self.markers_s.get(name, -math.inf):
                self.stepped_host_s = now_host_s
            self.markers_s[name] = max(self.markers_s.get(name, -math.inf), t_vehicle_s)
        return first

    def _sample_rate(self, host_s: float, t_vehicle_s: float) -> None:
        """Keep the least delayed stamp of the current RATE_SAMPLE_S window; refit when a
        window closes."""
        window = self._window
        if window is not None and host_s - window[0] < RATE_SAMPLE_S:
            if t_vehicle_s / self.rate - host_s > window[2] / self.rate - window[1]:
                self._window = (window[0], host_s, t_vehicle_s)
            return
        if window is not None:
            self._rate_samples.append((window[1], window[2]))
            self._fit_rate()
        self._window = (host_s, host_s, t_vehicle_s)  # (window start, host, vehicle)

    def _fit_rate(self) -> None:
        """Refit the rate; when it changes, the offset is taken afresh over the recent stamps."""
        samples = self._rate_samples
        if samples[-1][0] - samples[0][0] < RATE_MIN_SPAN_S:
            return
        slope = upper_bound_slope(list(samples))
        rate = 1.0 if not math.isfinite(slope) or abs(slope - 1.0) <= RATE_SNAP else slope
        if rate <= 0.0 or abs(rate - self.rate) <= 0.002 * self.rate:
            return
        self.rate = rate
        self.offset_s = min(hs - vs / rate for hs, vs in self._recent)

    @property
    def step_end_s(self) -> float:
        """The vehicle time every end-of-step marker has reached (−inf before all came)."""
        return min(self.markers_s.get(k, -math.inf) for k in LOCKSTEP_MARKERS)

    @property
    def newest_s(self) -> float:
        """The newest vehicle time known from the markers or the control time."""
        return max(self.t_s, *self.markers_s.values()) if self.markers_s else self.t_s

    @staticmethod
    def plausible(t_vehicle_s: float, known_s: float | None) -> bool:
        """False for a timestamp more than MAX_VEHICLE_TIME_LEAD_S ahead of ``known_s``, the
        vehicle time as known (None: nothing known yet, anything goes)."""
        return known_s is None or t_vehicle_s <= known_s + MAX_VEHICLE_TIME_LEAD_S


def upper_bound_slope(points: list[tuple[float, float]]) -> float:
    """The slope of the line above every (host, vehicle) point that minimises the summed vertical
    distance to them: an edge of their upper convex hull (points in increasing host time)."""
    hull: list[tuple[float, float]] = []
    for p in points:
        while len(hull) >= 2:
            (h1, v1), (h2, v2) = hull[-2], hull[-1]
            if (h2 - h1) * (p[1] - v1) - (v2 - v1) * (p[0] - h1) >= 0.0:
                hull.pop()  # hull[-1] lies on or below the chord to p: not on the upper hull
            else:
                break
        hull.append(p)
    n = len(points)
    h_sum = sum(h for h, _ in points)
    best, best_slope = math.inf, math.nan
    for (h1, v1), (h2, v2) in itertools.pairwise(hull):
        if h2 <= h1:
            continue
        slope = (v2 - v1) / (h2 - h1)
        cost = slope * h_sum + n * (v1 - slope * h1)  # Σ (line − v) up to a constant
        if cost < best:
            best, best_slope = cost, slope
    return best_slope
