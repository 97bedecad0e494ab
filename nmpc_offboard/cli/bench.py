"""``nmpc-offboard bench``: step time and tracking of every NMPC backend, in one process.

Prints one table row per backend and horizon (or exactly one JSON object with ``--json``):
median, p90, p99 and max step time, mean iterations, position RMSE and its relative difference
to fully converged IPOPT, bound violations, and the speed-up over the paper-style baseline
(Opti + IPOPT, cold start) measured in the same run. Progress goes to stderr, never with
``--json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys

from nmpc_offboard.cli import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``bench`` and its options to the subcommands."""
    from nmpc_offboard.control.ocp import BACKENDS
    from nmpc_offboard.sim.bench import DEFAULT_BACKENDS, DEFAULT_HORIZONS, MISSIONS
    from nmpc_offboard.sim.closed_loop import SCENARIOS

    p = sub.add_parser("bench", help="benchmark the NMPC backends (step time, tracking)",
                       description="Fly every backend on the same missions in one process and "
                       "compare step times, tracking and bound violations with converged IPOPT "
                       "and the paper-style baseline (Opti + IPOPT, cold start).")
    p.add_argument("--horizon", metavar="N", type=int, action="append", default=None,
                   help="prediction horizon H_p (repeatable; default: "
                   f"{' '.join(map(str, DEFAULT_HORIZONS))})")
    p.add_argument("--backend", metavar="NAME", action="append", default=None,
                   help=f"backend to run (repeatable; one of {', '.join(BACKENDS)}; default: "
                   f"{' '.join(DEFAULT_BACKENDS)})")
    p.add_argument("--mission", metavar="NAME", action="append", default=None,
                   choices=tuple(MISSIONS),
                   help=f"mission (repeatable; {', '.join(MISSIONS)}; default: all)")
    p.add_argument("--scenario", choices=SCENARIOS, default="deterministic",
                   help="plant uncertainty of the closed loop (default: deterministic)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="shorten every mission to S seconds (default: full missions)")
    p.add_argument("--baseline-horizon", metavar="N", type=int, default=10,
                   help="H_p of the paper-style baseline (default 10)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print its rows (or one JSON object); exit code 0."""
    from nmpc_offboard.errors import ParamsError
    from nmpc_offboard.sim.bench import (
        DEFAULT_BACKENDS,
        DEFAULT_HORIZONS,
        MISSIONS,
        check_backends,
        recommended_backend,
        run_bench,
    )

    horizons = tuple(args.horizon or DEFAULT_HORIZONS)
    backends = tuple(args.backend or DEFAULT_BACKENDS)
    missions = tuple(args.mission or MISSIONS)
    if any(h < 1 for h in (*horizons, args.baseline_horizon)):
        raise UsageError("--horizon/--baseline-horizon: expected integers >= 1")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration {args.duration}: expected a number of seconds > 0")
    try:
        check_backends(backends, horizons)
    except ParamsError as exc:
        raise UsageError(f"--backend: {exc}") from None
    progress = None if args.json else (lambda msg: print(f"bench: {msg}", file=sys.stderr,
                                                          flush=True))
    _log_builds(quiet=args.json)
    report = run_bench(backends, horizons, missions, args.scenario, args.duration,
                       args.baseline_horizon, progress)
    if args.json:
        print(json.dumps(_finite(report.to_json()), allow_nan=False))
        return 0
    _print_table(report)
    best = recommended_backend(report)
    print(f"fastest backend meeting the tracking bound (RMSE within 1 % of converged IPOPT, "
          f"no violations): {best or 'none'}")
    return 0


def _log_builds(quiet: bool) -> None:
    """Code generation says what it compiles and how long it took, on stderr."""
    log = logging.getLogger("nmpc_offboard.control.solvers")
    if quiet or log.handlers:
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("bench: %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)


def _finite(obj):
    """JSON has no NaN/inf: map them to null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def _print_table(report) -> None:
    m = report.machine
    print(f"machine: {m['cpu']}, {m['cores']} cores, load {m['load_avg_1m']}, Python "
          f"{m['python']}, CasADi {m['casadi']}; missions {', '.join(report.missions)}, "
          f"scenario {report.scenario}")
    base = report.baseline
    print(f"baseline {base.backend} (H_p={base.horizon}): median {base.percentile_ms(50):.2f} ms, "
          f"p99 {base.percentile_ms(99):.2f} ms, RMSE {base.rmse_pos:.4g} m")
    print("| backend | H_p | median ms | p90 | p99 | max | iterations | RMSE pos m | vs IPOPT "
          "| violations | speed-up | meets bound |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for h, ref in sorted(report.references.items()):
        print(f"| {ref.backend} | {h} | {ref.percentile_ms(50):.3f} | {ref.percentile_ms(90):.3f} "
              f"| {ref.percentile_ms(99):.3f} | {ref.step_ms.max():.3f} | "
              f"{ref.iterations_mean:.2f} | {ref.rmse_pos:.4g} | — | {ref.violations} | "
              f"{report.baseline.percentile_ms(50) / ref.percentile_ms(50):.1f}× | — |")
    for row in report.rows:
        print(f"| {row.backend} | {row.horizon} | {row.percentile_ms(50):.3f} | "
              f"{row.percentile_ms(90):.3f} | {row.percentile_ms(99):.3f} | "
              f"{row.step_ms.max():.3f} | {row.iterations_mean:.2f} | {row.rmse_pos:.4g} | "
              f"{100 * report.rel_diff(row):+.2f} % | {row.violations} | "
              f"{report.speedup(row):.1f}× | {'yes' if report.qualifies(row) else 'no'} |")
