"""Which rotor speeds the vehicle really applied when: commands sent + the vehicle's own reports.

Why: in real time a setpoint reaches the vehicle 10-40 ms after it is sent (link latency and
jitter), a lost one leaves the previous speeds in force, and the EKF's process model needs the
input the vehicle applied, to the millisecond (a torque applied 20 ms off in time is an
attitude innovation far beyond the gate). The vehicle reports what it applies
(ACTUATOR_OUTPUT_STATUS: rotor speeds in rad/s, stamped with its own clock); this module turns
those reports and the commands sent into the schedule of inputs the estimator should use:

* up to the newest report, the reported speeds; a change between two reports is placed where
  the matching command was expected to land (sent time + the learned latency), clipped to the
  interval between the two reports (the middle of it when no command matches, e.g. in the
  rates mode where the vehicle's own rate loop sets the speeds);
* after the newest report, the commands not yet seen applied, each from its sent time plus the
  learned latency.

Numeric only: no I/O, no clock; times are the vehicle's clock in seconds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

MAX_PENDING_COMMANDS = 64  # a few seconds of commands at 10-50 Hz
LATENCY_GAIN = 0.1  # per observed command: the learned latency moves this fraction of the error
MAX_LATENCY_S = 0.25


@dataclass(frozen=True)
class InputChange:
    """Rotor speeds ``omega_rad_s`` in force from vehicle time ``t_s`` on, that time uncertain by
    ``timing_std_s`` (a standard deviation)."""

    t_s: float
    omega_rad_s: np.ndarray
    timing_std_s: float = 0.0


class AppliedInputs:
    """Reconstructs the applied rotor speeds from the commands sent and the vehicle's reports.

    ``match_tol_rad_s``: a reported speed vector within this (max-norm) of a command is that
    command (the wire and the vehicle's clipping change it by round-off only).
    """

    def __init__(self, match_tol_rad_s: float = 0.5):
        self.match_tol_rad_s = float(match_tol_rad_s)
        self.latency_s = 0.0
        self.reports = 0
        self.matched = 0
        self._sent: deque[tuple[float, np.ndarray]] = deque(maxlen=MAX_PENDING_COMMANDS)
        self._last: tuple[float, np.ndarray] | None = None
        self._interval_s = 0.0  # spacing of the last two reports

    @property
    def reported_until_s(self) -> float | None:
        """Time of the newest report (None before the first)."""
        return None if self._last is None else self._last[0]

    def command(self, t_sent_s: float, omega_rad_s: np.ndarray) -> InputChange:
        """A command was sent at vehicle time ``t_sent_s``: where the schedule expects it."""
        omega = np.array(omega_rad_s, dtype=float)
        self._sent.append((float(t_sent_s), omega))
        return InputChange(self._expected_s(float(t_sent_s)), omega, self._unreported_std_s())

    def clear_commands(self) -> None:
        """Forget the commands in flight (their inputs are not what the estimator gets)."""
        self._sent.clear()

    def report(self, t_s: float, omega_rad_s: np.ndarray) -> list[InputChange] | None:
        """The vehicle applied ``omega_rad_s`` at ``t_s``: the schedule from the previous report on
        (the reported input, then the commands still in flight), or None for a report not newer
        than the last one (duplicate or reordered)."""
        t = float(t_s)
        w = np.array(omega_rad_s, dtype=float)
        prev = self._last
        if prev is not None and t <= prev[0]:
            return None
        self._last = (t, w)
        self.reports += 1
        while self._sent and self._sent[0][0] < t - MAX_LATENCY_S:
            self._sent.popleft()  # never seen applied (lost, or the vehicle's own loop sets Ω)
        k = self._match(w)
        std = 0.0
        if prev is not None:
            self._interval_s = t - prev[0]
        if prev is None:
            start = t
        elif self._same(w, prev[1]):
            start = prev[0]  # nothing changed: any change predicted before t did not happen
        elif k is not None:
            std = self._interval_s / math.sqrt(12.0)  # somewhere between the two reports
            t_sent = self._sent[k][0]
            start = min(max(self._expected_s(t_sent), prev[0]), t)
            self._learn(max(prev[0] - t_sent, 0.0), t - t_sent)
        else:
            start = 0.5 * (prev[0] + t)
            std = self._interval_s / math.sqrt(12.0)
        if k is not None:
            self.matched += 1
            for _ in range(k + 1):  # this command and the older ones are applied or superseded
                self._sent.popleft()
        changes = [InputChange(start, w, std)]
        if prev is not None and start > prev[0]:  # up to the change, the previous report held
            changes.insert(0, InputChange(prev[0], prev[1]))
        for t_sent, omega in self._sent:
            changes.append(InputChange(max(self._expected_s(t_sent), t + 1e-6), omega,
                                       self._unreported_std_s()))
        return changes

    # ---- internals -------------------------------------------------------------------------
    def _expected_s(self, t_sent_s: float) -> float:
        return t_sent_s + self.latency_s

    def _unreported_std_s(self) -> float:
        """Timing uncertainty of a command not yet seen applied: that of a uniform arrival within
        one report interval (the learned latency places it, the jitter is not known)."""
        return self._interval_s / math.sqrt(12.0)

    def _same(self, a: np.ndarray, b: np.ndarray) -> bool:
        # Plain floats: four values, compared several times for every report (NumPy's calls on
        # them cost ~10 µs). NaN compares unequal, as NumPy's max would make it.
        tol = self.match_tol_rad_s
        return all(abs(x - y) <= tol for x, y in zip(a.tolist(), b.tolist(), strict=True))

    def _match(self, w: np.ndarray) -> int | None:
        """Index of the newest command in flight that the report shows applied."""
        for k in range(len(self._sent) - 1, -1, -1):
            if self._same(self._sent[k][1], w):
                return k
        return None

    def _learn(self, at_least_s: float, at_most_s: float) -> None:
        """One command's latency was in [at_least_s, at_most_s] (the reports bracket it): move the
        estimate toward that interval if outside (a midpoint would bias it by half a report
        period on a link without latency)."""
        if not (math.isfinite(at_least_s) and math.isfinite(at_most_s)):
            return
        lo, hi = max(at_least_s, 0.0), min(at_most_s, MAX_LATENCY_S)
        target = min(max(self.latency_s, lo), max(lo, hi))
        self.latency_s += LATENCY_GAIN * (target - self.latency_s)
