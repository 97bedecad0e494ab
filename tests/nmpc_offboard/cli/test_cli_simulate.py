"""``nmpc-offboard simulate``: JSON output, plots, references from CSV, and clear errors."""

import importlib.util
import json
import subprocess
import sys

import pytest

from nmpc_offboard.cli import main
from tests.support.processes import REPO_ROOT, child_env


def run_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "nmpc_offboard", "simulate", *args],
                          capture_output=True, text=True, env=child_env(), cwd=REPO_ROOT,
                          timeout=timeout)


def test_json_prints_exactly_one_object_on_stdout():
    proc = run_cli("--json", "--duration", "1.5", "--scenario", "noisy", "--seed", "4",
                   "--fault", "1:3:0.75")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)  # the whole of stdout is one JSON document
    assert proc.stdout.count("\n") == 1
    assert summary["scenario"] == "noisy" and summary["controller"] == "nmpc"
    assert summary["steps"] == 15 and summary["seed"] == 4
    assert summary["fallbacks"] == 0 and summary["rotor_bound_violations"] == 0
    assert set(summary["rmse"]) == {"x", "y", "z", "psi"}
    assert set(summary["solve_ms"]) == {"median", "p90", "p99", "max"}
    assert summary["faults"] == [[1.0, 3, 0.75]]


def test_csv_reference_and_plots(tmp_path, capsys):
    csv = tmp_path / "ref.csv"
    csv.write_text("t,x,y,z,psi\n0,0,0,1,0\n1,0.3,0,1,0.2\n")
    out = tmp_path / "plots"
    rc = main(["simulate", "--reference", str(csv), "--duration", "1.2", "--plot", str(out),
               "--max-tilt", "0.5", "--discretisation", "euler", "--horizon", "5", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["reference"] == "ref.csv" and summary["steps"] == 12
    assert sorted(p.name for p in out.iterdir()) == [
        "figure2_tracking.png", "figure3_rotors.png", "figure4_trajectory.png"]


def test_human_summary_without_json(capsys):
    assert main(["simulate", "--trajectory", "hover", "--duration", "0.5"]) == 0
    out = capsys.readouterr()
    assert "RMSE" in out.out and "fallbacks 0" in out.out
    assert out.err == ""  # short runs show no progress


@pytest.mark.parametrize("args, fragment", [
    (["--fault", "2:7:0.5"], "--fault"),
    (["--fault", "abc"], "T:ROTOR:FRACTION"),
    (["--duration", "-1"], "--duration"),
    (["--scenario", "windy"], "invalid choice"),
    (["--trajectory", "spiral"], "invalid choice"),
    (["--max-tilt", "3"], "--max-tilt"),
    (["--z-floor", "0.5", "--controller", "pid"], "nmpc only"),
    (["--reference", "/nonexistent/ref.csv"], "cannot read"),
])
def test_bad_arguments_give_one_line_and_exit_code_2(args, fragment, capsys):
    assert main(["simulate", *args]) == 2
    err = capsys.readouterr().err
    assert fragment in err and err.count("\n") == 1


def test_malformed_csv_names_the_line(tmp_path, capsys):
    csv = tmp_path / "bad.csv"
    csv.write_text("t,x,y,z,psi\n0,0,0,1,0\n1,0,0,oops,0\n")
    assert main(["simulate", "--reference", str(csv)]) == 2
    err = capsys.readouterr().err
    assert "bad.csv:3:" in err and err.count("\n") == 1


def test_baseline_controllers_run_or_fail_cleanly(capsys):
    rc = main(["simulate", "--controller", "pid", "--trajectory", "hover", "--duration", "0.5",
               "--json"])
    out = capsys.readouterr()
    if importlib.util.find_spec("nmpc_offboard.control.baselines") is None:
        assert rc == 2 and "baselines" in out.err and out.err.count("\n") == 1
    else:
        assert rc == 0 and json.loads(out.out)["controller"] == "pid"


def test_long_runs_show_progress_on_stderr_but_not_with_json(capsys):
    assert main(["simulate", "--trajectory", "hover", "--duration", "10"]) == 0
    out = capsys.readouterr()
    assert "simulate: 100% (100/100 steps)" in out.err and "simulate:" not in out.out
    assert main(["simulate", "--trajectory", "hover", "--duration", "10", "--json"]) == 0
    out = capsys.readouterr()
    assert out.err == "" and json.loads(out.out)["steps"] == 100


def test_tightened_floor_from_the_command_line(capsys):
    args = ["simulate", "--scenario", "noisy", "--trajectory", "hover", "--duration", "1",
            "--z-floor", "0.99", "--json"]
    assert main(args) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main([*args, "--tighten"]) == 0
    tight = json.loads(capsys.readouterr().out)
    assert tight["min_z_m"] > plain["min_z_m"]  # hovering at 1 m: pushed up off the floor
    assert tight["state_bound_violations"] == 0 and tight["fallbacks"] == 0
    assert main(["simulate", "--tighten"]) == 2
    assert "--z-floor" in capsys.readouterr().err
