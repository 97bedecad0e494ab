"""Figures 2-5 of the paper: the NMPC on the default mission in every scenario, overlaid.

Run from the repository root: ``python bench/paper_figures.py [OUT_DIR]`` (default
``bench/out/paper``). Prints one summary line per scenario.
"""

from __future__ import annotations

import sys
from pathlib import Path

from nmpc_offboard.control.nmpc import Nmpc
from nmpc_offboard.reference import paper_mission
from nmpc_offboard.sim.closed_loop import SCENARIOS, run_closed_loop
from nmpc_offboard.sim.plots import write_plots


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("bench/out/paper")
    controller = Nmpc()
    results = [run_closed_loop(controller, paper_mission(), s, seed=0) for s in SCENARIOS]
    for r in results:
        s = r.summary()
        print(f"{s['scenario']:>13}: RMSE pos {s['rmse_pos']:.4f} m, psi {s['rmse']['psi']:.4f} rad, "
              f"rotor-bound violations {s['rotor_bound_violations']}, fallbacks {s['fallbacks']}, "
              f"step median {s['solve_ms']['median']:.2f} ms")
    for path in write_plots(results, out):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
