"""When the offboard loop must give the vehicle back: late, blind, or off track.

:class:`SafetyMonitor` watches the flying periods (:class:`~nmpc_offboard.offboard.config.TickOutcome`)
and the estimator's health, and decides; the loop carries the decision out (a
:class:`Handback` is a request for the hand-back mode). The vehicle's own autopilot holding its
position (AUTO.LOITER) does better than this loop flying stale or open-loop commands.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nmpc_offboard.estimation.config import Estimate
from nmpc_offboard.offboard.config import ExitReason, OffboardConfig, TickOutcome


@dataclass(frozen=True)
class Handback:
    """A decision to hand the vehicle back, ending the run with ``reason``."""

    reason: ExitReason
    why: str


@dataclass(frozen=True)
class BadEstimate:
    """What a tick on a bad estimate calls for: ``alarm``, the warning of a new alarm (None
    while one lasts); ``handback`` when it has lasted ``unhealthy_handback_s``."""

    alarm: str | None
    handback: Handback | None


class SafetyMonitor:
    """The overrun window, the tracking error and the estimator's health of one flight."""

    def __init__(self, config: OffboardConfig):
        self.config = config
        self.unhealthy = False  # the estimate is bad now (a hover command flies)
        self._unhealthy_since_s = 0.0
        self._recent: list[TickOutcome] = []  # the last flying periods, oldest first

    def skipped(self, periods: int) -> None:
        """``periods`` flying periods were missed entirely."""
        self._recent.extend([TickOutcome.SKIPPED] * periods)

    def estimate_bad(self, t_s: float, estimate: Estimate | None, flying: bool) -> BadEstimate:
        """The estimate at control time ``t_s`` is missing or unhealthy: a hover command flies.

        A hover command holds thrust, not position: a vehicle moving when the estimate went bad
        keeps moving. So after ``unhealthy_handback_s`` of it, flying, the vehicle goes back.
        """
        why = "no estimate" if estimate is None else (estimate.reason or "unhealthy")
        if not self.unhealthy:
            self.unhealthy = True
            self._unhealthy_since_s = t_s
            return BadEstimate(f"estimator unhealthy ({why}): hover setpoint", None)
        lasted_s = t_s - self._unhealthy_since_s
        if flying and lasted_s >= self.config.unhealthy_handback_s:
            return BadEstimate(None, Handback(ExitReason.ESTIMATOR_UNHEALTHY,
                                              f"estimator unhealthy for {lasted_s:.1f} s ({why})"))
        return BadEstimate(None, None)

    def estimate_good(self) -> bool:
        """The estimate is healthy; True when that ends an alarm (control resumes)."""
        recovered, self.unhealthy = self.unhealthy, False
        return recovered

    def judge(self, outcome: TickOutcome, error_m: float, solve_ms: Sequence[float]) -> Handback | None:
        """One more flying period; a hand-back when the loop cannot fly the vehicle.

        More than ``max_overrun_fraction`` bad periods (not :attr:`TickOutcome.OK`) in the last
        ``overrun_window`` (judged from half a window on) means stale or open-loop commands; a
        position error ``error_m`` beyond ``max_tracking_error_m`` (not judged on a hover) means
        the vehicle is not where it should be. ``solve_ms``: the step times so far (the message).
        """
        cfg = self.config
        self._recent = [*self._recent, outcome][-cfg.overrun_window:]
        bad = [k for k in self._recent if k is not TickOutcome.OK]
        seen = len(self._recent)
        if seen >= cfg.overrun_window // 2 and len(bad) > cfg.max_overrun_fraction * cfg.overrun_window:
            hover = bad.count(TickOutcome.HOVER)
            late = len(bad) - hover
            steps = solve_ms[-seen:]
            median = f", median step {float(np.median(steps)):.0f} ms" if len(steps) else ""
            reason = ExitReason.ESTIMATOR_UNHEALTHY if hover > late else ExitReason.DEADLINE_MISSED
            return Handback(reason, f"{late} of the last {seen} periods of {cfg.period_s * 1e3:.0f} ms "
                            f"were late and {hover} flew on a bad estimate{median}")
        if outcome is not TickOutcome.HOVER and error_m > cfg.max_tracking_error_m:
            return Handback(ExitReason.TRACKING_LOST,
                            f"position error {error_m:.2f} m exceeds {cfg.max_tracking_error_m:g} m")
        return None
