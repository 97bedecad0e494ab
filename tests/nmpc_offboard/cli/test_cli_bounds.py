"""``nmpc-offboard bounds``: table, one JSON object, faults, and one-line errors with exit 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from nmpc_offboard.cli import main
from nmpc_offboard.params import VehicleParams
from tests.support.processes import REPO_ROOT, child_env

P = VehicleParams()
KEYS = {"U1", "U2", "U3", "U4", "Omega_r", "rotor_max", "horizon", "contract_ms", "steps"}


def _json(capsys, *argv: str) -> dict:
    assert main(["bounds", "--json", *argv]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # exactly one JSON object, one line
    return json.loads(out)


def test_json_has_the_documented_keys_and_values(capsys):
    rep = _json(capsys)
    assert KEYS <= rep.keys()
    assert rep["horizon"] == 10 and len(rep["steps"]) == 10
    assert rep["U1"][0] == 0.0 and rep["U1"][1] == pytest.approx(P.max_thrust_n, rel=1e-9)
    assert rep["U2"] == pytest.approx([-P.thrust_coeff_n_s2 * 400**2, P.thrust_coeff_n_s2 * 400**2])
    assert rep["Omega_r"] == pytest.approx([-800.0, 800.0])
    assert rep["rotor_max"] == [400.0] * 4
    assert rep["contract_ms"] >= 0.0
    assert rep["steps"][0]["U1"] == rep["U1"]
    assert rep["hover"] == {"feasible": True, "given_up": [],
                            "achievable": pytest.approx([P.hover_thrust_n, 0, 0, 0], abs=1e-9)}


def test_fault_and_omega_max_change_the_bounds(capsys):
    rep = _json(capsys, "--omega-max", "300", "--fault", "2:0.5", "--fault", "4:0", "--horizon", "3")
    assert rep["rotor_max"] == [300.0, 150.0, 300.0, 0.0]
    b = P.thrust_coeff_n_s2
    assert rep["U1"][1] == pytest.approx(b * (2 * 300**2 + 150**2), rel=1e-9)
    assert rep["U2"] == pytest.approx([0.0, b * 150**2], abs=1e-12)
    assert rep["horizon"] == 3 and len(rep["steps"]) == 3
    # b(2·300² + 150²) = 6.34 N < mg = 6.38 N: even thrust is lost; pitch stays balanced.
    assert rep["hover"]["feasible"] is False
    assert rep["hover"]["given_up"] == ["thrust", "roll", "yaw"]
    assert _json(capsys, "--fault", "4:0")["hover"]["given_up"] == ["yaw"]


def test_table_is_readable(capsys):
    assert main(["bounds", "--fault", "1:0"]) == 0
    out = capsys.readouterr().out
    for name in ("U1", "U2", "U3", "U4", "Omega_r", "rotor max", "horizon 10"):
        assert name in out
    assert "give up yaw" in out


def test_params_file(tmp_path, capsys):
    f = tmp_path / "v.toml"
    f.write_text("omega_max_rad_s = 350.0\n")
    assert _json(capsys, "--params", str(f))["rotor_max"] == [350.0] * 4
    assert _json(capsys, "--params", str(REPO_ROOT / "docs" / "os4.toml"))["U1"] == \
        _json(capsys)["U1"]


@pytest.mark.parametrize("argv", [
    ["--fault", "5:0.5"], ["--fault", "0:0.5"], ["--fault", "1:1.5"], ["--fault", "1:-0.1"],
    ["--fault", "x"], ["--horizon", "0"], ["--horizon", "-3"], ["--horizon", "two"],
    ["--omega-max", "0"], ["--omega-max", "-5"], ["--omega-max", "nan"], ["--omega-max", "inf"],
    ["--params", "/nonexistent/vehicle.toml"], ["--bogus"],
])
def test_bad_values_give_one_line_and_exit_2(argv, capsys):
    assert main(["bounds", *argv]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    assert cap.err.count("\n") == 1 and cap.err.startswith("nmpc-offboard: error:")


def test_bad_params_file_names_the_field(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text("mass_kg = -1.0\n")
    assert main(["bounds", "--params", str(f)]) == 2
    err = capsys.readouterr().err
    assert "mass_kg" in err and str(f) in err


def test_subprocess_json():
    proc = subprocess.run([sys.executable, "-m", "nmpc_offboard", "bounds", "--json"],
                          capture_output=True, text=True, env=child_env(), cwd=REPO_ROOT,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert KEYS <= rep.keys() and rep["horizon"] == 10


def test_unit_table_follows_the_model_names():
    from nmpc_offboard.cli.bounds import _UNITS
    from nmpc_offboard.model import VIRTUAL_INPUT_NAMES

    assert tuple(_UNITS) == VIRTUAL_INPUT_NAMES
