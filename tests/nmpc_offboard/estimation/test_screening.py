"""Tests of the checks before the filter (nmpc_offboard.estimation.screening): values, then time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.estimation.config import EstimatorConfig, UpdateStatus
from nmpc_offboard.estimation.screening import CLOCK_WENT_BACK, TimeOrder, screen_values


@pytest.mark.parametrize(("t_s", "values", "expected"), [
    (1.0, [np.zeros(3), None], None),
    (math.nan, [np.zeros(3)], (UpdateStatus.NOT_FINITE, "t_s = nan")),
    ("soon", [np.zeros(3)], (UpdateStatus.NOT_FINITE, "t_s = 'soon'")),
    (1.0, [np.array([]), np.array([math.inf])], (UpdateStatus.WRONG_SHAPE, "")),  # shape first
    (1.0, [np.zeros(3), np.array([0.0, math.inf, 0.0])], (UpdateStatus.NOT_FINITE, "")),
])
def test_values_are_screened_for_a_finite_time_then_shape_then_finiteness(t_s, values, expected):
    assert screen_values(t_s, values) == expected


def test_a_measurement_older_than_the_filter_is_out_of_order_with_its_lag():
    order = TimeOrder(EstimatorConfig())
    assert order.check("position", 0.95, filter_t_s=1.0) == (UpdateStatus.OUT_OF_ORDER,
                                                             "0.0500 s older than the filter")
    assert order.check("position", 1.0 - 1e-10, filter_t_s=1.0) is None  # within round-off
    assert order.check("position", 0.5, filter_t_s=None) is None  # no filter time yet


def test_a_late_measurement_within_the_tolerance_passes_while_its_kind_stays_in_order():
    order = TimeOrder(EstimatorConfig(late_tolerance_s=0.025))
    assert order.check("position", 0.98, filter_t_s=1.0) is None
    order.accept("position", 0.98)
    assert order.check("position", 0.975, filter_t_s=1.0)[0] is UpdateStatus.OUT_OF_ORDER  # own kind
    assert order.check("velocity", 0.97, filter_t_s=1.0)[0] is UpdateStatus.OUT_OF_ORDER  # too late


def test_only_an_accepted_time_makes_the_next_one_of_its_kind_a_duplicate():
    order = TimeOrder(EstimatorConfig())
    assert order.check("attitude", 2.0, filter_t_s=None) is None
    assert order.check("attitude", 2.0, filter_t_s=None) is None  # not accepted: no duplicate
    order.accept("attitude", 2.0)
    assert order.check("attitude", 2.0 + 1e-10, filter_t_s=2.0) == (UpdateStatus.DUPLICATE, "")
    assert order.check("position", 2.0, filter_t_s=2.0) is None  # another kind


def test_a_run_of_measurements_older_than_the_filter_means_the_clock_went_back():
    order = TimeOrder(EstimatorConfig(clock_reset_after=3))
    order.accept("position", 5.0)
    statuses = [order.check("position", 0.1 * k, filter_t_s=5.0) for k in range(3)]
    assert [s[0] for s in statuses[:2]] == [UpdateStatus.OUT_OF_ORDER] * 2
    assert statuses[2] is CLOCK_WENT_BACK
    assert order.check("position", 5.0, filter_t_s=None) is None  # the times are forgotten


def test_a_measurement_in_order_ends_the_run():
    order = TimeOrder(EstimatorConfig(clock_reset_after=2))
    assert order.check("position", 0.1, filter_t_s=5.0)[0] is UpdateStatus.OUT_OF_ORDER
    assert order.check("attitude", 5.02, filter_t_s=5.0) is None
    assert order.check("position", 0.2, filter_t_s=5.0)[0] is UpdateStatus.OUT_OF_ORDER


def test_a_restart_forgets_the_times_and_the_run():
    order = TimeOrder(EstimatorConfig(clock_reset_after=2))
    order.accept("velocity", 1.0)
    order.check("velocity", 0.1, filter_t_s=1.0)
    order.restart()
    assert order.check("velocity", 1.0, filter_t_s=None) is None
    assert order.check("velocity", 0.1, filter_t_s=1.0)[0] is UpdateStatus.OUT_OF_ORDER
