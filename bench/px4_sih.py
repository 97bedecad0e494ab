"""Our controller against PX4's own position control on PX4 SIH, scored on the true state.

For every mission (``--missions``, default hover, the 1 m step, the paper mission, a circle),
``--repeat`` times, alternating: one flight of ``nmpc-offboard --udp 127.0.0.1:PORT --arm
--params docs/vehicles/px4_sih_quadx.toml --trajectory NAME --json --quiet [EXTRA]`` and one of
PX4's position controller flying the same reference in the same start frame
(:mod:`tests.support.px4_position`). Each flight boots its own PX4 (``$NMPC_OFFBOARD_PX4_SITL``,
instance chosen by free ports) and ends it, whatever happens; one flight at a time (PX4 runs in
real time, and this machine has two cores). Both are scored by one function
(:func:`tests.support.px4_flight.score_flight`): SIH's HIL_STATE_QUATERNION mapped into the
mission frame, position RMSE after the take-off and in total, max tilt. A flight of ours that
fails is reported with its exit reason, and the table goes on.

    python bench/px4_sih.py                                  # 4 missions × 1 pair, ≈ 5 min
    python bench/px4_sih.py --missions hover,step --repeat 2 -- --output rates
    python bench/px4_sih.py --only px4 --append bench/results/px4_sih.md
    python bench/px4_sih.py --json > flights.json

Arguments after ``--`` go to ``nmpc-offboard`` unchanged (``--output rates``, ``--no-adapt``, ...).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from nmpc_offboard.reference import REFERENCE_NAMES
from tests.support.px4_flight import FlightOutcome, fly_nmpc_offboard
from tests.support.px4_position import fly_px4_position
from tests.support.px4_sitl import Px4Sitl, skip_reason

REPO = Path(__file__).resolve().parents[1]
PARAMS = "docs/vehicles/px4_sih_quadx.toml"
MISSIONS = ("hover", "step", "paper", "circle")
CONTROLLERS = ("nmpc", "px4")
# PX4's take-off lasts its spool-up (COM_SPOOLUP_TIME 1 s) and climb ramp (MPC_TKO_RAMP_T 3 s),
# beyond the mission's 2 s climb: a column from this long after takeoff_s leaves it out
SETTLED_S = 3.0
FLIGHT_MARGIN_S = 45.0  # boot wait, NMPC build, hand-back, on top of the mission itself


@dataclass(frozen=True)
class Flight:
    """One scored flight of the table."""

    mission: str
    controller: str
    round: int
    outcome: FlightOutcome

    def row(self) -> dict[str, Any]:
        """The flight as one JSON-ready record."""
        o = self.outcome
        summary = o.summary or {}
        out: dict[str, Any] = {"mission": self.mission, "controller": self.controller, "round": self.round,
                               "exit_reason": o.exit_reason, "rc": o.rc, "ok": bool(summary.get("ok")),
                               "message": summary.get("message"), "problem": o.problem,
                               "truth_samples": len(o.truth), "wall_s": round(o.wall_s, 2)}
        out["errors"] = o.errors.as_dict() if o.errors is not None else None
        if o.estimate_errors is not None:
            out["estimate_errors"] = o.estimate_errors.as_dict()
        if o.estimator is not None:
            out["estimator"] = o.estimator.as_dict()
        if o.rc not in (0, None) and self.controller == "nmpc":
            out["stderr_tail"] = o.stderr.splitlines()[-5:]
        return out


def mission_duration_s(name: str) -> float:
    """The mission's length with its take-off (what a flight takes, before the margins)."""
    from nmpc_offboard.placement import with_takeoff
    from nmpc_offboard.reference import reference_from_name

    return with_takeoff(reference_from_name(name)).duration_s


def fly_once(mission: str, controller: str, extra: list[str], speed_factor: float | None) -> FlightOutcome:
    """Boot a fresh PX4, fly one mission with ``controller``, stop PX4 (always)."""
    factor = 1.0 if speed_factor is None else speed_factor
    with Px4Sitl(speed_factor=speed_factor) as px4:
        if controller == "px4":
            return fly_px4_position(px4, mission, speed_factor=factor)
        args = ["--arm", "--params", PARAMS, "--trajectory", mission, *extra]
        timeout_s = mission_duration_s(mission) / factor + FLIGHT_MARGIN_S
        return fly_nmpc_offboard(px4, args, timeout_s, speed_factor=factor)


def _f(value: float | None, digits: int = 3) -> str:
    return "—" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def table(flights: list[Flight]) -> str:
    """The Markdown table of every flight, then the ratio of the means per mission."""
    lines = ["| mission | controller | round | outcome | RMSE pos after take-off (m) | x / y / z (m) "
             f"| from take-off + {SETTLED_S:g} s (m) | RMSE pos total (m) | max tilt (rad) "
             "| on its estimate (m) | estimate vs truth (m) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for fl in flights:
        e, q, k = fl.outcome.errors, fl.outcome.estimate_errors, fl.outcome.estimator
        a = e.after_takeoff if e is not None else None
        outcome = fl.outcome.exit_reason
        if e is None:
            outcome += f"; {short(fl.outcome.problem)}"
        lines.append(
            f"| {fl.mission} | {fl.controller} | {fl.round} | {outcome} | "
            f"{_f(a.rmse_pos_m if a else None)} | "
            f"{' / '.join(_f(v) for v in ((a.rmse_x_m, a.rmse_y_m, a.rmse_z_m) if a else (None,) * 3))} | "
            f"{_f(e.between(e.takeoff_s + SETTLED_S, e.end_s).rmse_pos_m if e else None)} | "
            f"{_f(e.total.rmse_pos_m if e else None)} | {_f(a.max_tilt_rad if a else None, 2)} | "
            f"{_f(q.after_takeoff.rmse_pos_m if q else None)} | {_f(k.rmse_pos_m if k else None)} |")
    lines += ["", "| mission | NMPC mean RMSE after take-off (m) | PX4 mean (m) | ratio NMPC / PX4 |",
              "|---|---|---|---|"]
    for mission in dict.fromkeys(fl.mission for fl in flights):
        means = {c: _mean([fl.outcome.errors.after_takeoff.rmse_pos_m for fl in flights
                           if fl.mission == mission and fl.controller == c and fl.outcome.errors is not None
                           and fl.outcome.exit_reason == "completed"]) for c in CONTROLLERS}
        ratio = means["nmpc"] / means["px4"] if means["nmpc"] is not None and means["px4"] else None
        lines.append(f"| {mission} | {_f(means['nmpc'])} | {_f(means['px4'])} | {_f(ratio, 2)} |")
    return "\n".join(lines)


def short(problem: str | None) -> str:
    """A scoring problem in a table cell: its first clause."""
    return (problem or "").split(" (")[0][:100]


def _mean(values: list[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else None


def header(args: argparse.Namespace, extra: list[str]) -> str:
    """Where the figures come from: commit, time, machine, load, options."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                                text=True, check=False).stdout.strip() or "unknown"
    except OSError:
        commit = "unknown"
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    factor = "real time" if args.speed_factor is None else f"PX4_SIM_SPEED_FACTOR={args.speed_factor:g}"
    return (f"## {now}, commit {commit}\n\n`python bench/px4_sih.py --missions {','.join(args.missions)} "
            f"--repeat {args.repeat} --only {','.join(args.only)}"
            f"{' -- ' + ' '.join(extra) if extra else ''}` on {platform.node()} ({os.cpu_count()} cores, "
            f"Python {platform.python_version()}; load average {load} at the end), {factor}. "
            "Errors on SIH's true state in the mission frame; after take-off: t ≥ takeoff_s; "
            f"'from take-off + {SETTLED_S:g} s': t ≥ takeoff_s + {SETTLED_S:g} s, after PX4's take-off ramp; "
            "'on its estimate': the same scoring on PX4's LOCAL_POSITION_NED (recorded for PX4's "
            "position control); 'estimate vs truth': EKF2's error after take-off.\n")


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--missions", type=lambda s: [m for m in s.split(",") if m], default=list(MISSIONS),
                   help=f"comma-separated built-in references (default {','.join(MISSIONS)}; "
                   f"any of {', '.join(REFERENCE_NAMES)})")
    p.add_argument("--repeat", type=int, default=1, help="alternating pairs per mission (default 1)")
    p.add_argument("--only", type=lambda s: [c for c in s.split(",") if c], default=list(CONTROLLERS),
                   help="controllers to fly: nmpc, px4 or both (default nmpc,px4)")
    p.add_argument("--speed-factor", type=float, default=None,
                   help="PX4_SIM_SPEED_FACTOR (default: none, real time)")
    p.add_argument("--append", metavar="FILE.md", type=Path, default=None,
                   help="append the header and the table to FILE.md (e.g. bench/results/px4_sih.md)")
    p.add_argument("--json", action="store_true", help="print one JSON object (every flight) instead")
    args = p.parse_args(argv)
    bad = [m for m in args.missions if m not in REFERENCE_NAMES]
    bad += [c for c in args.only if c not in CONTROLLERS]
    if bad or args.repeat < 1:
        p.error(f"unknown mission or controller {bad}, or --repeat < 1")
    return args, extra


def interrupt(signum: int, frame: Any) -> None:
    """SIGTERM as Ctrl-C: the context managers then end the controller and PX4 (a plain SIGTERM
    would leave the controller behind; PX4 follows its parent by PR_SET_PDEATHSIG anyway)."""
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args, extra = parse(sys.argv[1:] if argv is None else argv)
    signal.signal(signal.SIGTERM, interrupt)
    reason = skip_reason()
    if reason is not None:
        print(f"px4_sih: {reason}", file=sys.stderr)
        return 2
    flights: list[Flight] = []
    for r in range(1, args.repeat + 1):
        for mission in args.missions:
            for controller in args.only:
                outcome = fly_once(mission, controller, extra, args.speed_factor)
                flights.append(Flight(mission, controller, r, outcome))
                e = outcome.errors
                print(f"px4_sih: {mission} {controller} #{r}: {outcome.exit_reason}, RMSE after take-off "
                      f"{_f(e.after_takeoff.rmse_pos_m if e else None)} m"
                      f"{'' if e else ' (' + short(outcome.problem) + ')'}", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"flights": [fl.row() for fl in flights], "extra_args": extra}, allow_nan=False,
                         default=lambda v: None))
    else:
        text = header(args, extra) + "\n" + table(flights) + "\n"
        print(text)
        if args.append is not None:
            with args.append.open("a") as f:
                f.write("\n" + text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
