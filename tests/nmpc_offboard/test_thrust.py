"""PX4's thrust scales: the hover-thrust scale, THR_MDL_FAC's curve and PX4's inverse of it."""

import math
from pathlib import Path

import numpy as np
import pytest

import nmpc_offboard
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.params import load_params
from nmpc_offboard.thrust import (
    ThrustModel,
    relative_thrust_from_signal,
    signal_from_pwm,
    signal_from_relative_thrust,
)

REPO_ROOT = Path(nmpc_offboard.__file__).resolve().parent.parent
G = 9.81


def px4_inverse(control: float, thrust_factor: float) -> float:
    """FunctionMotors::updateValues (PX4 src/lib/mixer_module/functions/FunctionMotors.hpp),
    transcribed: relative thrust → motor signal, 0 < factor ≤ 1, non-reversible motor."""
    a = thrust_factor
    b = 1.0 - thrust_factor
    tmp1 = b / (2.0 * a)
    tmp2 = b * b / (4.0 * a * a)
    return -tmp1 + math.sqrt(tmp2 + control / a) if control > 0.0 else 0.0


def test_hover_thrust_sets_the_scale():
    m = ThrustModel.from_hover(1.0 * G, 0.5)  # SIH: 1 kg, MPC_THR_HOVER 0.5
    assert m.full_thrust_n == pytest.approx(19.62)
    assert m.newtons(0.5) == pytest.approx(G)
    assert m.normalised(G) == pytest.approx(0.5)
    assert m.hover_thrust(G) == pytest.approx(0.5)
    assert m.newtons(0.25) == pytest.approx(G / 2)  # linear in u (module docstring)


def test_file_scale_of_the_sih_quad_x_is_its_four_rotors():
    p = load_params(REPO_ROOT / "docs" / "vehicles" / "px4_sih_quadx.toml")
    m = ThrustModel.from_params(p)
    assert m.full_thrust_n == pytest.approx(20.0)  # 4 × SIH_T_MAX
    assert m.hover_thrust(p.hover_thrust_n) == pytest.approx(0.4905)


def test_newtons_and_normalised_round_trip_and_clip():
    m = ThrustModel.from_hover(2.0643 * G, 0.6)
    u = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(m.normalised(m.newtons(u)), u, rtol=0, atol=1e-15)
    assert m.normalised(-3.0) == 0.0 and m.normalised(1e3) == 1.0
    assert m.newtons(1.7) == pytest.approx(m.full_thrust_n)
    assert isinstance(m.newtons(0.3), float) and isinstance(m.newtons(u), np.ndarray)


@pytest.mark.parametrize("f", [0.0, 0.3, 0.5, 0.8, 1.0])
def test_curve_and_inverse_round_trip(f):
    x = np.linspace(0.0, 1.0, 201)
    t = relative_thrust_from_signal(x, f)
    assert t[0] == 0.0 and t[-1] == pytest.approx(1.0)
    assert np.all(np.diff(t) > 0.0)  # monotone: the inverse exists
    np.testing.assert_allclose(signal_from_relative_thrust(t, f), x, rtol=0, atol=1e-12)


@pytest.mark.parametrize("f", [0.1, 0.3, 0.65, 1.0])
def test_inverse_equals_px4s_formula(f):
    for t in np.linspace(0.0, 1.0, 41):
        assert signal_from_relative_thrust(t, f) == pytest.approx(px4_inverse(t, f), abs=1e-12)


def test_known_values():
    assert relative_thrust_from_signal(0.5, 0.3) == pytest.approx(0.3 * 0.25 + 0.7 * 0.5)  # 0.425
    assert signal_from_relative_thrust(0.425, 0.3) == pytest.approx(0.5)
    assert signal_from_relative_thrust(0.25, 1.0) == pytest.approx(0.5)  # thrust ∝ signal²
    assert signal_from_relative_thrust(0.25, 0.0) == 0.25  # THR_MDL_FAC 0: identity (SIH)
    assert signal_from_pwm(1500.0) == pytest.approx(0.5)
    assert signal_from_pwm([900.0, 2100.0]).tolist() == [0.0, 1.0]


def test_rotor_thrust_from_a_motor_signal():
    m = ThrustModel(full_thrust_n=20.0, thr_mdl_fac=1.0)
    assert m.rotor_thrust_from_signal(0.5) == pytest.approx(5.0 * 0.25)
    pwm = signal_from_pwm(1750.0)
    assert m.rotor_thrust_from_signal(pwm) == pytest.approx(5.0 * 0.75**2)


@pytest.mark.parametrize(("make", "field"), [
    (lambda: ThrustModel.from_hover(9.81, 0.0), "hover_thrust"),
    (lambda: ThrustModel.from_hover(9.81, 1.0), "hover_thrust"),
    (lambda: ThrustModel.from_hover(9.81, float("nan")), "hover_thrust"),
    (lambda: ThrustModel.from_hover(-1.0, 0.5), "weight_n"),
    (lambda: ThrustModel(20.0, thr_mdl_fac=1.5), "thr_mdl_fac"),
    (lambda: ThrustModel(0.0), "full_thrust_n"),
    (lambda: relative_thrust_from_signal(0.5, -0.1), "thr_mdl_fac"),
    (lambda: signal_from_pwm(1500.0, 2000.0, 1000.0), "pwm_max_us"),
])
def test_bad_values_name_the_field(make, field):
    with pytest.raises(ParamsError, match=field):
        make()
