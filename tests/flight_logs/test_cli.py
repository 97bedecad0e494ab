"""The ``flight-log`` CLI: info/plot/export/recover/replay, and one-line errors on bad input."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from flight_logs import FlightLogWriter, topics
from flight_logs.cli import main
from flight_logs.reader import open_log
from tests.support.flight_log_data import STEPS, write_flight
from tests.support.processes import REPO_ROOT, child_env

CapSys = pytest.CaptureFixture[str]
Flight = tuple[Path, Path]


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    ctl, stub, _ = write_flight(tmp_path_factory.mktemp("cli"))
    return ctl, stub


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flight_logs", *args], capture_output=True, text=True,
                          env=child_env(), timeout=60)


def _bad_files(tmp: Path, good: Path) -> dict[str, tuple[Path, bool]]:
    """name → (file, whether the error should suggest ``recover``)."""
    data = good.read_bytes()
    with open(good, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    corrupt = bytearray(data)
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2
    corrupt[mid:mid + 32] = bytes(32)
    files = {"empty": (b"", False), "not_mcap": (b"PK\x03\x04 this is a zip, not a flight log", False),
             "truncated": (data[: len(data) // 2], True), "corrupt": (bytes(corrupt), True),
             "magic_only": (data[:8], True)}
    out = {}
    for name, (content, recoverable) in files.items():
        path = tmp / f"{name}.mcap"
        path.write_bytes(content)
        out[name] = (path, recoverable)
    return out


@pytest.mark.parametrize("case", ["empty", "not_mcap", "truncated", "corrupt", "magic_only"])
@pytest.mark.parametrize("command", ["info", "plot", "export"])
def test_bad_input_gives_one_line_and_exit_2(tmp_path: Path, flight: Flight, case: str,
                                             command: str, capsys: CapSys) -> None:
    path, recoverable = _bad_files(tmp_path, flight[0])[case]
    extra = {"info": [], "plot": ["-o", str(tmp_path / "plots")],
             "export": ["--topic", topics.ESTIMATOR_STATE]}[command]
    code = main([command, str(path), *extra])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("flight-log: error: ") and "Traceback" not in err
    assert str(path) in err
    assert ("try: flight-log recover" in err) == recoverable, err


def test_bad_input_from_a_real_process_has_no_traceback(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    result = run_cli("info", str(path))
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr == f"flight-log: error: {path}: empty file, not an MCAP flight log\n"


@pytest.mark.parametrize("argv", [["info"], ["frobnicate"], ["info", "/no/such/file.mcap"],
                                  ["export", "x.mcap"], ["plot", "a", "b", "c"], ["recover"]])
def test_wrong_arguments_give_one_line_and_exit_2(argv: list[str], capsys: CapSys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("flight-log: error: ")


def test_info_json_is_one_object_with_duration_channels_and_metadata(flight: Flight) -> None:
    result = run_cli("info", str(flight[0]), "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)  # exactly one JSON document
    assert info["duration_s"] == pytest.approx((STEPS - 1) * 0.02)
    assert info["channels"][topics.ESTIMATOR_STATE] == STEPS
    assert info["channels"]["/mavlink/tx/HIL_ACTUATOR_CONTROLS"] == STEPS
    assert info["channels"][topics.LOG] == 3
    assert info["metadata"]["run"]["role"] == "controller"
    assert info["rates_hz"][topics.ESTIMATOR_STATE] == pytest.approx(50.0)


def test_info_text_lists_channels_with_rates(flight: Flight, capsys: CapSys) -> None:
    assert main(["info", str(flight[1])]) == 0
    out = capsys.readouterr().out
    assert "/sim/ground_truth" in out and "50.00 Hz" in out and "role = stub" in out


def test_export_csv_flattens_json(flight: Flight, tmp_path: Path) -> None:
    out = tmp_path / "state.csv"
    assert main(["export", str(flight[0]), "--topic", topics.ESTIMATOR_STATE, "--csv", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == STEPS
    assert list(rows[0])[:5] == ["log_time_ns", "publish_time_ns", "sequence", "x.0", "x.1"]
    assert "P_diag.11" in rows[0] and "stamp.sec" in rows[0]
    assert rows[1]["log_time_ns"] == "20000000" and rows[1]["stamp.nsec"] == "20000000"
    assert rows[3]["P_diag.0"] == ""  # NaN was logged as null
    with open_log(flight[0]) as log:
        payload = [m.payload for m in log.messages(topics.ESTIMATOR_STATE)][7]
    assert float(rows[7]["x.8"]) == payload["x"][8]


def test_export_raw_frames_as_hex_to_stdout(flight: Flight, capsys: CapSys) -> None:
    assert main(["export", str(flight[0]), "--topic", "/mavlink/rx"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert len(rows) == STEPS
    frame = bytes.fromhex(rows[0]["data_hex"])
    assert frame[0] == 0xFD  # MAVLink 2 start byte


def test_export_unknown_topic_lists_the_topics(flight: Flight, capsys: CapSys) -> None:
    assert main(["export", str(flight[0]), "--topic", "/nope"]) == 2
    err = capsys.readouterr().err
    assert "'/nope'" in err and topics.ESTIMATOR_STATE in err and err.count("\n") == 1


def test_plot_writes_the_figures_with_both_logs(flight: Flight, tmp_path: Path,
                                                capsys: CapSys) -> None:
    out = tmp_path / "plots"
    assert main(["plot", str(flight[1]), str(flight[0]), "-o", str(out)]) == 0  # order does not matter
    names = sorted(p.name for p in out.iterdir())
    assert names == ["rotors.png", "solver.png", "states.png", "trajectory3d.png"]
    assert all((out / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)
    assert capsys.readouterr().out.count(".png") == 4


def test_plot_without_plottable_topics_is_an_error(tmp_path: Path, capsys: CapSys) -> None:
    with FlightLogWriter.create(tmp_path) as log:
        log.write_log("info", "nothing else", "t", 0)
    assert main(["plot", str(log.path), "-o", str(tmp_path / "p")]) == 2
    assert "nothing to plot" in capsys.readouterr().err


def test_recover_cli_rewrites_a_truncated_log(flight: Flight, tmp_path: Path) -> None:
    data = flight[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    out = tmp_path / "fixed.mcap"
    result = run_cli("recover", str(cut), "-o", str(out), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["output"] == str(out) and report["metadata"] == 1 and report["attachments"] == 1
    info = json.loads(run_cli("info", str(out), "--json").stdout)
    assert sum(info["channels"].values()) == report["messages"] > 0
    assert info["metadata"]["run"]["role"] == "controller"


def test_replay_without_the_controller_module_is_a_clear_error(
        capsys: CapSys, monkeypatch: pytest.MonkeyPatch) -> None:
    # flight_logs can be installed without the controller: hide the module to see that case.
    monkeypatch.setitem(sys.modules, "nmpc_offboard.cli.replay", None)
    assert main(["replay", "some.mcap", "--json"]) == 2
    err = capsys.readouterr().err
    assert err == "flight-log: error: replay needs nmpc_offboard.cli.replay, which is not available in " \
                  "this installation yet\n"


def test_replay_forwards_its_arguments_to_the_controller_module(monkeypatch: pytest.MonkeyPatch) -> None:
    import types

    seen = []
    fake = types.ModuleType("nmpc_offboard.cli.replay")
    fake.main = lambda argv: seen.append(argv) or 0
    monkeypatch.setitem(sys.modules, "nmpc_offboard.cli.replay", fake)
    assert main(["replay", "f.mcap", "--json"]) == 0
    assert seen == [["f.mcap", "--json"]]


def test_console_script_entry_point_is_declared() -> None:
    text = (REPO_ROOT / "pyproject.toml").read_text()
    assert 'flight-log = "flight_logs.cli:main"' in text

