"""Whole campaigns: the same table serially and on a 2-worker cluster, failures as rows, Ctrl-C
and SIGKILL keep what finished, and --resume flies only what is missing."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nmpc_offboard.campaign import runner
from nmpc_offboard.campaign.driver import OutputExistsError, run_campaign
from nmpc_offboard.campaign.spec import load_spec
from nmpc_offboard.campaign.store import PARTS_DIR, RunStore, read_table
from tests.support.processes import REPO_ROOT, child_env

SMOKE = REPO_ROOT / "docs" / "campaigns" / "smoke.toml"
PROCESS_TIMEOUT_S = 120.0


def _facts(out: Path):
    """The table without the columns that measure wall time."""
    return read_table(out).drop_columns(list(runner.TIMING_COLUMNS))


@pytest.fixture(scope="module")
def serial_smoke(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("serial")
    result = run_campaign(load_spec(SMOKE), out, workers=0)
    assert result.flown == 12 and not result.interrupted
    return out


def test_the_smoke_campaign_writes_table_summary_and_figures(serial_smoke: Path):
    table = read_table(serial_smoke)
    assert table.num_rows == 12 and table.column("index").to_pylist() == list(range(12))
    assert set(table.column("status").to_pylist()) == {"ok"}
    summary = json.loads((serial_smoke / "summary.json").read_text())
    assert summary["complete"] and summary["done"] == 12 and summary["errors"] == 0
    assert len(summary["cells"]) == 6 and set(summary["controllers"]) == {"nmpc-rti", "lmpc", "pid"}
    cell = summary["cells"][0]
    assert cell["runs"] == 2 and cell["success_rate"] == 1.0
    assert set(cell["rmse_pos_m"]) == {"p50", "p90", "p99", "max"} and cell["solve_ms"]["p99"] > 0
    assert cell["solve_ms"]["over"] == "steps"
    assert {"rotor_bound_violations", "state_bound_violations", "fallbacks"} <= set(cell)
    assert sorted(summary["plots"]) == ["rmse_cdf.png", "success_spread.png"]
    assert all((serial_smoke / name).stat().st_size > 10_000 for name in summary["plots"])


def test_two_workers_give_the_serial_table_row_for_row(serial_smoke: Path, tmp_path: Path):
    result = run_campaign(load_spec(SMOKE), tmp_path, workers=2)
    assert result.executor.startswith("Dask LocalCluster, 2 worker") and result.flown == 12
    assert _facts(tmp_path).equals(_facts(serial_smoke))


def test_a_run_that_raises_is_a_failed_row_and_the_campaign_goes_on(monkeypatch: pytest.MonkeyPatch,
                                                                     tmp_path: Path):
    flown = runner.simulate_run

    def sometimes_broken(run):
        if run.replicate == 1 and run.controller.name == "lmpc":
            raise RuntimeError(f"no luck with seed {run.seed}")
        return flown(run)

    monkeypatch.setattr(runner, "simulate_run", sometimes_broken)
    result = run_campaign(load_spec(SMOKE), tmp_path, workers=0)
    rows = read_table(tmp_path).to_pylist()
    failed = [r for r in rows if r["status"] == "error"]
    assert len(rows) == 12 and len(failed) == 2
    assert all(r["error"].startswith(f"RuntimeError: no luck with seed {r['seed']}") for r in failed)
    assert result.summary["errors"] == 2 and result.summary["controllers"]["lmpc"]["errors"] == 2
    assert result.summary["controllers"]["lmpc"]["success_rate"] == 0.5


def test_an_output_with_rows_is_only_continued_on_resume(serial_smoke: Path):
    with pytest.raises(OutputExistsError, match="--resume"):
        run_campaign(load_spec(SMOKE), serial_smoke, workers=0)
    again = run_campaign(load_spec(SMOKE), serial_smoke, workers=0, resume=True)
    assert again.flown == 0 and again.skipped == 12 and again.summary["complete"]


def _longer_smoke(tmp_path: Path, seeds: int) -> Path:
    spec = tmp_path / "smoke-longer.toml"
    spec.write_text(SMOKE.read_text().replace("seeds = 2 ", f"seeds = {seeds} "))
    return spec


def _start(spec: Path, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "nmpc_offboard", "campaign", str(spec), "--out", str(out),
                             *extra], cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for_rows(proc: subprocess.Popen, out: Path) -> None:
    """Until a part file holds finished rows (bounded); the campaign must still be running."""
    deadline = time.monotonic() + PROCESS_TIMEOUT_S
    while not list((out / PARTS_DIR).glob("*.parquet")):
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "no rows written in time"
        time.sleep(0.02)


def _end_group(proc: subprocess.Popen) -> None:
    """The campaign and anything it started (its own process group) are gone."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=PROCESS_TIMEOUT_S)


def test_resume_after_sigkill_flies_only_the_missing_runs(tmp_path: Path):
    spec, out = _longer_smoke(tmp_path, seeds=4), tmp_path / "out"
    proc = _start(spec, out, "--workers", "2")
    try:
        _wait_for_rows(proc, out)
        proc.send_signal(signal.SIGKILL)  # no handler, no flush: what is on disk is all there is
        proc.wait(timeout=PROCESS_TIMEOUT_S)
    finally:
        _end_group(proc)
    kept = {r["run_id"] for r in RunStore(out).read_rows()}
    assert 0 < len(kept) < 24
    resumed = _start(spec, out, "--workers", "0", "--resume", "--json")
    try:
        stdout, stderr = resumed.communicate(timeout=PROCESS_TIMEOUT_S)
    finally:
        _end_group(resumed)
    assert resumed.returncode == 0, stderr[-2000:]
    summary = json.loads(stdout)
    assert summary["flown_now"] == 24 - len(kept) and summary["skipped"] == len(kept)
    assert summary["complete"] and summary["done"] == 24
    table = read_table(out)
    assert table.column("index").to_pylist() == list(range(24))
    assert len(set(table.column("run_id").to_pylist())) == 24


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_keeps_every_finished_row(tmp_path: Path, stop: signal.Signals):
    spec, out = _longer_smoke(tmp_path, seeds=4), tmp_path / "out"
    proc = _start(spec, out, "--workers", "0")
    try:
        _wait_for_rows(proc, out)
        proc.send_signal(stop)
        _, stderr = proc.communicate(timeout=PROCESS_TIMEOUT_S)
    finally:
        _end_group(proc)
    assert proc.returncode == 130, stderr[-2000:]
    assert "campaign interrupted" in stderr and "--resume flies the rest" in stderr
    assert "Traceback" not in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and not summary["complete"] and 0 < summary["done"] < 24
    assert summary["errors"] == 0  # the run in flight finished, it did not become an error row
    assert read_table(out).num_rows == summary["done"] and not (out / PARTS_DIR).exists()


def test_two_campaigns_never_write_one_directory_at_once(tmp_path: Path):
    import fcntl

    from nmpc_offboard.campaign.driver import LOCK_NAME

    with open(tmp_path / LOCK_NAME, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running campaign holds it
        with pytest.raises(OutputExistsError, match="another campaign is writing there"):
            run_campaign(load_spec(SMOKE), tmp_path, workers=0)


def _dask(*args: str, stem: Path) -> subprocess.Popen:
    """``dask ARGS`` (the command documented for clusters) as a child in its own process group."""
    with open(f"{stem}.log", "w") as log:
        return subprocess.Popen([sys.executable, "-c", "from dask.__main__ import main; main()", *args],
                                cwd=REPO_ROOT, env=child_env(), stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)


def test_a_running_cluster_flies_the_same_table(serial_smoke: Path, tmp_path: Path):
    info = tmp_path / "scheduler.json"
    scheduler = _dask("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                      "--scheduler-file", str(info), stem=tmp_path / "scheduler")
    worker = None
    try:
        deadline = time.monotonic() + PROCESS_TIMEOUT_S
        while not info.exists() or not info.read_text().strip():
            assert scheduler.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        address = json.loads(info.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = _dask("worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                       stem=tmp_path / "worker")
        result = run_campaign(load_spec(SMOKE), tmp_path / "out", scheduler=address)
        assert result.executor == f"Dask scheduler {address}" and result.flown == 12
        assert _facts(tmp_path / "out").equals(_facts(serial_smoke))
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                _end_group(proc)


def test_an_unreachable_scheduler_is_one_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    from nmpc_offboard.campaign import execute
    from tests.support.processes import free_udp_port

    monkeypatch.setattr(execute, "CONNECT_TIMEOUT_S", 2.0)
    address = f"tcp://127.0.0.1:{free_udp_port()}"  # nothing listens there over TCP either
    t0 = time.monotonic()
    with pytest.raises(execute.ClusterError, match=f"cannot reach the Dask scheduler at {address}"):
        run_campaign(load_spec(SMOKE), tmp_path, scheduler=address)
    assert time.monotonic() - t0 < 10.0
