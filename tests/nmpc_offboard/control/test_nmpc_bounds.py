"""NMPC state bounds from the interval margins: uniform one-step tightening plus inter-sample."""

import math

import numpy as np
import pytest

from nmpc_offboard.control.bounds import (
    inter_sample_margins,
    scenario_error_bounds,
    tightened_state_bounds,
)
from nmpc_offboard.control.ocp import NmpcConfig
from nmpc_offboard.intervals.tightening import ModelErrorBounds, StateConstraints, prediction_error_margins
from nmpc_offboard.model import PHI, THETA, X, Z
from nmpc_offboard.params import VehicleParams

P = VehicleParams()


def test_inter_sample_margin_is_the_chord_bound_of_the_largest_acceleration():
    m = inter_sample_margins(P, 0.1)
    thrust_acc = P.max_thrust_n / P.mass_kg
    assert m[Z] == pytest.approx((thrust_acc - 9.81) * 0.01 / 8)
    assert m[X] == pytest.approx(thrust_acc * 0.01 / 8)
    assert np.count_nonzero(m) == 3  # positions only


def test_one_step_margin_applied_uniformly_to_every_step():
    cfg = NmpcConfig(z_floor_m=0.5, max_tilt_rad=0.6)
    eb = scenario_error_bounds((2.91, 2.91, 4.36), 0.05)
    assert eb.array("disturbance_max_rad_s2") == pytest.approx(np.full(3, 4 * math.sqrt(0.05)))
    lo, hi = tightened_state_bounds(cfg, P, StateConstraints(z_floor_m=0.5, max_tilt_rad=0.6),
                                    eb, inter_sample=False)
    m1 = prediction_error_margins(P, eb, cfg.ts_s, cfg.horizon)[0]
    assert lo.shape == hi.shape == (10, 12)
    assert np.allclose(lo[:, Z], 0.5 + m1[Z]) and np.all(np.isinf(hi[:, Z]))
    assert np.allclose(hi[:, PHI], 0.6 - m1[PHI]) and np.allclose(lo[:, THETA], -0.6 + m1[THETA])
    assert np.all(np.isinf(lo[:, X]))  # unconstrained stays unconstrained


def test_without_model_error_only_the_inter_sample_margin_remains():
    cfg = NmpcConfig()
    lo, _ = tightened_state_bounds(cfg, P, StateConstraints(z_floor_m=0.0), ModelErrorBounds())
    assert lo[:, Z] == pytest.approx(np.full(10, inter_sample_margins(P, 0.1)[Z]), abs=1e-9)
