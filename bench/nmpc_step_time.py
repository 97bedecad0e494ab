"""Step time of the NMPC (IPOPT backend) on the default (paper) mission, every scenario.

Run from the repository root: ``python bench/nmpc_step_time.py [--repeat N]``. Prints a Markdown
table: the wall time of each controller step as the closed loop measures it (solver plus Python
overhead), IPOPT's own wall and CPU time, mean iterations and the tracking RMSE. On a shared
machine wall times vary by a factor of two between runs (compare medians of repeated runs);
the CPU time does not grow with other load.
"""

from __future__ import annotations

import argparse

from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig
from nmpc_offboard.reference import paper_mission
from nmpc_offboard.sim.closed_loop import SCENARIOS, run_closed_loop


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=1, help="runs per scenario (best median kept)")
    parser.add_argument("--discretisation", choices=("rk4", "euler"), default="rk4")
    parser.add_argument("--cold", action="store_true", help="no warm start (paper-style)")
    args = parser.parse_args()
    controller = Nmpc(NmpcConfig(discretisation=args.discretisation, warm_start=not args.cold))
    print("| scenario | step median ms | p90 | p99 | max | IPOPT wall median ms | "
          "IPOPT CPU median ms | iterations | RMSE pos m | fallbacks |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for scenario in SCENARIOS:
        best = None
        for _ in range(max(1, args.repeat)):
            s = run_closed_loop(controller, paper_mission(), scenario).summary()
            if best is None or s["solve_ms"]["median"] < best["solve_ms"]["median"]:
                best = s
        ms = best["solve_ms"]
        print(f"| {scenario} | {ms['median']:.2f} | {ms['p90']:.2f} | {ms['p99']:.2f} | "
              f"{ms['max']:.2f} | {best['controller_reported_ms_median']:.2f} | "
              f"{best['solver_cpu_ms_median']:.2f} | "
              f"{best['iterations_mean']:.2f} | {best['rmse_pos']:.4f} | {best['fallbacks']} |")


if __name__ == "__main__":
    main()
