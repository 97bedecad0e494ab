"""Real-time factor and peak memory of the lockstep demo (controller + stub + logging).

Run from the repository root: ``python bench/loop.py [--duration S] [--repeat N]``. It starts
``python -m nmpc_offboard demo --quiet --json --no-plots`` (the full MAVLink loop against the
SITL stub in lockstep, MCAP logging on) as a child process and reports

- the real-time factor: simulated mission seconds / wall seconds of the whole demo process
  (process start to exit, so start-up and any code generation are included), target ≥ 20×;
- the same for the offboard loop alone (``loop_real_time_factor``: the demo's ``offboard.sim_s``,
  the 20 s mission, over ``offboard.loop_wall_s``, from the stub's first HEARTBEAT through
  preflight, the mission and the hand-back), and what lies outside it
  (``outside_loop_s``: interpreter and imports, NMPC/EKF build, the stub's start, reading the
  stub's log for the ground-truth summary);
- the controller process's peak resident memory (VmHWM of the demo process, which runs the
  controller; the stub is a separate process), target ≤ 300 MB;
- the CPU time (user + system) of the demo and the stub together (``cpu_s``, whole processes,
  start-up included): on a shared machine wall times swing with the load, CPU time much less;
- the median and 90th percentile of the wall time between two control steps while flying
  (``step_ms_median``, ``step_ms_p90``: the publish times of the controller log's
  ``/nmpc/solver_stats``, one record per step), which a short stall of the machine does not move
  as it moves the real-time factor.

The demo flies with its default backend (``rti-c``, see ``nmpc-offboard demo --help``); the
first run after a model change compiles it (logged on stderr, counted in the wall time).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

POLL_S = 0.05
REPO_ROOT = Path(__file__).resolve().parents[1]  # the child runs this checkout's package


def peak_rss_mb(pid: int) -> float | None:
    """VmHWM (peak resident set) of a live process, MB; None when unreadable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_demo(duration_s: float | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="nmpc-loop-") as out:
        cmd = [sys.executable, "-m", "nmpc_offboard", "demo", "--quiet", "--json", "--no-plots",
               "--out", out]
        if duration_s is not None:
            cmd += ["--duration", repr(duration_s)]
        start = time.perf_counter()
        cpu0 = _children_cpu_s()
        child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 cwd=REPO_ROOT)
        peak = 0.0
        while child.poll() is None:
            rss = peak_rss_mb(child.pid)
            peak = max(peak, rss or 0.0)
            time.sleep(POLL_S)
        wall_s = time.perf_counter() - start
        stdout, stderr = child.communicate()
        cpu_s = _children_cpu_s() - cpu0  # the demo waits for the stub: its time is included
        if child.returncode != 0:
            raise SystemExit(f"loop: demo failed ({child.returncode}): {stderr.strip()[-300:]}")
        summary = json.loads(stdout)
        steps_ms = step_intervals_ms(summary.get("logs", {}).get("controller"))
    flown_s = float(summary.get("duration_s") or summary["steps"] * summary["ts_s"])
    offboard = summary.get("offboard") or {}
    # the offboard loop alone: vehicle heard (the stub started) to hand-back done
    loop_s = offboard.get("loop_wall_s") or offboard.get("wall_s")
    sim_s = offboard.get("sim_s") or flown_s
    return {"flown_s": flown_s, "wall_s": wall_s, "real_time_factor": flown_s / wall_s,
            "loop_wall_s": loop_s, "loop_real_time_factor": sim_s / loop_s if loop_s else None,
            "outside_loop_s": wall_s - loop_s if loop_s else None,
            "cpu_s": cpu_s, "peak_rss_mb": peak, "rmse_pos": summary.get("rmse_pos"),
            "step_ms_median": statistics.median(steps_ms) if steps_ms else None,
            "step_ms_p90": statistics.quantiles(steps_ms, n=10)[-1] if len(steps_ms) > 1 else None,
            "load_avg_1m": os.getloadavg()[0]}


def step_intervals_ms(controller_log: str | None) -> list[float]:
    """Wall ms between consecutive control steps of a flight, from the log's publish times."""
    if not controller_log:
        return []
    if str(REPO_ROOT) not in sys.path:  # this checkout's reader, as the child ran its package
        sys.path.insert(0, str(REPO_ROOT))
    from flight_logs.reader import open_log

    with open_log(controller_log) as log:
        stamps = sorted(m.publish_time_ns for m in log.messages("/nmpc/solver_stats"))
    return [(b - a) * 1e-6 for a, b in itertools.pairwise(stamps)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=None, help="mission seconds")
    parser.add_argument("--repeat", type=int, default=1, help="runs (best factor kept)")
    args = parser.parse_args()
    if not (REPO_ROOT / "nmpc_offboard" / "cli" / "demo.py").is_file():
        print("loop: pending — the demo subcommand (branch bridge) is not in this checkout",
              file=sys.stderr)
        return 2
    runs = [run_demo(args.duration) for _ in range(max(1, args.repeat))]
    best = max(runs, key=lambda r: r["real_time_factor"])
    print(json.dumps({"best": best, "runs": runs}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
