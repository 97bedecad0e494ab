"""Tests of the health verdict (nmpc_offboard.estimation.health) on events told by hand.

Each reason is made to hold alone and checked to appear exactly then; the order test makes all
of them hold at once and takes them away one by one, so each in turn is the first one found.
"""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_offboard import model as mdl
from nmpc_offboard.estimation.config import EstimatorConfig
from nmpc_offboard.estimation.health import HealthMonitor

FULL = ("angles", "rates", "position", "velocity")  # the groups of an attitude+position start
GOOD_P = np.eye(mdl.NX) * 1e-3


def _monitor(t_s: float = 0.0, **config: object) -> HealthMonitor:
    """A monitor of a filter initialised at ``t_s`` and settled (settle_updates = 0)."""
    monitor = HealthMonitor(EstimatorConfig(**{"settle_updates": 0, **config}))
    monitor.initialised(t_s, FULL)
    return monitor


def _reason(monitor: HealthMonitor, t_s: float | None = 0.0, P: np.ndarray = GOOD_P) -> str:
    health = monitor.verdict(t_s, P, None)
    assert health.healthy == (health.reason == "")
    return health.reason


def test_a_settled_fresh_consistent_filter_is_healthy():
    assert _reason(_monitor()) == ""


def test_not_initialised_names_the_groups_still_missing_and_wins_over_everything():
    monitor = _monitor()
    for _ in range(30):
        monitor.rejected("position")
    health = monitor.verdict(100.0, np.full((mdl.NX, mdl.NX), np.nan), ["angles", "position"])
    assert not health.healthy and health.reason == "not initialised: waiting for angles, position"
    assert monitor.verdict(0.0, GOOD_P, []).reason == "not initialised: waiting for data"


def test_diverging_appears_at_the_limit_of_rejections_in_a_row_and_asks_for_recovery_after_it():
    monitor = _monitor(max_consecutive_rejections=3)
    assert [monitor.rejected("velocity") for _ in range(2)] == [False, False]
    assert _reason(monitor) == ""
    assert monitor.rejected("velocity") is False
    assert _reason(monitor) == "diverging: 3 velocity measurements rejected in a row"
    assert monitor.rejected("velocity") is True  # one more than the limit: recover
    assert _reason(monitor) == "diverging: 4 velocity measurements rejected in a row"


def test_a_fused_measurement_ends_the_run_of_rejections_of_its_own_kind_only():
    monitor = _monitor(max_consecutive_rejections=2)
    monitor.rejected("position")
    monitor.fused("position", 0.0, ("position",), nis=3.0, dof=3)
    monitor.rejected("position")
    assert _reason(monitor) == ""
    monitor.rejected("attitude")
    monitor.rejected("attitude")
    monitor.fused("position", 0.0, ("position",), nis=3.0, dof=3)
    assert _reason(monitor) == "diverging: 2 attitude measurements rejected in a row"


def test_a_required_group_ages_past_the_limit_unless_fused_again():
    monitor = _monitor(max_measurement_age_s=0.5)
    assert _reason(monitor, 0.5) == ""  # at the limit: still fresh
    assert _reason(monitor, 0.75) == "no angles measurement fused for 0.75 s"
    assert _reason(monitor, None) == ""  # no time known: no age
    monitor.fused("attitude", 0.7, ("angles", "rates"), nis=6.0, dof=6)
    assert _reason(monitor, 0.75) == "no position measurement fused for 0.75 s"
    monitor.fused("position", 0.7, ("position",), nis=3.0, dof=3)
    assert _reason(monitor, 0.75) == ""


def test_a_rejected_measurement_does_not_refresh_its_group():
    monitor = _monitor(max_measurement_age_s=0.5)
    monitor.rejected("position")
    assert _reason(monitor, 0.6) == "no angles measurement fused for 0.60 s"


def test_under_paper20_only_velocity_and_rates_must_stay_fresh():
    monitor = _monitor(measurements="paper20")
    monitor.initialised(0.0, ("velocity", "rates"))
    monitor.fused("velocity", 0.9, ("velocity",), nis=3.0, dof=3)
    assert _reason(monitor, 0.9) == "no rates measurement fused for 0.90 s"
    monitor.fused("attitude", 0.9, ("rates",), nis=1.0, dof=1)
    assert _reason(monitor, 0.9) == ""


def test_after_a_reset_without_a_time_the_first_fused_measurement_anchors_the_other_groups():
    monitor = _monitor()
    monitor.initialised(None, FULL)
    assert _reason(monitor, 5.0) == "no measurement fused since the reset"
    monitor.fused("velocity", 5.0, ("velocity",), nis=3.0, dof=3)
    assert _reason(monitor, 5.4) == ""  # angles and position count from the first fusion
    assert _reason(monitor, 5.6) == "no angles measurement fused for 0.60 s"


@pytest.mark.parametrize(("P", "reason"), [
    (np.where(np.eye(mdl.NX) > 0, np.inf, 0.0), "covariance not finite"),
    (GOOD_P + np.triu(np.full((mdl.NX, mdl.NX), 1e-3), 1), "covariance not symmetric"),
    (-GOOD_P, "covariance not positive semi-definite"),
    (np.eye(mdl.NX) * 10.0, "covariance trace 120 > 100.0"),
])
def test_a_covariance_problem_is_named(P, reason):
    assert _reason(_monitor(), P=P) == reason


def test_the_covariance_verdict_follows_P_from_call_to_call():
    monitor = _monitor()
    P = GOOD_P.copy()
    assert _reason(monitor, P=P) == ""
    P[0, 0] = np.nan  # written into: the cached verdict is not reused
    assert _reason(monitor, P=P) == "covariance not finite"
    P[0, 0] = 1e-3
    assert _reason(monitor, P=P) == ""


def test_under_paper20_the_trace_leaves_out_position_and_heading():
    P = np.eye(mdl.NX) * 1e-3
    P[[mdl.X, mdl.Y, mdl.Z, mdl.PSI], [mdl.X, mdl.Y, mdl.Z, mdl.PSI]] = 1e3
    assert _reason(_monitor(), P=P).startswith("covariance trace")
    monitor = _monitor(measurements="paper20")
    monitor.initialised(0.0, ("velocity", "rates"))
    assert _reason(monitor, P=P) == ""


def test_inconsistent_innovations_appear_above_the_limit_and_clear_as_they_become_consistent():
    monitor = _monitor(nis_window=4, max_mean_nis=2.0)
    monitor.fused("position", 0.0, ("position",), nis=9.0, dof=3)  # mean 1 + (3 − 1)/4 = 1.5
    assert _reason(monitor) == ""
    monitor.fused("position", 0.0, ("position",), nis=15.0, dof=3)  # 1.5 + (5 − 1.5)/4 = 2.375
    assert _reason(monitor) == "innovations inconsistent: mean NIS/dof 2.4 > 2.0"
    monitor.fused("position", 0.0, ("position",), nis=3.0, dof=3)  # 2.375 − 1.375/4 = 2.03
    assert _reason(monitor).startswith("innovations inconsistent")
    monitor.fused("position", 0.0, ("position",), nis=3.0, dof=3)
    assert _reason(monitor) == ""


def test_settling_counts_down_one_per_fused_update_after_initialisation():
    monitor = HealthMonitor(EstimatorConfig(settle_updates=3))
    monitor.initialised(0.0, FULL)
    monitor.rejected("attitude")  # a rejection is not an update: it does not count
    reasons = [_reason(monitor)]
    for _ in range(3):
        monitor.fused("attitude", 0.0, ("angles", "rates"), nis=6.0, dof=6)
        reasons.append(_reason(monitor))
    assert reasons == [f"settling: {n} more updates after (re)initialisation" for n in (3, 2, 1)] + [""]


def test_a_recovery_restarts_the_innovation_mean_and_settling():
    monitor = _monitor(settle_updates=2, max_consecutive_rejections=1, nis_window=1, max_mean_nis=2.0)
    monitor.fused("position", 0.0, ("position",), nis=30.0, dof=3)
    monitor.rejected("position")
    assert monitor.rejected("position") is True
    monitor.recovered("position", 0.0, ("position",))
    assert _reason(monitor) == "settling: 2 more updates after (re)initialisation"
    monitor.fused("position", 0.0, ("position",), nis=3.0, dof=3)
    monitor.fused("position", 0.0, ("position",), nis=3.0, dof=3)
    assert _reason(monitor) == ""


def test_the_first_reason_wins_in_the_documented_order():
    monitor = HealthMonitor(EstimatorConfig(settle_updates=10, max_consecutive_rejections=1,
                                            max_mean_nis=2.0, nis_window=1))
    monitor.initialised(0.0, FULL)
    monitor.fused("velocity", 0.0, ("velocity",), nis=30.0, dof=3)  # mean NIS/dof 10
    monitor.rejected("attitude")
    bad_P = np.eye(mdl.NX) * 10.0
    # all six hold at t = 1 s; each is taken away in turn, revealing the next one
    assert monitor.verdict(1.0, bad_P, ["position"]).reason.startswith("not initialised")
    assert _reason(monitor, 1.0, bad_P).startswith("diverging")
    monitor.fused("attitude", 1.0, ("angles", "rates"), nis=60.0, dof=6)
    assert _reason(monitor, 1.0, bad_P) == "no position measurement fused for 1.00 s"
    monitor.fused("position", 1.0, ("position",), nis=30.0, dof=3)
    assert _reason(monitor, 1.0, bad_P).startswith("covariance trace")
    assert _reason(monitor, 1.0).startswith("innovations inconsistent")
    monitor.fused("velocity", 1.0, ("velocity",), nis=3.0, dof=3)  # mean NIS/dof 1
    assert _reason(monitor, 1.0) == "settling: 6 more updates after (re)initialisation"
    for _ in range(6):
        monitor.fused("velocity", 1.0, ("velocity",), nis=3.0, dof=3)
    assert _reason(monitor, 1.0) == ""


def test_a_restart_clears_every_reason_and_settling_starts_over():
    monitor = HealthMonitor(EstimatorConfig(settle_updates=2, max_consecutive_rejections=1,
                                            max_mean_nis=2.0))
    monitor.initialised(0.0, FULL)
    monitor.fused("position", 0.0, ("position",), nis=300.0, dof=3)  # mean 1 + 99/50 = 2.98
    monitor.rejected("attitude")
    assert _reason(monitor, 2.0).startswith("diverging")
    monitor.restart()
    assert _reason(monitor, 2.0) == "no measurement fused since the reset"  # nothing counts now
    monitor.initialised(2.0, FULL)
    assert _reason(monitor, 2.0) == "settling: 2 more updates after (re)initialisation"
    for _ in range(2):
        monitor.fused("velocity", 2.0, ("velocity",), nis=3.0, dof=3)
    assert _reason(monitor, 2.0) == ""  # the mean NIS started over at 1 too
