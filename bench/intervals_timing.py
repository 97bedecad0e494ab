"""Time the lower level (allocation) and the Algorithm 1 contraction per call.

Run from the repository root: ``python bench/intervals_timing.py``. Prints medians over
repeated calls; results depend on machine load (shared cores give noisy numbers).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from nmpc_offboard.allocation import allocate
from nmpc_offboard.intervals.contractors import (
    contract_virtual_inputs,
    contractor_for,
    rotor_bounds_over_horizon,
)
from nmpc_offboard.params import VehicleParams


def _median_us(fn, n: int = 2000) -> float:
    samples = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples) * 1e6


def main() -> None:
    p = VehicleParams()
    failed = p.with_fault(1, 0.0)
    mg = p.hover_thrust_n
    rng = np.random.default_rng(0)
    feasible = p.mixer @ rng.uniform(150.0, 300.0, 4) ** 2
    print(f"allocate, feasible demand:         {_median_us(lambda: allocate(feasible, p)):8.1f} µs")
    print(f"allocate, yaw saturated (rotor 1): {_median_us(lambda: allocate([mg, 0, 0, 0], failed)):8.1f} µs")
    print("allocate, roll/pitch saturated:    "
          f"{_median_us(lambda: allocate([mg, 3.0, -3.0, 0.1], failed)):8.1f} µs")
    ctc = contractor_for(p)
    print("contract one step, forward:        "
          f"{_median_us(lambda: ctc.contract_step(p.omega_min, p.omega_max), 500):8.1f} µs")
    ulo, uhi = [4.0, -0.5, -0.5, -0.05, -np.inf], [8.0, 0.5, 0.5, 0.05, np.inf]
    print("contract one step, backward:       "
          f"{_median_us(lambda: ctc.contract_step(p.omega_min, p.omega_max, ulo, uhi), 500):8.1f} µs")
    lo, hi = rotor_bounds_over_horizon(p, 10, faults=[(4, 3, 0.75)])
    print("horizon 10, fault at step 4:       "
          f"{_median_us(lambda: contract_virtual_inputs(p, 10, lo, hi), 200):8.1f} µs")
    hi_all = rng.uniform(300.0, 400.0, (10, 4))
    print("horizon 10, every step different:  "
          f"{_median_us(lambda: contract_virtual_inputs(p, 10, lo, hi_all), 100):8.1f} µs")


if __name__ == "__main__":
    main()
