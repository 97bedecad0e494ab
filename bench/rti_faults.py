"""Motor-fault missions flown by the real-time iteration and by IPOPT, side by side.

Each case is a mission of ``simulate`` (deterministic plant (19)) with or without a rotor
degraded mid-flight; each is flown by IPOPT (the reference) and by the chosen fast backends,
with the paper's ±π/2 angle bounds and with flying's tilt limit. Printed per case: position
RMSE, its difference to IPOPT, fallbacks, rotor-bound violations, how many steps needed the
full SQP, the mean number of QPs per step and the largest true tilt.

Usage: ``python bench/rti_faults.py [--backend rti-c]... [--tilt none --tilt 0.5]
[--slew-weight 1] [--json]``.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig  # noqa: E402
from nmpc_offboard.model import PHI, THETA  # noqa: E402
from nmpc_offboard.reference import (  # noqa: E402
    StepEvent,
    fast_figure_eight_reference,
    paper_mission,
    step_reference,
    step_sequence,
)
from nmpc_offboard.sim.closed_loop import run_closed_loop  # noqa: E402


def climb():
    """z 1 → 2.5 m and x 0 → 1 m together, blended over 0.8 s (tests/nmpc_offboard/sim/test_simulate.py)."""
    return step_sequence("climb", (0.0, 0.0, 1.0, 0.0),
                         [StepEvent(1.0, 2, 2.5), StepEvent(1.0, 0, 1.0)], 4.0, 0.8)


CASES = (
    ("climb", climb, ()),
    ("climb, rotor 3 at 75 %", climb, ((0.5, 3, 0.75),)),
    ("climb, rotor 1 at 70 %", climb, ((0.5, 1, 0.7),)),
    ("climb, rotor 3 at 40 %", climb, ((0.5, 3, 0.4),)),
    ("1 m step, rotor 3 at 75 %", step_reference, ((0.5, 3, 0.75),)),
    ("paper, rotor 3 at 75 % at 3 s", paper_mission, ((3.0, 3, 0.75),)),
    ("fast figure-8, rotor 2 at 75 % at 2 s", fast_figure_eight_reference, ((2.0, 2, 0.75),)),
)


def fly(controller: Nmpc, reference, faults) -> dict:
    controller.reset()
    counts: collections.Counter = collections.Counter()
    solve = controller._backend.solve

    def counted(*args, **kwargs):
        sol = solve(*args, **kwargs)
        counts["steps"] += 1
        counts["qps"] += sol.iterations
        counts["sqp"] += int(sol.status.startswith("sqp"))
        return sol

    controller._backend.solve = counted
    try:
        r = run_closed_loop(controller, reference, "deterministic", faults=list(faults))
    finally:
        controller._backend.solve = solve
    s = r.summary()
    return {"rmse_pos": s["rmse_pos"], "fallbacks": s["fallbacks"],
            "violations": s["rotor_bound_violations"], "sqp_steps": counts["sqp"],
            "qps_per_step": counts["qps"] / max(counts["steps"], 1),
            "max_tilt_rad": float(np.max(np.abs(r.fine_x[:, [PHI, THETA]])))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", action="append", default=None, help="fast backend (repeatable)")
    ap.add_argument("--tilt", action="append", default=None,
                    help="tilt limit in rad or 'none' (±π/2) (repeatable)")
    ap.add_argument("--slew-weight", type=float, default=0.1,
                    help="λ_Δu (default 0.1, the paper's; flying's default is 1.0)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    backends = args.backend or ["rti-c"]
    tilts = [None if t == "none" else float(t) for t in (args.tilt or ["none", "0.5"])]
    rows = []
    for tilt in tilts:
        controllers = {b: Nmpc(NmpcConfig(backend=b, max_tilt_rad=tilt, lambda_du=args.slew_weight))
                       for b in ["ipopt", *backends]}
        for name, make_reference, faults in CASES:
            reference = make_reference()
            ref = fly(controllers["ipopt"], reference, faults)
            for backend in ["ipopt", *backends]:
                row = ref if backend == "ipopt" else fly(controllers[backend], reference, faults)
                rel = row["rmse_pos"] / ref["rmse_pos"] - 1.0 if ref["rmse_pos"] else math.nan
                rows.append({"case": name, "tilt": tilt, "backend": backend, **row,
                             "rmse_rel_diff_vs_ipopt": rel})
                if not args.json:
                    t = "π/2" if tilt is None else f"{tilt:g}"
                    print(f"{name:38s} tilt {t:4s} {backend:10s} RMSE {row['rmse_pos']:.4f} m "
                          f"({rel:+.1%})  fallbacks {row['fallbacks']}  violations {row['violations']}"
                          f"  SQP steps {row['sqp_steps']}  QPs/step {row['qps_per_step']:.2f}"
                          f"  max tilt {row['max_tilt_rad']:.2f}", flush=True)
    if args.json:
        print(json.dumps({"rows": rows}, allow_nan=False, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
