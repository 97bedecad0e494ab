"""The tracking table: NMPC vs the baselines the paper argues against.

Flies every controller (NMPC, linear MPC at hover, cascaded PID) through every scenario of §5
(deterministic, resistant, noisy, disturbance) on the paper's mission and on an aggressive one
(a fast figure-eight with a ±π/2 heading sweep, ``reference.fast_figure_eight_reference``),
with the in-process closed loop against (19), and prints RMSE per axis and of the 3-D position
as Markdown tables (``--json``: one JSON object instead).

    python bench/compare_controllers.py                 # the full table (about a minute)
    python bench/compare_controllers.py --extras        # plus offset-free NMPC, tilt-limited LMPC, 100 Hz PID
    python bench/compare_controllers.py --json > table.json

All controllers run at Ts = 0.1 s (the NMPC's period) and command rotor speeds held between
steps, so the table compares control laws, not loop rates; ``--extras`` adds a PID at 100 Hz
(``PidConfig.for_period``) to show what a fast inner loop buys it, a linear MPC whose
roll/pitch bound is 0.5 rad instead of (1a)-(1b)'s ±π/2, inside which its hover model holds,
and the NMPC's opt-in offset-free variant (an estimated acceleration bias against drag).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from nmpc_offboard.control.baselines import CascadedPid, LinearMpc, LinearMpcConfig, PidConfig
from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import reference_from_name
from nmpc_offboard.sim.closed_loop import SCENARIOS, run_closed_loop

MISSIONS = {"paper": "default mission (paper: take-off, 1 m moves along x, y, z, heading turn)",
            "figure8-fast": "aggressive mission (2 m figure-eight in 6 s after a 2 s run-up, "
                            "±π/2 heading sweep)"}
AGGRESSIVE = "figure8-fast"
TILT_LIMITED_LMPC_RAD = 0.5


@dataclass(frozen=True)
class Entry:
    """One controller of the table: a label, its period and how to build it."""

    label: str
    ts_s: float
    kind: str  # nmpc | nmpc-offset-free | lmpc | lmpc-tilt | pid

    def build(self, params: VehicleParams):
        if self.kind == "nmpc":
            return Nmpc(NmpcConfig(ts_s=self.ts_s), params)
        if self.kind == "nmpc-offset-free":
            return Nmpc(NmpcConfig(ts_s=self.ts_s, offset_free=True), params)
        if self.kind == "lmpc":
            return LinearMpc(params, LinearMpcConfig(ts_s=self.ts_s))
        if self.kind == "lmpc-tilt":
            return LinearMpc(params, LinearMpcConfig(ts_s=self.ts_s, max_angle_rad=TILT_LIMITED_LMPC_RAD))
        return CascadedPid(params, PidConfig.for_period(self.ts_s))


BASE_ENTRIES = (Entry("nmpc", 0.1, "nmpc"), Entry("lmpc", 0.1, "lmpc"), Entry("pid", 0.1, "pid"))
EXTRA_ENTRIES = (Entry("nmpc, offset-free", 0.1, "nmpc-offset-free"),
                 Entry(f"lmpc, tilt ≤ {TILT_LIMITED_LMPC_RAD} rad", 0.1, "lmpc-tilt"),
                 Entry("pid @ 100 Hz", 0.01, "pid"))


def run_table(missions: list[str], scenarios: list[str], entries: tuple[Entry, ...], seed: int,
              progress: bool) -> list[dict]:
    """One summary row per (mission, scenario, controller)."""
    params = VehicleParams()
    rows = []
    for mission in missions:
        reference = reference_from_name(mission)
        for scenario in scenarios:
            for entry in entries:
                if progress:
                    print(f"  {mission} / {scenario} / {entry.label} ...", file=sys.stderr, flush=True)
                result = run_closed_loop(entry.build(params), reference, scenario, seed=seed,
                                         params=params, ts_s=entry.ts_s)
                summary = result.summary()
                summary.update(mission=mission, label=entry.label)
                rows.append(summary)
    return rows


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.{digits}f}" if abs(value) < 100 else f"{value:.3g}"


def markdown(rows: list[dict]) -> str:
    """One Markdown table per mission, then the acceptance check."""
    out = []
    for mission in dict.fromkeys(r["mission"] for r in rows):
        seconds = next(r["duration_s"] for r in rows if r["mission"] == mission)
        out.append(f"### {MISSIONS.get(mission, mission)}, {seconds:g} s\n")
        out.append("| scenario | controller | RMSE x (m) | RMSE y (m) | RMSE z (m) | RMSE ψ (rad) "
                   "| RMSE pos (m) | max tilt (rad) | min z (m) | fallbacks | rotor viol. "
                   "| median step (ms) |")
        out.append("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in (r for r in rows if r["mission"] == mission):
            e = r["rmse"]
            out.append(f"| {r['scenario']} | {r['label']} | {_fmt(e['x'])} | {_fmt(e['y'])} "
                       f"| {_fmt(e['z'])} | {_fmt(e['psi'])} | **{_fmt(r['rmse_pos'])}** "
                       f"| {_fmt(r['max_tilt_rad'], 2)} | {_fmt(r['min_z_m'], 2)} | {r['fallbacks']} "
                       f"| {r['rotor_bound_violations']} | {_fmt(r['solve_ms']['median'], 2)} |")
        out.append("")
    out.extend(acceptance_lines(rows))
    return "\n".join(out)


def acceptance_lines(rows: list[dict]) -> list[str]:
    """The acceptance check: on the aggressive mission the NMPC's position RMSE beats both baselines."""
    lines = []
    for scenario in dict.fromkeys(r["scenario"] for r in rows if r["mission"] == AGGRESSIVE):
        by = {r["label"]: r["rmse_pos"] for r in rows
              if r["mission"] == AGGRESSIVE and r["scenario"] == scenario}
        if not {"nmpc", "lmpc", "pid"} <= by.keys():
            continue
        ok = all(by["nmpc"] is not None and (by[b] is None or by["nmpc"] < by[b])
                 for b in ("lmpc", "pid"))
        lines.append(f"- {AGGRESSIVE} / {scenario}: NMPC {_fmt(by['nmpc'])} m vs LMPC "
                     f"{_fmt(by['lmpc'])} m, PID {_fmt(by['pid'])} m — "
                     f"{'NMPC lower than both' if ok else 'NMPC NOT lower than both'}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--missions", nargs="+", default=list(MISSIONS), choices=list(MISSIONS))
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    parser.add_argument("--controllers", nargs="+", default=["nmpc", "lmpc", "pid"],
                        choices=["nmpc", "lmpc", "pid"])
    parser.add_argument("--extras", action="store_true",
                        help="also the offset-free NMPC, a linear MPC with tilt ≤ "
                             f"{TILT_LIMITED_LMPC_RAD} rad and a PID at 100 Hz")
    parser.add_argument("--seed", type=int, default=0, help="seed of the process noise")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    args = parser.parse_args(argv)
    entries = tuple(e for e in BASE_ENTRIES if e.kind in args.controllers)
    if args.extras:
        entries += EXTRA_ENTRIES
    rows = run_table(args.missions, args.scenarios, entries, args.seed, not (args.quiet or args.json))
    if args.json:
        print(json.dumps({"rows": rows, "acceptance": acceptance_lines(rows)}, allow_nan=False))
    else:
        print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
