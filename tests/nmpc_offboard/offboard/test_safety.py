"""SafetyMonitor: when the loop gives the vehicle back (late, blind, off track)."""

from __future__ import annotations

import numpy as np

from nmpc_offboard.estimation.config import Estimate
from nmpc_offboard.offboard.config import ExitReason, OffboardConfig, TickOutcome
from nmpc_offboard.offboard.safety import SafetyMonitor

OK, OVERRUN, HOVER = TickOutcome.OK, TickOutcome.OVERRUN, TickOutcome.HOVER


def test_more_than_half_a_window_late_hands_back_as_a_missed_deadline():
    safety = SafetyMonitor(OffboardConfig())  # window 20, at most half of it bad
    decisions = [safety.judge(OVERRUN, 0.0, [150.0] * (k + 1)) for k in range(11)]
    assert all(d is None for d in decisions[:10])
    assert decisions[10].reason is ExitReason.DEADLINE_MISSED
    assert "11 of the last 11 periods of 100 ms were late and 0 flew" in decisions[10].why
    assert "median step 150 ms" in decisions[10].why


def test_skipped_periods_count_as_late_and_a_blind_majority_is_an_unhealthy_estimator():
    safety = SafetyMonitor(OffboardConfig())
    safety.skipped(4)
    for _ in range(6):
        assert safety.judge(HOVER, np.nan, []) is None
    decision = safety.judge(HOVER, np.nan, [])
    assert decision.reason is ExitReason.ESTIMATOR_UNHEALTHY and "4 of the last 11" in decision.why


def test_good_periods_dilute_the_window_and_only_a_real_step_judges_the_tracking():
    safety = SafetyMonitor(OffboardConfig(max_tracking_error_m=3.0))
    for k in range(40):
        assert safety.judge(OVERRUN if k % 4 == 0 else OK, 1.0, [1.0]) is None  # a quarter late
    assert safety.judge(HOVER, 5.0, []) is None  # a hover's error is not the controller's
    decision = safety.judge(OK, 3.5, [1.0])
    assert decision.reason is ExitReason.TRACKING_LOST and "3.50 m exceeds 3 m" in decision.why


def test_a_bad_estimate_alarms_once_and_hands_back_only_flying_after_the_limit():
    safety = SafetyMonitor(OffboardConfig(unhealthy_handback_s=1.0))
    bad = Estimate(0.0, np.zeros(12), np.zeros(12), False, "innovation check failed")
    first = safety.estimate_bad(10.0, bad, flying=True)
    assert first.alarm == "estimator unhealthy (innovation check failed): hover setpoint"
    assert first.handback is None and safety.unhealthy
    assert safety.estimate_bad(10.5, None, flying=True) == type(first)(None, None)
    assert safety.estimate_bad(11.0, None, flying=False).handback is None  # handing back already
    late = safety.estimate_bad(11.0, None, flying=True)
    assert late.handback.reason is ExitReason.ESTIMATOR_UNHEALTHY
    assert late.handback.why == "estimator unhealthy for 1.0 s (no estimate)"
    assert safety.estimate_good() is True and safety.estimate_good() is False
