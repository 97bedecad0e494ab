"""``nmpc-offboard simulate``: fly a controller against the simulator model (19) in-process.

Prints a short summary (or exactly one JSON object with ``--json``), optionally writes the
figures of the paper (``--plot DIR``). Progress goes to stderr on long runs, never with --json.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys

from nmpc_offboard.cli import (
    UsageError,
    add_backend_option,
    add_params_option,
    parse_timed_fault,
    show_build_log,
)
from nmpc_offboard.model import DISCRETISATIONS

CONTROLLERS = ("nmpc", "lmpc", "pid")
PROGRESS_MIN_STEPS = 100  # shorter runs finish before progress would help


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``simulate`` and its options to the subcommands."""
    from nmpc_offboard.reference import REFERENCE_NAMES
    from nmpc_offboard.sim.closed_loop import SCENARIOS

    p = sub.add_parser("simulate", help="closed loop against the uncertain model (19), in-process",
                       description="Fly a controller along a reference against the simulator "
                       "model (19) of a §5 scenario and report tracking statistics.")
    p.add_argument("--scenario", choices=SCENARIOS, default="deterministic",
                   help="uncertainty of the plant (default: deterministic)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--reference", metavar="FILE.csv", default=None,
                     help="reference trajectory CSV with header t,x,y,z,psi (s, m ENU z up, rad)")
    src.add_argument("--trajectory", metavar="NAME", choices=REFERENCE_NAMES, default=None,
                     help=f"built-in reference: {', '.join(REFERENCE_NAMES)} (default: paper)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="flight time in s (default: the end of the reference)")
    p.add_argument("--seed", metavar="N", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--controller", choices=CONTROLLERS, default="nmpc",
                   help="nmpc (Problem 1) or a baseline: lmpc (linear MPC), pid (cascaded PID)")
    add_params_option(p)
    p.add_argument("--fault", metavar="T:ROTOR:FRACTION", action="append", default=[],
                   help="from T s on, ROTOR (1..4) keeps FRACTION of its Ω_max (repeatable)")
    p.add_argument("--plot", metavar="DIR", default=None, help="write the PNG figures into DIR")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")
    p.add_argument("--horizon", metavar="N", type=int, default=10, help="H_p (default 10)")
    p.add_argument("--ts", metavar="S", type=float, default=0.1, help="Ts in s (default 0.1)")
    p.add_argument("--discretisation", choices=DISCRETISATIONS, default=None,
                   help="NMPC prediction: rk4 (default) or euler (the paper's)")
    p.add_argument("--z-floor", metavar="M", type=float, default=None,
                   help="NMPC floor constraint z >= M on the predicted states")
    p.add_argument("--max-tilt", metavar="RAD", type=float, default=None,
                   help="NMPC limit on |roll| and |pitch| in rad (default ±π/2 of (1a)-(1b))")
    p.add_argument("--tighten", action="store_true", default=None,
                   help="tighten --z-floor/--max-tilt by interval enclosures of the scenario's "
                   "model error (friction, 4σ of the noise), so the TRUE state keeps them")
    p.add_argument("--offset-free", action="store_true", default=None,
                   help="NMPC estimates a constant acceleration bias (drag, wind) online")
    # IPOPT by default here: simulate reproduces the paper (its ±π/2 angle bounds too) with the
    # reference solver. `fly`/`demo` default to rti-c (and a 0.5 rad tilt limit).
    add_backend_option(p, default="ipopt")


def run(args: argparse.Namespace) -> int:
    """Fly the in-process closed loop and print its summary (or one JSON object); exit code 0."""
    from nmpc_offboard.params import load_params
    from nmpc_offboard.reference import load_reference_csv, paper_mission, reference_from_name
    from nmpc_offboard.sim.closed_loop import run_closed_loop

    faults = [parse_timed_fault(text) for text in args.fault]
    _check_numbers(args)
    params = load_params(args.params)
    if args.reference is not None:
        reference = load_reference_csv(args.reference)
    elif args.trajectory is not None:
        reference = reference_from_name(args.trajectory)
    else:
        reference = paper_mission()
    controller = _make_controller(args, params)
    progress = None if args.json else _progress_printer()
    result = run_closed_loop(controller, reference, args.scenario, duration_s=args.duration,
                             seed=args.seed, params=params, faults=faults, ts_s=args.ts,
                             progress=progress)
    summary = result.summary()
    summary["reference"] = reference.name
    if args.plot is not None:
        from nmpc_offboard.sim.plots import write_plots

        summary["plots"] = [str(p) for p in write_plots(result, args.plot)]
    try:
        if args.json:
            print(json.dumps(summary, allow_nan=False), flush=True)
        else:
            _print_summary(summary)
            sys.stdout.flush()
    except BrokenPipeError:  # e.g. piped into `head`: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


def _check_numbers(args: argparse.Namespace) -> None:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration {args.duration}: expected a number of seconds > 0")
    if not (math.isfinite(args.ts) and args.ts > 0):
        raise UsageError(f"--ts {args.ts}: expected a number of seconds > 0")
    if args.horizon < 1:
        raise UsageError(f"--horizon {args.horizon}: expected an integer >= 1")
    if args.max_tilt is not None and not (math.isfinite(args.max_tilt)
                                          and 0 < args.max_tilt <= math.pi / 2):
        raise UsageError(f"--max-tilt {args.max_tilt}: expected radians in (0, π/2]")
    if args.z_floor is not None and not math.isfinite(args.z_floor):
        raise UsageError(f"--z-floor {args.z_floor}: expected a finite height in m")
    nmpc_only = {"--discretisation": args.discretisation, "--z-floor": args.z_floor,
                 "--max-tilt": args.max_tilt, "--offset-free": args.offset_free,
                 "--tighten": args.tighten}
    for option, value in nmpc_only.items():
        if value is not None and args.controller != "nmpc":
            raise UsageError(f"{option} applies to --controller nmpc only")
    if args.tighten and args.z_floor is None and args.max_tilt is None:
        raise UsageError("--tighten needs a constraint to tighten: --z-floor and/or --max-tilt")


def _make_controller(args: argparse.Namespace, params):  # -> Controller
    if args.controller == "nmpc":
        from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig

        config = NmpcConfig(ts_s=args.ts, horizon=args.horizon,
                            discretisation=args.discretisation or "rk4",
                            z_floor_m=args.z_floor, max_tilt_rad=args.max_tilt,
                            offset_free=bool(args.offset_free), backend=args.backend)
        if not args.json:
            show_build_log()
        controller = Nmpc(config, params)
        if args.tighten:
            from nmpc_offboard.control.bounds import scenario_error_bounds, tightened_state_bounds
            from nmpc_offboard.intervals.tightening import StateConstraints
            from nmpc_offboard.sim.closed_loop import Scenario

            scen = Scenario.from_name(args.scenario)
            constraints = StateConstraints(z_floor_m=args.z_floor, max_tilt_rad=args.max_tilt)
            bounds = scenario_error_bounds(scen.friction_per_s, scen.noise_variance)
            controller.set_state_bounds(*tightened_state_bounds(config, params, constraints, bounds))
        return controller
    try:
        baselines = importlib.import_module("nmpc_offboard.control.baselines")
        make_baseline = baselines.make_baseline
    except (ImportError, AttributeError):
        raise UsageError(f"--controller {args.controller}: the baselines module "
                         "(nmpc_offboard.control.baselines) is not available in this installation") from None
    return make_baseline(args.controller, params, ts_s=args.ts, horizon=args.horizon)


def _progress_printer():
    """Progress on stderr at every quarter of a long run."""
    shown = set()

    def report(k: int, steps: int) -> None:
        if steps < PROGRESS_MIN_STEPS:
            return
        quarter = (4 * k) // steps
        if quarter not in shown and quarter > 0:
            shown.add(quarter)
            print(f"simulate: {25 * quarter}% ({k}/{steps} steps)", file=sys.stderr, flush=True)

    return report


def _fmt(v: float | None, unit: str = "") -> str:
    return "n/a" if v is None else f"{v:.4g}{unit}"


def _print_summary(s: dict) -> None:
    rmse, mx, ms = s["rmse"], s["max_abs_error"], s["solve_ms"]
    print(f"{s['controller']} on {s['reference']}, scenario {s['scenario']}: {s['steps']} steps "
          f"of {s['ts_s']} s (seed {s['seed']})")
    print("  RMSE      " + "  ".join(f"{a}={_fmt(rmse[a])}" for a in ("x", "y", "z", "psi"))
          + f"  pos={_fmt(s['rmse_pos'], ' m')}")
    print("  max |err| " + "  ".join(f"{a}={_fmt(mx[a])}" for a in ("x", "y", "z", "psi")))
    print(f"  rotor-bound violations {s['rotor_bound_violations']}, state-bound violations "
          f"{s['state_bound_violations']}, fallbacks {s['fallbacks']}"
          + (", DIVERGED" if s["diverged"] else ""))
    print(f"  step time median {_fmt(ms['median'], ' ms')}, p90 {_fmt(ms['p90'], ' ms')}, "
          f"p99 {_fmt(ms['p99'], ' ms')}, max {_fmt(ms['max'], ' ms')}")
    for path in s.get("plots", []):
        print(f"  wrote {path}")
