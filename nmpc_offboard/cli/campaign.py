"""``nmpc-offboard campaign SPEC.toml --out DIR``: a Monte-Carlo robustness campaign.

Reads the spec (docs/campaigns.md), flies every run that ``DIR`` does not hold yet — serially
(``--workers 0``), on a local Dask cluster (``--workers N``, default the cores) or on a running
one (``--scheduler tcp://HOST:8786``) — and leaves ``DIR/runs.parquet`` (a row per run),
``DIR/summary.json`` (per cell) and the figures. A progress bar with an ETA goes to stderr
(none with ``--json``, whose stdout is exactly one JSON object). Ctrl-C keeps every finished
row (exit 130); ``--resume`` flies only the runs still missing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

from nmpc_offboard.arguments import EXIT_INTERRUPTED
from nmpc_offboard.cli import UsageError

BAR_WIDTH = 28
PLAIN_EVERY_S = 5.0  # progress lines when stderr is not a terminal


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``campaign`` and its options to the subcommands."""
    p = sub.add_parser("campaign", help="Monte-Carlo robustness campaign over drawn vehicles and faults "
                       "(Dask)", description="Fly every run of a campaign spec (missions x scenarios x "
                       "controllers x fault schedules x seeds, with drawn vehicle parameters), in-process "
                       "or over MAVLink, serially or on Dask workers; write a Parquet row per run, "
                       "summary.json per cell and the figures.")
    p.add_argument("spec", metavar="SPEC.toml", help="the campaign spec (see docs/campaigns.md)")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", metavar="N", type=int, default=None,
                       help="a local Dask cluster of N single-threaded processes (default: the cores); "
                       "0 runs serially in this process")
    where.add_argument("--scheduler", metavar="ADDRESS", default=None,
                       help="a running Dask scheduler, e.g. tcp://10.0.0.5:8786 (its workers need "
                       "nmpc-offboard installed)")
    p.add_argument("--resume", action="store_true",
                   help="continue the campaign in DIR: runs already there are not flown again")
    p.add_argument("--json", action="store_true", help="print summary.json's object on stdout")


def run(args: argparse.Namespace) -> int:
    """Run a campaign spec (serially, on a local cluster or a scheduler); exit 0, or 2 for a bad spec."""
    from nmpc_offboard.campaign.driver import run_campaign
    from nmpc_offboard.campaign.spec import load_spec

    if args.workers is not None and args.workers < 0:
        raise UsageError(f"--workers {args.workers}: expected 0 (serial) or a number of processes")
    spec = load_spec(args.spec)
    progress = None if args.json else ProgressBar(sys.stderr)
    result = run_campaign(spec, args.out, workers=args.workers, scheduler=args.scheduler,
                          resume=args.resume, progress=progress)
    if progress is not None:
        progress.close()
    if args.json:
        print(json.dumps(result.summary, allow_nan=False), flush=True)
    else:
        print_summary(result)
    if result.interrupted:
        print(f"nmpc-offboard: campaign interrupted: {result.summary['done']} of {result.runs} runs "
              f"kept in {result.out_dir}; --resume flies the rest", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


class ProgressBar:
    """``[#####.....] 40/120 runs, 1 error, 2.1 runs/s, ETA 38 s`` on stderr: rewritten in
    place on a terminal, a line every few seconds otherwise (logs stay readable)."""

    def __init__(self, stream: Any, clock: Any = time.monotonic):
        self.stream = stream
        self.clock = clock
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0: float | None = None
        self.last_line_s = -math.inf
        self.shown = False

    def __call__(self, done: int, total: int, errors: int, executor: str) -> None:
        now = self.clock()
        if self.t0 is None:
            self.t0 = now
            print(f"campaign: {total} runs to fly ({executor})", file=self.stream, flush=True)
            return
        line = self.line(done, total, errors, now - self.t0)
        if self.tty:
            self.stream.write("\r" + line.ljust(79))
            self.stream.flush()
            self.shown = True
        elif now - self.last_line_s >= PLAIN_EVERY_S or done == total:
            self.last_line_s = now
            print(line, file=self.stream, flush=True)

    @staticmethod
    def line(done: int, total: int, errors: int, elapsed_s: float) -> str:
        filled = round(BAR_WIDTH * done / total) if total else BAR_WIDTH
        rate = done / elapsed_s if elapsed_s > 0 else 0.0
        eta = f"ETA {_duration((total - done) / rate)}" if rate > 0 and done < total else (
            f"done in {_duration(elapsed_s)}" if done == total else "ETA ...")
        failed = f", {errors} error{'s' if errors != 1 else ''}" if errors else ""
        return (f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {done}/{total} runs{failed}, "
                f"{rate:.2f} runs/s, {eta}")

    def close(self) -> None:
        if self.shown:
            self.stream.write("\n")
            self.stream.flush()


def _duration(seconds: float) -> str:
    s = max(0, round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


def print_summary(result: Any) -> None:
    """One line per cell: success, RMSE p50/p90/max, violations, fallbacks, step time."""
    s = result.summary

    def f(v: Any, scale: float = 1.0, unit: str = "") -> str:
        return "n/a" if v is None else f"{v * scale:.3g}{unit}"

    print(f"campaign {s['campaign']} ({s['kind']}): {s['done']}/{s['runs']} runs "
          f"({result.flown} flown now, {result.skipped} already done, {s['errors']} errors) "
          f"in {f(result.wall_s, unit=' s')}, {result.executor}")
    width = max((len(c["cell"]) for c in s["cells"]), default=4)
    print(f"  {'cell':<{width}}  success  RMSE p50 / p90 / max [mm]   rotor/state viol.  fallbacks"
          "  step p50/p99 [ms]")
    for c in s["cells"]:
        r, ms = c["rmse_pos_m"], c["solve_ms"]
        print(f"  {c['cell']:<{width}}  {f(c['success_rate'], 100, '%'):>7}  "
              f"{f(r['p50'], 1e3)} / {f(r['p90'], 1e3)} / {f(r['max'], 1e3)}".ljust(width + 40)
              + f"{c['rotor_bound_violations']['runs']}/{c['state_bound_violations']['runs']} runs".ljust(19)
              + f"{c['fallbacks']['steps']}".ljust(11) + f"{f(ms['p50'])}/{f(ms['p99'])}")
    print(f"  wrote {result.out_dir}/runs.parquet, summary.json"
          + "".join(f", {p.name}" for p in result.plots))
