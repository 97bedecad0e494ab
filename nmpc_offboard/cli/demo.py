"""``nmpc-offboard demo``: fly the paper mission against the bundled SITL stub, over MAVLink.

Starts ``python -m sitl_stub`` as a separate process in lockstep on a free loopback port, flies
the mission with the offboard loop (EKF → NMPC → setpoints) with logging on, always stops the
stub, and leaves in ``--out DIR``: both MCAP logs, the paper's figures and ``summary.json``.

The tracking statistics of the summary are measured on the stub's ground truth (its MCAP log),
so they are the same quantities as ``simulate --json`` (the same :meth:`SimulationResult.summary`
computes them); ``offboard`` holds the controller's own view (estimate-based, link counters).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from nmpc_offboard.arguments import add_foxglove_option
from nmpc_offboard.cli import UsageError, add_backend_option
from nmpc_offboard.cli.fly import (
    EKF_ACCEL_VAR_M2_S4,
    EKF_ANGULAR_VAR_RAD2_S4,
    add_max_tilt_option,
    add_slew_weight_option,
)
from nmpc_offboard.control.output import OUTPUT_MODES
from nmpc_offboard.offboard.autopilot import PX4_STUB

# The output modes the bundled stub obeys, in OUTPUT_MODES' order.
STUB_OUTPUTS = tuple(m for m in OUTPUT_MODES if any(o.value == m for o in PX4_STUB.outputs))

SCENARIOS = ("deterministic", "resistant", "noisy", "disturbance")
# Figure 5: ±0.5 m/s impulses in ż at k = 80 and k = 120 of the mission (Ts = 0.1 s).
DISTURBANCE_IMPULSES = ((8.0, 0.5), (12.0, -0.5))
IMPULSE_LEAD_S = 0.003
STUB_STOP_TIMEOUT_S = 5.0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``demo`` and its options to the subcommands."""
    p = sub.add_parser("demo", help="fly the paper mission against the bundled sitl-stub (lockstep)",
                       description="Start the SITL stub on a free loopback port in lockstep, fly "
                       "the paper mission over MAVLink, write logs, figures and summary.json.")
    p.add_argument("--scenario", choices=SCENARIOS, default="deterministic",
                   help="§5 scenario of the vehicle (default deterministic)")
    p.add_argument("--output", choices=STUB_OUTPUTS, default="rotors",
                   help="setpoint mode (default rotors)")
    p.add_argument("--out", metavar="DIR", default="demo-out", help="output directory (default ./demo-out)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="mission seconds (default: the whole paper mission)")
    p.add_argument("--trajectory", metavar="NAME", default=None, help="built-in reference (default paper)")
    p.add_argument("--seed", metavar="N", type=int, default=0, help="stub noise seed (default 0)")
    p.add_argument("--compare", action="store_true",
                   help="also run `simulate` on the same scenario and report the RMSE ratio")
    p.add_argument("--accel-noise", metavar="VAR", type=float, default=EKF_ACCEL_VAR_M2_S4,
                   help=f"EKF translational acceleration noise, m²/s⁴ (default {EKF_ACCEL_VAR_M2_S4:g})")
    add_backend_option(p)
    add_max_tilt_option(p)
    add_slew_weight_option(p)
    add_foxglove_option(p, "the controller's view of the flight (its log's channels and a 3-D scene)",
                        wait=True)
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress and status lines")
    p.add_argument("--json", action="store_true", help="print summary.json's object on stdout")


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.quiet:
        print(f"demo: {text}", file=sys.stderr, flush=True)


def fly_namespace(args: argparse.Namespace, out_dir: Path) -> argparse.Namespace:
    """The ``fly`` options the demo's controller runs with."""
    return argparse.Namespace(
        udp=None, tcp=None, serial=None, baud=57600, signing_key=None, target_system=1,
        heartbeat_timeout=20.0, link_timeout=5.0, reference=None, trajectory=args.trajectory,
        duration=args.duration, arm=True, handback="loiter", output=args.output, rate=None,
        lockstep=True, horizon=10, ts=0.1, max_tilt=args.max_tilt, slew_weight=args.slew_weight,
        motor_fault=[], backend=args.backend,
        estimator="ekf", inner_loop="auto",
        measurements="full", accel_noise=args.accel_noise, angular_noise=EKF_ANGULAR_VAR_RAD2_S4,
        params=None, log=str(out_dir), quiet=args.quiet, json=False,
        foxglove=getattr(args, "foxglove", None), foxglove_wait=getattr(args, "foxglove_wait", 0.0))


def stub_command(port: int, scenario: str, log_dir: Path, seed: int, flight_start_s: float,
                 period_s: float) -> list[str]:
    """``python -m sitl_stub ...`` for the scenario; the disturbance impulses in vehicle time."""
    cmd = [sys.executable, "-m", "sitl_stub", "--udp", f"127.0.0.1:{port}", "--lockstep",
           "--lockstep-period", repr(period_s), "--log", str(log_dir), "--seed", str(seed)]
    if scenario == "disturbance":
        # In the last physics step (2 ms at the stub's 500 Hz) before the control instant, so the
        # step k telemetry already carries the kick, as in `simulate` ("before step k"); 1 ms
        # before is too late (the kick lands after that telemetry: 3x simulate's RMSE).
        for t_s, dv in DISTURBANCE_IMPULSES:
            cmd += ["--disturb", f"{flight_start_s + t_s - IMPULSE_LEAD_S:.4f}:dz:{dv}"]
    else:
        cmd += ["--scenario", scenario]
    return cmd


def expected_flight_start_s(period_s: float) -> float:
    """Vehicle time at which the lockstep handshake hands the mission its t = 0.

    Preflight streams 1 s, then OFFBOARD and arming take one period each to be acknowledged and
    one to be seen: deterministic in lockstep; the demo checks it after the flight.
    """
    from nmpc_offboard.offboard.loop import OffboardConfig

    return OffboardConfig().preflight_stream_s + 4 * period_s


def run(args: argparse.Namespace) -> int:
    """Fly the demo and print its table (or one JSON object); exit code 0 when it completed, 1 if not."""
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration {args.duration}: expected a number of seconds > 0")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create the directory ({exc.strerror or exc})") from None
    summary = run_demo(args, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    elif not args.quiet:
        print_table(summary, out)
    if not summary["offboard"]["ok"]:
        print(f"nmpc-offboard: error: demo flight failed: {summary['offboard']['message']}",
              file=sys.stderr)
        return 1
    return 0


def run_demo(args: argparse.Namespace, out: Path) -> dict:
    """Start the stub, fly the mission against it in lockstep, collect both logs; the summary."""
    from nmpc_offboard.cli.fly import fly_loop
    from nmpc_offboard.mavlink.transport import UdpLink

    period_s = 0.1
    t_start = time.monotonic()
    stub_dir = out / ".stub-log"
    shutil.rmtree(stub_dir, ignore_errors=True)
    link = UdpLink.listen(("127.0.0.1", 0))
    port = link.local_address[1]
    flight_start = expected_flight_start_s(period_s)
    cmd = stub_command(port, args.scenario, stub_dir, args.seed, flight_start, period_s)
    stub: dict[str, Any] = {}

    def start_stub() -> None:
        _say(args, f"starting sitl-stub ({args.scenario}, lockstep) -> 127.0.0.1:{port}")
        stub["proc"] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    try:
        # The stub starts now, not once the controller is built: its start-up (a second of
        # imports) runs beside the controller's. In lockstep it waits for the first setpoint
        # (beaconing), and its first frames wait in the bound socket, so nothing times out.
        start_stub()
        _say(args, "building the NMPC and the EKF ...")
        offboard, loop = fly_loop(fly_namespace(args, out), link=link, address=f"udp 127.0.0.1:{port}")
    finally:
        stub_output = stop_stub(stub.get("proc"))
    _say(args, f"flight {offboard['exit_reason']}: {offboard['message']}")
    stub_log = move_stub_log(stub_dir, out)
    summary = ground_truth_summary(stub_log, loop, args.scenario, args.seed, flight_start)
    summary.update({
        "frames_rx": offboard["frames_rx"], "frames_tx": offboard["frames_tx"],
        "wall_s": time.monotonic() - t_start, "sim_s": offboard["sim_s"],
        "output": args.output, "reference": offboard.get("reference"),
        "logs": {"controller": offboard.get("log"), "stub": str(stub_log) if stub_log else None},
        "stub": stub_output, "offboard": offboard,
    })
    if not args.no_plots and summary.get("_result") is not None:
        from nmpc_offboard.sim.plots import write_plots

        summary["plots"] = [str(p) for p in write_plots(summary["_result"], out)]
    summary.pop("_result", None)
    if args.compare:
        summary["simulate"] = simulate_reference(args)
        ours, theirs = summary.get("rmse_pos"), summary["simulate"].get("rmse_pos")
        summary["rmse_pos_ratio_vs_simulate"] = ours / theirs if ours and theirs else None
    return summary


def stop_stub(proc: subprocess.Popen | None) -> dict:
    """Terminate the stub (SIGTERM, then SIGKILL); its exit code and last output line."""
    if proc is None:
        return {"started": False}
    if proc.poll() is None:
        proc.terminate()
    try:
        stdout, stderr = proc.communicate(timeout=STUB_STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate()
    lines = [ln for ln in (stdout + stderr).splitlines() if ln.strip()]
    return {"started": True, "returncode": proc.returncode, "last_line": lines[-1] if lines else ""}


def move_stub_log(stub_dir: Path, out: Path) -> Path | None:
    """Move the stub's log into ``out`` under a stable name; its new path, or None without one."""
    files = sorted(stub_dir.glob("*.mcap"))
    if not files:
        return None
    target = out / files[-1].name
    files[-1].replace(target)
    shutil.rmtree(stub_dir, ignore_errors=True)
    return target


def ground_truth_summary(stub_log: Path | None, loop: Any, scenario: str, seed: int,
                         flight_start_expected_s: float) -> dict:
    """``simulate``'s summary fields, measured on the stub's ground truth at the control steps."""
    from nmpc_offboard.sim.truth import result_from_ground_truth

    if stub_log is None:
        return {"scenario": scenario, "tracking_source": "none (no stub log)", "_result": None}
    rec = loop.record
    start = rec.flight_start_vehicle_s
    impulses = ()
    if scenario == "disturbance" and start is not None:
        impulses = tuple((round((flight_start_expected_s + t - start) / 0.1), dv)
                         for t, dv in DISTURBANCE_IMPULSES)
    result = result_from_ground_truth(stub_log, rec, scenario, loop.controller_name, seed, 0.1,
                                      loop.controller, impulses)
    summary = result.summary()
    summary["tracking_source"] = "ground_truth"
    summary["flight_start_vehicle_s"] = start
    summary["_result"] = result
    return summary


def simulate_reference(args: argparse.Namespace) -> dict:
    """``simulate --json`` of the same mission and scenario, in-process."""
    from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig
    from nmpc_offboard.reference import paper_mission, reference_from_name
    from nmpc_offboard.sim.closed_loop import run_closed_loop

    reference = reference_from_name(args.trajectory) if args.trajectory else paper_mission()
    # the demo's tilt limit and slew weight: like for like
    config = NmpcConfig(max_tilt_rad=args.max_tilt, lambda_du=args.slew_weight)
    result = run_closed_loop(Nmpc(config), reference, args.scenario, duration_s=args.duration,
                             seed=args.seed)
    return result.summary()


def print_table(s: dict, out: Path) -> None:
    """Print the demo's summary: tracking on the ground truth, solve times, links and files."""
    def f(v: Any, unit: str = "") -> str:
        return "n/a" if v is None else f"{v:.4g}{unit}"

    off = s["offboard"]
    rmse = s.get("rmse") or {}
    rows = [
        ("scenario / output", f"{s.get('scenario')} / {s['output']}"),
        ("flight", f"{off['exit_reason']} ({off['steps']} steps, {f(s['sim_s'], ' s')} sim "
                   f"in {f(s['wall_s'], ' s')} wall)"),
        ("position RMSE (truth)", f(s.get("rmse_pos"), " m")),
        ("RMSE x / y / z / psi", " / ".join(f(rmse.get(a)) for a in ("x", "y", "z", "psi"))),
        ("rotor-bound violations", str(s.get("rotor_bound_violations"))),
        ("fallbacks / overruns", f"{s.get('fallbacks')} / {off['overruns']}"),
        ("solve median / p99", f"{f(off['solve_ms']['median'], ' ms')} / {f(off['solve_ms']['p99'], ' ms')}"),
        ("datagrams rx / tx", f"{s['frames_rx']} / {s['frames_tx']}"),
    ]
    if "simulate" in s:
        rows.append(("simulate RMSE (ratio)", f"{f(s['simulate'].get('rmse_pos'), ' m')} "
                                              f"({f(s.get('rmse_pos_ratio_vs_simulate'))})"))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    print(f"  wrote {out / 'summary.json'}, logs and figures in {out}")
