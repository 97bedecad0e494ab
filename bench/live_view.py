"""What the live view costs the control loop: the lockstep demo's median step, three ways.

Run from the repository root: ``python bench/live_view.py [--rounds N] [--duration S]``. Each
round runs ``python -m nmpc_offboard demo --quiet --json --no-plots`` (the full MAVLink loop
against the SITL stub in lockstep, MCAP logging on) three times, in turn:

- ``off``: without ``--foxglove``;
- ``reading``: with ``--foxglove`` and a WebSocket client that subscribes to the channels the
  layout ``docs/foxglove-layout.json`` shows (what Foxglove with it subscribes to: the scene,
  the poses, the predicted path, the estimate, the reference, the solver statistics, the log;
  ``--subscribe all``: every channel, the raw and decoded MAVLink too) and reads all the time;
- ``stalled``: the same client, which stops reading once the flight streams (a small receive
  buffer and one frame of read-ahead, so the server's sends back up at once).

The step is the wall time between two control steps while flying (the publish times of the
controller log's ``/nmpc/solver_stats``, one record a step, as ``bench/loop.py`` measures it).
Alternating the three within a round spreads the shared machine's load over them alike; the
result gives each round's medians, the ratios of the medians over all rounds' steps
(``reading / off``, ``stalled / off``; the target: within 5 %), each round's ratios, the ratio
of each mode's best round, and the CPU seconds of each run's demo and stub processes (start-up
included), which the machine's load moves less.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # this checkout's packages and test harness
    sys.path.insert(0, str(REPO_ROOT))

from bench.loop import step_intervals_ms  # noqa: E402
from nmpc_offboard.live.layout import layout_topics  # noqa: E402
from tests.support.foxglove_client import FoxgloveClient, connect_when_up  # noqa: E402
from tests.support.processes import child_env, children_cpu_s, end_process, free_tcp_port  # noqa: E402

MODES = ("off", "reading", "stalled")
RUN_TIMEOUT_S = 300.0
CONNECT_TIMEOUT_S = 120.0
STREAMING_TOPIC = "/nmpc/solver_stats"  # advertised with the flight's first step


def _watch(port: int, mode: str, wanted: frozenset[str] | None, out: dict) -> None:
    """The client of one run: reads until the server closes, or stops once the flight streams."""
    try:
        if mode == "reading":
            client = connect_when_up(port, CONNECT_TIMEOUT_S, wanted=wanted)
            client.pump(timeout_s=RUN_TIMEOUT_S)
        else:
            client = connect_when_up(port, CONNECT_TIMEOUT_S, wanted=wanted, receive_buffer_bytes=4096,
                                     max_queue=1)
            client.pump(lambda c: STREAMING_TOPIC in c.topics(), CONNECT_TIMEOUT_S)
            out["stalled_after"] = len(client.messages)
            out["client"] = client  # closed by the caller once the run is over
            return
        out["received"] = len(client.messages)
        out["client"] = client
    except Exception as exc:  # reported with the run; the benchmark goes on
        out["error"] = f"{type(exc).__name__}: {exc}"


def run_once(mode: str, duration_s: float | None, wanted: frozenset[str] | None) -> dict:
    """One demo run in ``mode``; its step intervals and the live view's counters."""
    with tempfile.TemporaryDirectory(prefix="nmpc-live-") as out:
        cmd = [sys.executable, "-m", "nmpc_offboard", "demo", "--quiet", "--json", "--no-plots",
               "--out", out]
        if duration_s is not None:
            cmd += ["--duration", repr(duration_s)]
        watcher: dict = {}
        thread = None
        if mode != "off":
            port = free_tcp_port()
            # No --foxglove-wait: every mode starts its flight the same way (a pause before it
            # changes the first steps' times); the client connects as soon as the port is open,
            # a few steps into the flight at worst.
            cmd += ["--foxglove", f"127.0.0.1:{port}"]
            thread = threading.Thread(target=_watch, args=(port, mode, wanted, watcher), daemon=True)
        cpu0 = children_cpu_s()
        child = subprocess.Popen(cmd, cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
        if thread is not None:
            thread.start()
        try:
            stdout, stderr = child.communicate(timeout=RUN_TIMEOUT_S)
        finally:
            end_process(child)
        cpu_s = children_cpu_s() - cpu0  # the demo and its stub, start-up included
        if thread is not None:
            thread.join(30.0)
        client: FoxgloveClient | None = watcher.pop("client", None)
        if client is not None:
            client.close()
        if child.returncode != 0:
            raise RuntimeError(f"demo ({mode}) exited {child.returncode}: {stderr[-1500:]}")
        summary = json.loads(stdout)
        steps = step_intervals_ms(summary["logs"]["controller"])
    return {"mode": mode, "steps_ms": steps, "median_ms": statistics.median(steps),
            "steps": summary["offboard"]["steps"], "foxglove": summary["offboard"].get("foxglove"),
            "cpu_s": cpu_s, "solve_ms_median": summary["offboard"]["solve_ms"]["median"],
            "client": watcher, "load_avg_1m": os.getloadavg()[0]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="rounds of the three runs (default 5)")
    parser.add_argument("--duration", type=float, default=None, help="mission seconds (default: all)")
    parser.add_argument("--subscribe", choices=("layout", "all"), default="layout",
                        help="the clients' channels: the layout's (default) or every one")
    args = parser.parse_args()
    wanted = layout_topics() if args.subscribe == "layout" else None
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    runs = {m: [] for m in MODES}
    for r in range(max(1, args.rounds)):
        order = MODES[r % 3:] + MODES[:r % 3]  # who goes first turns with the rounds
        for mode in order:
            run = run_once(mode, args.duration, wanted)
            runs[mode].append(run)
            print(f"round {r + 1} {mode:8s} median step {run['median_ms']:.3f} ms over {run['steps']} steps,"
                  f" {run['cpu_s']:.2f} s CPU  (load {run['load_avg_1m']:.2f})", file=sys.stderr, flush=True)
    pooled = {m: statistics.median([s for run in runs[m] for s in run["steps_ms"]]) for m in MODES}
    medians = {m: [run["median_ms"] for run in runs[m]] for m in MODES}
    result = {
        "started": started,
        "rounds": args.rounds,
        "subscribe": args.subscribe,
        "median_step_ms": pooled,
        "ratio_reading_over_off": pooled["reading"] / pooled["off"],
        "ratio_stalled_over_off": pooled["stalled"] / pooled["off"],
        "round_medians_ms": medians,
        # Within a round the three runs share the machine's load most closely: each round's
        # ratio, and the ratio of each mode's best (least disturbed) round.
        "round_ratios": {m: [w / o for w, o in zip(medians[m], medians["off"], strict=True)]
                         for m in MODES[1:]},
        "ratio_of_best_rounds": {m: min(medians[m]) / min(medians["off"]) for m in MODES[1:]},
        "cpu_s_median": {m: statistics.median(run["cpu_s"] for run in runs[m]) for m in MODES},
        "load_avg_1m": {m: [run["load_avg_1m"] for run in runs[m]] for m in MODES},
        "steps": {m: sorted({run["steps"] for run in runs[m]}) for m in MODES},
        "dropped": {m: [run["foxglove"]["dropped"] for run in runs[m] if run["foxglove"]] for m in MODES},
        "client": {m: [run["client"] for run in runs[m]] for m in MODES if m != "off"},
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
