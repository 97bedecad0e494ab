"""VehicleParams: defaults, derived values, validation and TOML loading."""

import math

import numpy as np
import pytest

from nmpc_offboard.errors import ConfigFileError, ParamsError
from nmpc_offboard.params import VehicleParams, load_params, params_from_mapping


def test_hover_speed_is_sqrt_mg_over_4b():
    p = VehicleParams()
    assert p.hover_omega_rad_s == pytest.approx(math.sqrt(0.65 * 9.81 / (4 * 3.13e-5)))
    assert p.hover_omega_rad_s == pytest.approx(225.68, abs=0.01)


def test_mixer_rows_follow_equation_3():
    p = VehicleParams()
    w2 = np.array([1.0, 2.0, 3.0, 4.0])
    b, d = p.thrust_coeff_n_s2, p.drag_coeff_nm_s2
    u = p.mixer @ w2
    assert u == pytest.approx([b * 10, b * (2 - 4), b * (-1 + 3), d * (-1 + 2 - 3 + 4)])


def test_fault_scales_only_that_rotor():
    p = VehicleParams().with_fault(3, 0.75)
    assert p.omega_max_rad_s == (400.0, 400.0, 300.0, 400.0)


@pytest.mark.parametrize(
    ("field", "value"),
    [("mass_kg", 0.0), ("mass_kg", -1.0), ("ixx_kg_m2", float("nan")), ("izz_kg_m2", 0.0),
     ("omega_max_rad_s", (1.0, 2.0, 3.0))],
)
def test_invalid_values_are_rejected_naming_the_field(field, value):
    with pytest.raises(ParamsError, match=field):
        VehicleParams(**{field: value})


def test_omega_min_above_max_is_rejected():
    with pytest.raises(ParamsError, match=r"omega_min_rad_s\[1\]"):
        VehicleParams(omega_min_rad_s=(0, 500, 0, 0))


def test_unknown_key_is_rejected():
    with pytest.raises(ParamsError, match="masss"):
        params_from_mapping({"masss": 1.0})


def test_toml_file_round_trip(tmp_path):
    f = tmp_path / "v.toml"
    f.write_text("mass_kg = 0.8\nomega_max_rad_s = 350.0\n")
    p = load_params(f)
    assert p.mass_kg == 0.8
    assert p.omega_max_rad_s == (350.0,) * 4


def test_bad_toml_file_names_the_file_and_field(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("mass_kg = -2\n")
    with pytest.raises(ParamsError, match=r"bad\.toml.*mass_kg"):
        load_params(f)
    g = tmp_path / "broken.toml"
    g.write_text("mass_kg = = 2\n")
    with pytest.raises(ConfigFileError, match=r"broken\.toml"):
        load_params(g)
    with pytest.raises(ConfigFileError, match="missing.toml"):
        load_params(tmp_path / "missing.toml")
