"""How a campaign scales on Dask: runs per second serially, on 1 and 2 local workers, the
scheduler's overhead per run, and worker memory over a campaign of >= 1 000 short runs.

Run from the repository root: ``PYTHONPATH=. python bench/campaign_scaling.py [--runs N]
[--memory-runs N] [--json FILE]``. Prints one line per measurement and, with ``--json``, writes
them all. Cluster start-up is timed apart from the runs, and every worker flies one run before
the clock starts (imports, controller builds), so the rates are of a campaign in its stride.

The scaling workload is the smoke campaign's runs (NMPC-RTI, LMPC and PID on 3 s of the paper
mission, drawn mass and inertia, a rotor fault): 0.05-0.4 s each, the size a campaign of short
runs has. The overhead per run is (time on a 1-worker cluster - time in-process) / runs for the
same runs: what submitting, scheduling, pickling and returning a row costs. The memory campaign
flies the shortest runs there are (PID, 0.5 s of hover) so that per-run leaks, not flight time,
dominate; each worker's resident set is sampled about every second.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from typing import Any

from nmpc_offboard.campaign.execute import DaskExecutor
from nmpc_offboard.campaign.expand import RunSpec, expand_runs
from nmpc_offboard.campaign.runner import execute_run
from nmpc_offboard.campaign.spec import load_spec, spec_from_mapping
from tests.support.processes import REPO_ROOT

SMOKE = REPO_ROOT / "docs" / "campaigns" / "smoke.toml"
MEMORY_SAMPLE_S = 1.0


def smoke_runs(n: int) -> list[RunSpec]:
    """``n`` runs of the smoke campaign (more replicates of the same cells)."""
    text = SMOKE.read_text().replace("seeds = 2 ", f"seeds = {max(1, -(-n // 6))} ")
    path = REPO_ROOT / "bench" / ".campaign_scaling.toml"
    path.write_text(text)
    try:
        return expand_runs(load_spec(path))[:n]
    finally:
        path.unlink()


def tiny_runs(n: int) -> list[RunSpec]:
    """``n`` PID hovers of 0.5 s: the cheapest run a campaign can have."""
    spec = spec_from_mapping({"name": "memory", "seeds": n, "duration_s": 0.5, "missions": ["hover"],
                              "controllers": [{"name": "pid"}],
                              "uncertainty": {"mass_kg": {"relative": 0.2}}})
    return expand_runs(spec)


def serial_rate(runs: list[RunSpec]) -> dict[str, float]:
    execute_run(runs[0])  # imports and the controller builds, as a warm worker has them
    for r in {r.controller: r for r in runs}.values():
        execute_run(r)
    t0 = time.perf_counter()
    for r in runs:
        execute_run(r)
    wall = time.perf_counter() - t0
    return {"runs": len(runs), "wall_s": wall, "runs_per_s": len(runs) / wall}


def cluster_rate(runs: list[RunSpec], workers: int) -> dict[str, float]:
    t0 = time.perf_counter()
    with DaskExecutor(workers=workers) as ex:
        start_s = time.perf_counter() - t0
        warm = list({r.controller: r for r in runs}.values())
        ex.client.run(lambda: [execute_run(r)["status"] for r in warm])  # on every worker
        t1 = time.perf_counter()
        n = sum(1 for _ in ex.rows(runs, lambda: None))
        wall = time.perf_counter() - t1
    return {"workers": workers, "runs": n, "start_s": start_s, "wall_s": wall, "runs_per_s": n / wall}


def noop_overhead(workers: int, tasks: int) -> dict[str, float]:
    """Per-task cost of the scheduler alone: tasks that do nothing."""
    with DaskExecutor(workers=workers) as ex:
        ex.client.gather(ex.client.map(abs, range(-workers, 0), pure=False))
        t0 = time.perf_counter()
        ex.client.gather(ex.client.map(abs, range(-tasks, 0), pure=False))
        wall = time.perf_counter() - t0
    return {"tasks": tasks, "wall_s": wall, "ms_per_task": 1e3 * wall / tasks}


def memory_campaign(runs: list[RunSpec], workers: int) -> dict[str, Any]:
    """Fly ``runs`` on a local cluster, sampling each worker's RSS (MiB) along the way."""
    def rss_mib() -> float:
        import psutil

        return psutil.Process().memory_info().rss / 2**20

    samples: list[tuple[int, dict[str, float]]] = []
    with DaskExecutor(workers=workers) as ex:
        t0 = time.perf_counter()
        last = -1e9
        for done, _ in enumerate(ex.rows(runs, lambda: None), start=1):
            if time.perf_counter() - last >= MEMORY_SAMPLE_S or done == len(runs):
                last = time.perf_counter()
                samples.append((done, ex.client.run(rss_mib)))
        wall = time.perf_counter() - t0
    per_worker = {w: [s[w] for _, s in samples if w in s] for w in samples[0][1]}
    tenth = max(1, len(samples) // 10)
    out = {"runs": len(runs), "workers": workers, "wall_s": wall, "runs_per_s": len(runs) / wall,
           "samples": len(samples), "rss_mib": {}}
    for i, values in enumerate(per_worker.values()):
        early = statistics.median(values[tenth:2 * tenth] or values[:1])
        late = statistics.median(values[-tenth:])
        out["rss_mib"][f"worker{i}"] = {"first": values[0], "after_10pct": early, "last_10pct": late,
                                        "max": max(values), "growth_after_10pct": late - early}
    out["trace"] = [(n, sorted(s.values())) for n, s in samples[:: max(1, len(samples) // 20)]]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=120, help="runs per scaling measurement (default 120)")
    ap.add_argument("--memory-runs", type=int, default=1200,
                    help="runs of the memory campaign (default 1200)")
    ap.add_argument("--noop-tasks", type=int, default=2000)
    ap.add_argument("--json", metavar="FILE", default=None)
    args = ap.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    runs = smoke_runs(args.runs)
    results: dict[str, Any] = {"machine": platform.node(), "cores": os.cpu_count(),
                               "load_avg_start": os.getloadavg()}
    results["serial"] = serial_rate(runs)
    print(f"serial in-process: {results['serial']['runs_per_s']:.2f} runs/s ({len(runs)} runs)", flush=True)
    for n in (1, 2):
        r = cluster_rate(runs, n)
        results[f"workers_{n}"] = r
        print(f"LocalCluster {n} worker(s): {r['runs_per_s']:.2f} runs/s (start-up {r['start_s']:.1f} s)",
              flush=True)
    one, two = results["workers_1"], results["workers_2"]
    results["scaling_2_over_1"] = two["runs_per_s"] / one["runs_per_s"]
    results["overhead_ms_per_run"] = 1e3 * (one["wall_s"] - results["serial"]["wall_s"]) / len(runs)
    print(f"scaling 2/1 workers: {results['scaling_2_over_1']:.2f}x; scheduler overhead "
          f"{results['overhead_ms_per_run']:.1f} ms per run (1 worker vs in-process)", flush=True)
    results["noop"] = noop_overhead(2, args.noop_tasks)
    print(f"no-op tasks on 2 workers: {results['noop']['ms_per_task']:.2f} ms per task", flush=True)
    results["memory"] = memory_campaign(tiny_runs(args.memory_runs), 2)
    m = results["memory"]
    rss = "; ".join(f"{w}: first {v['first']:.0f}, after 10 % {v['after_10pct']:.0f}, last 10 % "
                    f"{v['last_10pct']:.0f}, max {v['max']:.0f}" for w, v in m["rss_mib"].items())
    print(f"memory campaign: {m['runs']} runs in {m['wall_s']:.0f} s ({m['runs_per_s']:.1f} runs/s); "
          f"RSS MiB {rss}", flush=True)
    results["load_avg_end"] = os.getloadavg()
    print(f"load average at start {results['load_avg_start']}, at end {results['load_avg_end']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
