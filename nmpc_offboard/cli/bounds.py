"""``nmpc-offboard bounds``: the contracted virtual-input boxes of Algorithm 1.

Prints the per-step boxes of ũ = [U1..U4, Ω_r] for the rotor limits of the vehicle (optionally a
new Ω_max and degraded rotors), and whether hover is still feasible, as a table or as one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import TYPE_CHECKING, Any

from nmpc_offboard.cli import UsageError, add_params_option, parse_fault

if TYPE_CHECKING:
    from nmpc_offboard.params import VehicleParams

# The names of ũ (model.VIRTUAL_INPUT_NAMES) with their units, in that order.
_UNITS = {"U1": "N", "U2": "N", "U3": "N", "U4": "N·m", "Omega_r": "rad/s"}


def register(sub: Any) -> None:
    """Add ``bounds`` and its options to the subcommands."""
    p = sub.add_parser("bounds", help="contracted virtual-input bounds (Algorithm 1)",
                       description="Contract the virtual-input boxes of Algorithm 1 over the "
                       "horizon from the per-rotor speed bounds.")
    add_params_option(p)
    p.add_argument("--omega-max", metavar="W", type=str, default=None,
                   help="maximum rotor speed for all rotors, rad/s (> 0)")
    p.add_argument("--fault", metavar="ROTOR:FRACTION", action="append", default=[],
                   help="rotor 1..4 keeps FRACTION (0..1) of its Ω_max; repeatable")
    p.add_argument("--horizon", metavar="N", type=str, default="10",
                   help="prediction horizon H_p (steps, >= 1; default 10)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")


def _positive_float(text: str, option: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0.0):
        raise UsageError(f"{option} {text!r}: expected a finite number > 0")
    return v


def _horizon(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise UsageError(f"--horizon {text!r}: expected an integer >= 1") from None
    if n < 1:
        raise UsageError(f"--horizon {text!r}: expected an integer >= 1")
    return n


def _params(args: argparse.Namespace) -> VehicleParams:
    from nmpc_offboard.params import load_params

    params = load_params(args.params)
    if args.omega_max is not None:
        params = params.with_omega_max(_positive_float(args.omega_max, "--omega-max"))
    for text in args.fault:
        params = params.with_fault(*parse_fault(text))
    return params


def _finite(x: float) -> float | None:
    return float(x) + 0.0 if math.isfinite(x) else None  # + 0.0: no "-0.0" in the output


def bounds_report(params: VehicleParams, horizon: int) -> dict[str, Any]:
    """The JSON object of the command (boxes of the first step at top level)."""
    from nmpc_offboard.intervals.contractors import (  # numerics on demand: other commands need no codac
        check_hover,
        contract_virtual_inputs,
        contractor_for,
        rotor_bounds_over_horizon,
    )

    lo, hi = rotor_bounds_over_horizon(params, horizon)
    contractor_for(params)  # built once per vehicle; contract_ms times the contraction only
    boxes = contract_virtual_inputs(params, horizon, lo, hi, clock=time.perf_counter)
    hover = check_hover(params)
    steps = []
    for i in range(horizon):
        d = boxes.step_dict(i)
        steps.append({k: ([_finite(x) for x in v] if isinstance(v, list) else v)
                      for k, v in d.items()})
    out: dict[str, Any] = {name: steps[0][name] for name in _UNITS}
    out.update(
        rotor_max=[float(w) for w in params.omega_max],
        rotor_min=[float(w) for w in params.omega_min],
        horizon=horizon,
        contract_ms=round(float(boxes.contract_ms or 0.0), 4),
        hover={"feasible": hover.feasible, "given_up": list(hover.given_up),
               "achievable": [float(x) for x in hover.achievable_u14]},
        steps=steps,
    )
    return out


def _table(rep: dict[str, Any]) -> str:
    lines = [
        f"Virtual-input bounds (Algorithm 1), horizon {rep['horizon']}, "
        f"contracted in {rep['contract_ms']:.3f} ms",
        "rotor max [rad/s]: " + "  ".join(f"{w:.1f}" for w in rep["rotor_max"])
        + "   min: " + "  ".join(f"{w:.1f}" for w in rep["rotor_min"]),
        f"{'input':<9}{'unit':<7}{'lower':>14}{'upper':>14}",
    ]
    for name in _UNITS:
        lo, hi = rep[name]
        lines.append(f"{name:<9}{_UNITS[name]:<7}{_fmt(lo):>14}{_fmt(hi):>14}")
    same = all(s == rep["steps"][0] for s in rep["steps"])
    lines.append("identical for every step of the horizon" if same else
                 "steps differ: see --json for every step")
    hv = rep["hover"]
    lines.append("hover (U1 = mg, no torques): " + (
        "feasible" if hv["feasible"] else "infeasible, give up " + ", ".join(hv["given_up"])))
    return "\n".join(lines)


def _fmt(x: float | None) -> str:
    return "empty" if x is None else f"{x:.6g}"


def run(args: argparse.Namespace) -> int:
    """Print the contracted virtual-input boxes of Algorithm 1 (or one JSON object); exit code 0."""
    horizon = _horizon(args.horizon)
    params = _params(args)
    rep = bounds_report(params, horizon)
    if args.json:
        print(json.dumps(rep, allow_nan=False))
    else:
        print(_table(rep))
    return 0
