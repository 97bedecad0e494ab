"""Rotor geometry of VehicleParams: M of (3) and Ω_r derived from rotor positions and spins.

The default ("+" layout of (3) at ℓ = 0.23 m) must reproduce the previous hard-coded matrix bit
for bit; other layouts are checked against torques computed by hand (r × F) and against PX4
SIH's own quadrotor force and torque formulas.
"""

import math

import numpy as np
import pytest

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.model import continuous_dynamics, virtual_inputs
from nmpc_offboard.params import VehicleParams, load_params, params_from_mapping

# PX4 SIH quad-X, CA_ROTORn_PX/PY in FRD (10040_sihsim_quadx, SIH_L_ROLL = SIH_L_PITCH = 0.2 m)
# and the KM signs (rotors 0, 1 counter-clockwise, 2, 3 clockwise).
SIH_FRD_M = [[0.2, 0.2], [-0.2, -0.2], [0.2, -0.2], [-0.2, 0.2]]
SIH_SPIN = [1, 1, -1, -1]


def previous_mixer(b: float, d: float) -> np.ndarray:
    """The literal M of (3) that params.py held before the geometry was configurable."""
    return np.array([[b, b, b, b], [0.0, b, 0.0, -b], [-b, 0.0, b, 0.0], [-d, d, -d, d]])


def sih_params(**extra) -> VehicleParams:
    return params_from_mapping({"rotor_positions_frd_m": SIH_FRD_M, "rotor_spin": SIH_SPIN,
                                "thrust_coeff_n_s2": 5e-6, "drag_coeff_nm_s2": 1e-7,
                                "omega_max_rad_s": 1000.0, **extra})


def test_default_geometry_reproduces_the_previous_mixer_to_the_bit():
    p = VehicleParams()
    assert p.rotor_positions_flu_m is None and p.is_paper_layout
    old = previous_mixer(p.thrust_coeff_n_s2, p.drag_coeff_nm_s2)
    assert p.mixer.tobytes() == old.tobytes()  # same bits, including the signs of the zeros
    assert p.omega_r_coefficients == (-1.0, 1.0, -1.0, 1.0)
    # The same from the geometry: the "+" layout at ℓ = 0.23 m given as rotor positions goes
    # through the general derivation (r × F over ℓ, spins for yaw), not the shortcut.
    derived = VehicleParams(rotor_positions_flu_m=p.rotor_xy_flu_m)
    assert derived.rotor_positions_flu_m is not None
    assert derived.mixer.tobytes() == old.tobytes()


def test_default_virtual_inputs_are_bit_identical_to_the_paper_expression():
    p = VehicleParams()
    rng = np.random.default_rng(3)
    for w in rng.uniform(0.0, 400.0, (200, 4)):
        u = virtual_inputs(w, p)
        expected_u14 = previous_mixer(p.thrust_coeff_n_s2, p.drag_coeff_nm_s2) @ np.square(w)
        assert u[:4].tobytes() == expected_u14.tobytes()
        assert u[4] == -w[0] + w[1] - w[2] + w[3]


def test_explicit_plus_positions_equal_the_default_layout():
    ell = 0.23
    p = VehicleParams(rotor_positions_flu_m=((ell, 0.0), (0.0, ell), (-ell, 0.0), (0.0, -ell)))
    assert p.mixer.tobytes() == VehicleParams().mixer.tobytes()
    assert p.is_paper_layout


def test_x_layout_torques_match_r_cross_f_by_hand():
    p = sih_params()
    rng = np.random.default_rng(5)
    w = rng.uniform(100.0, 1000.0, 4)
    thrust = p.thrust_coeff_n_s2 * w**2
    # FLU positions: FRD y negated. Rotor 1 front-right, 2 rear-left, 3 front-left, 4 rear-right.
    x = np.array([0.2, -0.2, 0.2, -0.2])
    y = np.array([-0.2, 0.2, 0.2, -0.2])
    tau_x = float(np.sum(y * thrust))  # (r × F)_x for F = (0, 0, T)
    tau_y = float(np.sum(-x * thrust))
    tau_z = -p.drag_coeff_nm_s2 * float(np.sum(np.array([1, 1, -1, -1]) * w**2))  # CCW: −z
    u = virtual_inputs(w, p)
    ell = p.arm_length_m
    assert ell == pytest.approx(0.2 * math.sqrt(2.0))  # file default: mean rotor distance
    assert u[0] == pytest.approx(float(np.sum(thrust)), rel=1e-14)
    assert ell * u[1] == pytest.approx(tau_x, rel=1e-12, abs=1e-15)
    assert ell * u[2] == pytest.approx(tau_y, rel=1e-12, abs=1e-15)
    assert u[3] == pytest.approx(tau_z, rel=1e-12, abs=1e-18)
    assert u[4] == pytest.approx(-w[0] - w[1] + w[2] + w[3])  # clockwise rotors count +


def test_x_layout_matches_px4_sih_force_and_torque_formulas():
    """SIH (simulator_sih/sih.cpp, quadcopter): T_B = −T_MAX Σu (FRD z), Mt_B = (L_ROLL T_MAX
    (−u0 + u1 + u2 − u3), L_PITCH T_MAX (u0 − u1 + u2 − u3), Q_MAX (u0 + u1 − u2 − u3)) in FRD,
    with u the per-rotor throttle; here u_i = Ω_i²/Ω_max² (thrust linear in u)."""
    p = sih_params()
    t_max, q_max, arm = 5.0, 0.1, 0.2
    rng = np.random.default_rng(8)
    for u_in in rng.uniform(0.0, 1.0, (50, 4)):
        w = 1000.0 * np.sqrt(u_in)
        thrust_frd_z = -t_max * float(np.sum(u_in))
        m_frd = np.array([arm * t_max * (-u_in[0] + u_in[1] + u_in[2] - u_in[3]),
                          arm * t_max * (u_in[0] - u_in[1] + u_in[2] - u_in[3]),
                          q_max * (u_in[0] + u_in[1] - u_in[2] - u_in[3])])
        u = virtual_inputs(w, p)
        ell = p.arm_length_m
        # FRD → FLU: z and y flip, x stays.
        assert u[0] == pytest.approx(-thrust_frd_z, rel=1e-12)
        np.testing.assert_allclose([ell * u[1], ell * u[2], u[3]],
                                   [m_frd[0], -m_frd[1], -m_frd[2]], rtol=1e-12, atol=1e-14)


def test_torques_do_not_depend_on_the_reference_length():
    a = sih_params(arm_length_m=0.1)
    b = sih_params(arm_length_m=0.5)
    x = np.zeros(12)
    w = np.array([900.0, 950.0, 1000.0, 870.0])
    fa = continuous_dynamics(x, virtual_inputs(w, a), a)
    fb = continuous_dynamics(x, virtual_inputs(w, b), b)
    np.testing.assert_allclose(fa, fb, rtol=1e-12, atol=1e-12)


def test_frd_and_flu_positions_describe_the_same_vehicle():
    frd = sih_params()
    flu = params_from_mapping({"rotor_positions_flu_m": [[x, -y] for x, y in SIH_FRD_M],
                               "rotor_spin": SIH_SPIN, "thrust_coeff_n_s2": 5e-6,
                               "drag_coeff_nm_s2": 1e-7, "omega_max_rad_s": 1000.0})
    assert frd.rotor_positions_flu_m == flu.rotor_positions_flu_m
    assert frd.mixer.tobytes() == flu.mixer.tobytes()
    assert not frd.is_paper_layout


def test_layout_round_trips_through_to_dict():
    p = sih_params()
    q = params_from_mapping(p.to_dict())
    assert q == p
    assert "rotor_positions_flu_m" not in VehicleParams().to_dict()  # "+" at ℓ: nothing to add
    assert params_from_mapping(VehicleParams().to_dict()) == VehicleParams()


def test_layout_from_a_toml_file(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text("rotor_positions_frd_m = [[0.2, 0.2], [-0.2, -0.2], [0.2, -0.2], [-0.2, 0.2]]\n"
                 "rotor_spin = [1, 1, -1, -1]\narm_length_m = 0.2\n")
    p = load_params(f)
    assert p.arm_length_m == 0.2
    assert p.rotor_positions_flu_m == ((0.2, -0.2), (-0.2, 0.2), (0.2, 0.2), (-0.2, -0.2))


@pytest.mark.parametrize(
    ("data", "field", "fragment"),
    [
        ({"rotor_spin": [1, 1, 1, -1]}, "rotor_spin", "two of each"),
        ({"rotor_spin": [1, 0, 1, -1]}, r"rotor_spin\[1\]", "counter-clockwise"),
        ({"rotor_spin": [1, -1, 1]}, "rotor_spin", "four values"),
        ({"rotor_positions_flu_m": [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0]]},
         "rotor_positions_flu_m", "four"),
        ({"rotor_positions_flu_m": [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0], [0.0, "x"]]},
         r"rotor_positions_flu_m\[3\]", "finite"),
        ({"rotor_positions_flu_m": [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0], [0.0, 0.0]]},
         "rotor_positions_flu_m", "centre"),
        ({"rotor_positions_flu_m": [[0.1, 0.0], [0.2, 0.0], [-0.1, 0.0], [-0.2, 0.0]]},
         "rotor_positions_flu_m", "singular"),
        ({"rotor_positions_flu_m": [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0], [0.0, -0.2]],
          "rotor_positions_frd_m": SIH_FRD_M}, "rotor_positions_frd_m", "not both"),
        ({"rotor_position_flu_m": SIH_FRD_M}, "rotor_position_flu_m", "unknown key"),
    ],
)
def test_bad_geometry_names_the_field_the_value_and_what_is_allowed(data, field, fragment):
    with pytest.raises(ParamsError, match=fragment) as info:
        params_from_mapping(data, source="v.toml")
    assert info.match(rf"v\.toml: parameter '{field}'")
    assert "is invalid" in str(info.value)
