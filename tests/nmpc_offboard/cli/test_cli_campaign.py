"""``nmpc-offboard campaign``: a bad spec is one line naming the key (exit 2), --json is one
object on stdout, the progress bar goes to stderr."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nmpc_offboard.cli import main
from nmpc_offboard.cli.campaign import ProgressBar
from tests.support.processes import REPO_ROOT

SMOKE = REPO_ROOT / "docs" / "campaigns" / "smoke.toml"
GOOD = 'controllers = [{ name = "pid" }]\nduration_s = 0.5\n'


@pytest.mark.parametrize(("text", "says"), [
    (GOOD + "workers = 4\n", "parameter 'workers' = 4 is invalid: unknown key; known keys: name,"),
    (GOOD + "[uncertainty]\nmass_kg = { beta = [2, 5] }\n",
     "parameter 'uncertainty.mass_kg' = {'beta': [2, 5]} is invalid: unknown distribution 'beta'"),
    (GOOD + "[uncertainty]\ninertia = { uniform = [-0.5, 1.5] }\n",
     "parameter 'uncertainty.inertia' = {'uniform': [-0.5, 1.5]} is invalid: a factor > 0"),
    ('controllers = [{ name = "lqr" }]\n', "parameter 'controllers[0].name' = 'lqr' is invalid: one of nmpc"),
    ('missions = ["loop"]\n' + GOOD, "parameter 'missions[0]' = 'loop' is invalid: a built-in mission"),
    ('missions = ["absent.csv"]\n' + GOOD, "absent.csv: cannot read reference file"),
    (GOOD + "[sitl]\ntimeout_s = 10\n", "parameter 'sitl' = {'timeout_s': 10} is invalid: only with kind"),
])
def test_a_bad_spec_is_one_line_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture, text: str,
                                               says: str):
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    assert main(["campaign", str(spec), "--out", str(tmp_path / "out"), "--workers", "0"]) == 2
    err = capsys.readouterr()
    assert err.out == "" and err.err.count("\n") == 1
    assert err.err.startswith("nmpc-offboard: error: ") and says in err.err
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_negative_workers_and_both_cluster_options_are_usage_errors(tmp_path: Path, capsys):
    assert main(["campaign", str(SMOKE), "--out", str(tmp_path), "--workers", "-1"]) == 2
    assert "--workers -1" in capsys.readouterr().err
    assert main(["campaign", str(SMOKE), "--out", str(tmp_path), "--workers", "2", "--scheduler",
                 "tcp://127.0.0.1:1"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_json_is_one_object_and_no_progress(tmp_path: Path, capsys: pytest.CaptureFixture):
    spec = tmp_path / "tiny.toml"
    spec.write_text(GOOD + "seeds = 2\n")
    assert main(["campaign", str(spec), "--out", str(tmp_path / "out"), "--workers", "0", "--json"]) == 0
    out = capsys.readouterr()
    summary = json.loads(out.out)
    assert out.out.count("\n") == 1 and out.err == ""
    assert summary["done"] == 2 and summary["cells"][0]["cell"] == "paper/deterministic/pid/none"


def test_the_human_summary_and_the_progress_bar(tmp_path: Path, capsys: pytest.CaptureFixture):
    spec = tmp_path / "tiny.toml"
    spec.write_text(GOOD)
    assert main(["campaign", str(spec), "--out", str(tmp_path / "out"), "--workers", "0"]) == 0
    out = capsys.readouterr()
    assert "campaign tiny (simulate): 1/1 runs" in out.out and "paper/deterministic/pid/none" in out.out
    assert "campaign: 1 runs to fly (serial, in-process)" in out.err and "1/1 runs" in out.err


def test_the_bar_shows_rate_errors_and_eta():
    line = ProgressBar.line(30, 120, 2, 15.0)
    assert line.startswith("[#######" + "." * 21 + "] 30/120 runs, 2 errors, 2.00 runs/s, ETA 45 s")
    assert ProgressBar.line(120, 120, 0, 3700.0).endswith("done in 1 h 01 min")
