"""The 1 m step through the lossy, laggy link of ``tests/nmpc_offboard/offboard/test_link_faults.py``,
seed by seed.

The test flies one seed of the fault schedule (5 % loss both ways, 20 ± 10 ms latency) on the
virtual clock of ``tests/support/virtual_link.py`` (control computation takes no virtual time, so only
the link's effect is measured). This script flies several seeds per configuration (backend,
tilt limit) and prints per seed whether the flight stayed within bounds — the mission completed,
|φ|, |θ| < π/2 on the vehicle's true state, within 0.2 m of the step's end (the test's
criterion) — with the largest true tilt, the position RMSE against the reference (true state)
and the controller's fallback and hover counts.

Usage: ``python bench/lossy_seeds.py [--seeds 0-5] [--backend ipopt --backend rti-c]
[--tilt none --tilt 0.5] [--slew-weight 0.1 --slew-weight 1] [--json]``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from flight_logs.recorder import NullRecorder  # noqa: E402
from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig  # noqa: E402
from nmpc_offboard.model import PHI, THETA, X, Y, Z  # noqa: E402
from nmpc_offboard.reference import step_reference  # noqa: E402
from tests.support.virtual_link import LOSSY_LAGGY as LOSSY  # noqa: E402
from tests.support.virtual_link import P, fly_virtual  # noqa: E402

STEP_END = np.asarray(step_reference().window(1e6, 0.1, 0)[0][:3])  # where the step ends (x, y, z)

DURATION_S = 5.0
END_TOLERANCE_M = 0.2


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-", 1)
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def fly_seed(controller: Nmpc, seed: int) -> dict:
    """One flight of the step mission through the lossy link with schedule ``seed``."""
    reference = step_reference(duration_s=DURATION_S)
    controller.reset()
    f = fly_virtual(reference, DURATION_S, LOSSY, seed=seed, controller=controller, recorder=NullRecorder())
    s = f.summary
    xs = np.array([smp.x for smp in f.link.samples])
    max_tilt = float(np.max(np.abs(xs[:, [PHI, THETA]]))) if xs.size else math.nan
    end_err = float(np.linalg.norm(xs[-1, [X, Y, Z]] - STEP_END)) if xs.size else math.nan
    # The mission clock starts when OFFBOARD is seen: compare the truth from then on.
    start = next((smp.t_s for smp in f.link.samples if smp.mode.name == "OFFBOARD"), None)
    rmse = math.nan
    if start is not None:
        flown = [smp for smp in f.link.samples if start <= smp.t_s <= start + DURATION_S]
        t = np.array([smp.t_s - start for smp in flown])
        ref = reference.sample(t)
        pos = np.array([smp.x[[X, Y, Z]] for smp in flown])
        rmse = float(np.sqrt(np.mean(np.sum((pos - ref[:, :3]) ** 2, axis=1))))
    completed = s["exit_reason"] == "completed"
    ok = bool(completed and max_tilt < math.pi / 2 and end_err < END_TOLERANCE_M)
    return {"seed": seed, "within_bounds": ok, "exit_reason": s["exit_reason"],
            "max_tilt_rad": max_tilt, "rmse_pos_true_m": rmse, "end_error_m": end_err,
            "fallbacks": s.get("fallbacks"), "hover_steps": s.get("hover_steps"),
            "lost_datagrams": f.link.counts["lost"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-5", help="seeds of the fault schedule (default 0-5)")
    ap.add_argument("--backend", action="append", default=None, help="NMPC backend (repeatable)")
    ap.add_argument("--tilt", action="append", default=None,
                    help="tilt limit in rad, or 'none' for the paper's ±π/2 (repeatable)")
    ap.add_argument("--slew-weight", action="append", type=float, default=None,
                    help="λ_Δu of (12)/(14) (repeatable; default: 0.1, the paper's, and 1.0)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    backends = args.backend or ["ipopt", "rti-c"]
    tilts = [None if t == "none" else float(t) for t in (args.tilt or ["none", "0.5"])]
    rows = []
    for backend in backends:
        for tilt, slew in itertools.product(tilts, args.slew_weight or [0.1, 1.0]):
            config = NmpcConfig(backend=backend, max_tilt_rad=tilt, lambda_du=slew)
            controller = Nmpc(config, P)
            for seed in parse_seeds(args.seeds):
                row = {"backend": backend, "max_tilt": tilt, "slew_weight": slew,
                       **fly_seed(controller, seed)}
                rows.append(row)
                if not args.json:
                    print(f"{backend:8s} tilt={'π/2' if tilt is None else tilt!s:4s} "
                          f"λ_Δu={slew:<4g} seed {seed}: "
                          f"within bounds {'yes' if row['within_bounds'] else 'NO '}  "
                          f"max tilt {row['max_tilt_rad']:.2f} rad  RMSE {row['rmse_pos_true_m']:.3f} m  "
                          f"end {row['end_error_m']:.3f} m  {row['exit_reason']}, "
                          f"fallbacks {row['fallbacks']}, hover {row['hover_steps']}", flush=True)
    if args.json:
        print(json.dumps({"rows": rows}, allow_nan=False, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
