"""Tests of the gated update and the recovery (nmpc_offboard.estimation.gating) on a ModelEkf."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard import model as mdl
from nmpc_offboard.estimation.config import EstimatorConfig, UpdateStatus
from nmpc_offboard.estimation.gating import GatedUpdate
from nmpc_offboard.estimation.kalman import ModelEkf, chi2_quantile
from nmpc_offboard.estimation.measurement import Measurement
from nmpc_offboard.estimation.process import process_model_function
from nmpc_offboard.params import VehicleParams

POS = (mdl.X, mdl.Y, mdl.Z)
ATTITUDE = (mdl.PHI, mdl.THETA, mdl.PSI, mdl.DPHI, mdl.DTHETA, mdl.DPSI)
STD_M = np.full(3, 0.02)


@pytest.fixture(scope="module")
def step_fn():
    return process_model_function(VehicleParams())


@pytest.fixture
def ekf(step_fn) -> ModelEkf:
    """x̂ at hover 1 m up, σ 0.1 on every state, position correlated with velocity."""
    ekf = ModelEkf(step_fn)
    ekf.x = mdl.hover_state((0.0, 0.0, 1.0), 0.0)
    P = np.eye(mdl.NX) * 0.01
    P[mdl.X, mdl.DX] = P[mdl.DX, mdl.X] = 0.005
    ekf.P = P
    return ekf


def _position(z: list[float]) -> Measurement:
    return Measurement("position", 1.0, POS, np.array(z), STD_M)


def test_a_selection_is_made_once_with_its_groups_wrapped_angles_and_gate(ekf):
    update = GatedUpdate(ekf, EstimatorConfig(gate_probability=0.99))
    sel = update.selection(ATTITUDE)
    assert update.selection(ATTITUDE) is sel
    assert sel.groups == ("angles", "rates") and sel.dof == 6
    assert sel.wrapped == ((0, mdl.PHI), (2, mdl.PSI))
    assert sel.gate == chi2_quantile(0.99, 6)
    np.testing.assert_array_equal(sel.columns, ATTITUDE)


def test_a_consistent_measurement_is_fused_with_its_nis(ekf):
    update = GatedUpdate(ekf, EstimatorConfig())
    verdict, nis = update.apply(_position([0.01, 0.0, 1.0]), update.selection(POS))
    assert verdict is None and 0.0 < nis < update.selection(POS).gate
    assert 0.0 < ekf.x[mdl.X] < 0.01 and ekf.P[mdl.X, mdl.X] < 0.01


def test_a_position_beyond_the_jump_gate_is_refused_without_an_update(ekf):
    update = GatedUpdate(ekf, EstimatorConfig(position_jump_gate_m=0.5))
    x, P = ekf.x, ekf.P
    assert update.apply(_position([0.4, 0.4, 1.0]), update.selection(POS)) == (UpdateStatus.JUMP, None)
    assert ekf.x is x and ekf.P is P
    velocity = Measurement("velocity", 1.0, (mdl.DX, mdl.DY, mdl.DZ), np.array([0.6, 0.0, 0.0]), STD_M)
    assert update.apply(velocity, update.selection(velocity.idx))[0] is not UpdateStatus.JUMP


def test_an_outlier_inside_the_jump_gate_fails_the_chi2_gate(ekf):
    update = GatedUpdate(ekf, EstimatorConfig())
    verdict, nis = update.apply(_position([0.0, 0.0, 2.0]), update.selection(POS))
    assert verdict is UpdateStatus.INNOVATION_GATE and nis > update.selection(POS).gate


def test_heading_is_unwrapped_against_the_estimate(ekf):
    ekf.x[mdl.PSI] = 3.1 + 2.0 * math.pi  # a vehicle that turned once
    update = GatedUpdate(ekf, EstimatorConfig())
    z = np.array([0.0, 0.0, 3.12 - 2.0 * math.pi, 0.0, 0.0, 0.0])  # reported in (−π, π]
    m = Measurement("attitude", 1.0, ATTITUDE, z, np.full(6, 0.01))
    assert update.apply(m, update.selection(ATTITUDE))[0] is None
    assert 3.1 + 2.0 * math.pi < ekf.x[mdl.PSI] < 3.12 + 2.0 * math.pi
    assert z[2] == 3.12 - 2.0 * math.pi  # the measurement itself is not written into


def test_recovery_forgets_the_measured_states_and_believes_the_measurement(ekf):
    update = GatedUpdate(ekf, EstimatorConfig())
    P_before = ekf.P
    dx_before = ekf.x[mdl.DX]
    update.recover(_position([1.0, -0.5, 1.0]), update.selection(POS))
    # variance 4e² + σ² for an innovation e: the gain is 1 − σ²/(4e²) to first order
    assert ekf.x[mdl.X] == pytest.approx(1.0, abs=1e-3)
    assert ekf.x[mdl.Y] == pytest.approx(-0.5, abs=1e-3)
    assert ekf.x[mdl.DX] == dx_before  # decorrelated first: the velocity is not dragged along
    assert ekf.P[mdl.X, mdl.DX] == 0.0
    assert P_before[mdl.X, mdl.DX] == 0.005  # the old P is replaced, not written into
