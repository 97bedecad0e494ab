"""Campaign specs: the shipped examples read, and every mistake is refused naming its key."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from nmpc_offboard.campaign.spec import load_spec, spec_from_mapping
from nmpc_offboard.errors import ConfigFileError, ParamsError
from tests.support.processes import REPO_ROOT

DOCS = REPO_ROOT / "docs" / "campaigns"
PID_ONLY = {"controllers": [{"name": "pid"}]}


def test_the_smoke_campaign_has_twelve_short_runs():
    spec = load_spec(DOCS / "smoke.toml")
    assert spec.runs == 12 and spec.kind == "simulate" and spec.duration_s == 3.0
    assert [c.label for c in spec.controllers] == ["nmpc-rti", "lmpc", "pid"]


def test_the_paper_robustness_sample_reads():
    spec = load_spec(DOCS / "paper-robustness.toml")
    assert spec.missions[0].name == "paper" and spec.duration_s is None
    assert {c.name for c in spec.controllers} == {"nmpc", "lmpc", "pid"}
    assert spec.runs >= 500


def test_defaults_fill_what_a_minimal_spec_leaves_out():
    spec = spec_from_mapping({"controllers": [{"name": "nmpc"}]})
    assert spec.missions[0].name == "paper" and spec.scenarios == ("deterministic",)
    assert spec.seeds == 1 and spec.faults[0].name == "none" and not spec.faults[0].events
    assert spec.controllers[0].backend == "ipopt"  # simulate's reference solver
    assert spec.success.rmse_pos_max_m == 0.5 and spec.success.max_tilt_rad == pytest.approx(math.pi / 2)


def test_a_csv_mission_travels_with_the_spec(tmp_path: Path):
    (tmp_path / "path.csv").write_text("t,x,y,z,psi\n0,0,0,1,0\n2,1,0,1,0\n")
    spec = spec_from_mapping({**PID_ONLY, "missions": ["path.csv"]}, base_dir=tmp_path)
    ref = spec.missions[0].reference()
    assert spec.missions[0].name == "path.csv" and ref.duration_s == 2.0
    assert ref.sample([1.0])[0].tolist() == [0.5, 0.0, 1.0, 0.0]
    assert "sha256" in spec.missions[0].key()


@pytest.mark.parametrize(("data", "key", "says"), [
    ({**PID_ONLY, "seedz": 3}, "seedz", "unknown key"),
    ({**PID_ONLY, "uncertainty": {"mass": {"relative": 0.2}}}, "uncertainty.mass", "unknown key"),
    ({**PID_ONLY, "uncertainty": {"mass_kg": {"gauss": [0.6, 0.1]}}}, "uncertainty.mass_kg",
     "unknown distribution"),
    ({**PID_ONLY, "uncertainty": {"mass_kg": {"uniform": [0.8, 0.5]}}}, "uncertainty.mass_kg", "low <= high"),
    ({**PID_ONLY, "uncertainty": {"mass_kg": {"normal": [0.6, 0.3]}}}, "uncertainty.mass_kg", "reaches"),
    ({**PID_ONLY, "uncertainty": {"mass_kg": {"relative": 1.5}}}, "uncertainty.mass_kg", "[0, 1)"),
    ({**PID_ONLY, "uncertainty": {"inertia": 1.1, "ixx_kg_m2": 8e-3}}, "uncertainty.ixx_kg_m2", "inertia"),
    ({"controllers": [{"name": "mpc"}]}, "controllers[0].name", "one of nmpc, lmpc, pid"),
    ({"controllers": [{"name": "nmpc", "backend": "osqp"}]}, "controllers[0].backend", "one of ipopt"),
    ({"controllers": [{"name": "pid", "backend": "rti"}]}, "controllers[0].backend", "nmpc only"),
    ({"controllers": [{"name": "pid"}, {"name": "pid"}]}, "controllers.label", "unique"),
    ({"controllers": []}, "controllers", "at least one"),
    ({**PID_ONLY, "missions": ["loop"]}, "missions[0]", "built-in mission"),
    ({**PID_ONLY, "scenarios": ["windy"]}, "scenarios[0]", "deterministic"),
    ({**PID_ONLY, "kind": "hil"}, "kind", "simulate, sitl"),
    ({**PID_ONLY, "seeds": 0}, "seeds", "an integer 1..100000"),
    ({**PID_ONLY, "faults": [{"name": "f", "events": [{"t_s": 1.0, "rotor": 5, "fraction": 0.5}]}]},
     "faults[0].events[0].rotor", "rotor 1..4"),
    ({**PID_ONLY, "faults": [{"name": "f", "events": [{"t_s": 1.0, "rotor": 1,
                                                       "fraction": {"uniform": [0.5, 1.2]}}]}]},
     "faults[0].events[0].fraction", "[0, 1]"),
    ({**PID_ONLY, "faults": [{"name": "f", "events": [{"t_s": 1.0, "rotor": 1}]}]},
     "faults[0].events[0].fraction", "required"),
    ({**PID_ONLY, "sitl": {"link": {"loss": 0.1}}}, "sitl", "only with kind"),
    ({"kind": "sitl", **PID_ONLY}, "controllers.name", "nmpc only"),
    ({"kind": "sitl", "controllers": [{"name": "nmpc"}], "sitl": {"link": {"loss": 2}}}, "sitl.link.loss",
     "probability"),
    ({"kind": "sitl", "controllers": [{"name": "nmpc"}], "scenarios": ["disturbance"]}, "scenarios[0]",
     "with kind 'sitl'"),
])
def test_a_bad_spec_names_its_key(data: dict, key: str, says: str):
    with pytest.raises(ParamsError) as err:
        spec_from_mapping(data)
    assert err.value.field == key
    assert says in str(err.value) and "\n" not in str(err.value)


def test_errors_name_the_file(tmp_path: Path):
    path = tmp_path / "c.toml"
    path.write_text('controllers = [{ name = "pid" }]\n[uncertainty]\nmass_kg = { uniform = [0, 1] }\n')
    with pytest.raises(ParamsError, match=r"c\.toml: parameter 'uncertainty\.mass_kg'.*a number > 0"):
        load_spec(path)
    path.write_text("controllers = [\n")
    with pytest.raises(ConfigFileError, match="not valid TOML"):
        load_spec(path)
