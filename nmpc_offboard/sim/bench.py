"""The NMPC benchmark: every backend on the same missions, against converged IPOPT and the
paper-style baseline, in one process (DESIGN.md §8).

For each horizon H_p and backend, the closed loop of :mod:`nmpc_offboard.sim.closed_loop` flies the
default mission (the paper's) and an aggressive one (a fast figure-eight); the step time is the
wall time of each ``Nmpc.step`` (estimate in → rotor speeds out, allocation included), pooled
over the missions. The tracking bound is checked against IPOPT run to a tight tolerance at the
same horizon (``ipopt-converged``), the speed-up against CasADi Opti + IPOPT with a cold start
every step (``opti-cold``) at the baseline horizon.

A backend *qualifies* when its position RMSE is within 1 % of converged IPOPT's on the same
missions and it has zero bound violations (rotor and state); :func:`recommended_backend` picks
the fastest qualifying one by median step time.

This module runs long loops and reads the machine description; it does not print (the CLI
does), and time comes in through ``clock``.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from nmpc_offboard.control.ocp import BACKENDS, FLY_BACKEND, NmpcConfig
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.reference import Reference, fast_figure_eight_reference, paper_mission
from nmpc_offboard.sim.closed_loop import run_closed_loop
from nmpc_offboard.sim.result import SimulationResult

MISSIONS: dict[str, Callable[[], Reference]] = {
    "default": paper_mission,
    "aggressive": fast_figure_eight_reference,
}
DEFAULT_BACKENDS: tuple[str, ...] = ("ipopt", "rti", "rti-c", "rti-hpipm-c", "rti-dense-c",
                                     "fatrop")
DEFAULT_HORIZONS: tuple[int, ...] = (10, 100)
BASELINE_BACKEND = "opti-cold"
REFERENCE_BACKEND = "ipopt-converged"  # IPOPT to a tight tolerance: the tracking yardstick
REFERENCE_TOL = 1e-10
RMSE_BOUND = 0.01  # |RMSE / RMSE_converged − 1| allowed
# Dense condensing grows with H_p² in code size (and compile time): only short horizons.
MAX_DENSE_HORIZON = 20

Progress = Callable[[str], None]


@dataclass(frozen=True)
class BenchRow:
    """One backend at one horizon, pooled over the missions."""

    backend: str
    horizon: int
    step_ms: np.ndarray
    iterations_mean: float
    rmse_pos: float
    violations: int
    fallbacks: int
    build_s: float

    def percentile_ms(self, q: float) -> float:
        return float(np.percentile(self.step_ms, q))

    def as_dict(self) -> dict:
        return {"backend": self.backend, "horizon": self.horizon,
                "median_ms": self.percentile_ms(50), "p90_ms": self.percentile_ms(90),
                "p99_ms": self.percentile_ms(99), "max_ms": float(np.max(self.step_ms)),
                "iterations": self.iterations_mean, "rmse_pos": self.rmse_pos,
                "violations": self.violations, "fallbacks": self.fallbacks,
                "build_s": self.build_s}


@dataclass(frozen=True)
class BenchReport:
    """Everything one benchmark run measured."""

    machine: dict
    baseline: BenchRow
    references: dict[int, BenchRow]  # converged IPOPT per horizon
    rows: list[BenchRow]
    missions: tuple[str, ...]
    scenario: str

    def rel_diff(self, row: BenchRow) -> float:
        ref = self.references[row.horizon].rmse_pos
        return float(row.rmse_pos / ref - 1.0) if ref > 0 else float("inf")

    def qualifies(self, row: BenchRow) -> bool:
        return abs(self.rel_diff(row)) <= RMSE_BOUND and row.violations == 0 and row.fallbacks == 0

    def speedup(self, row: BenchRow) -> float:
        return self.baseline.percentile_ms(50) / row.percentile_ms(50)

    def to_json(self) -> dict:
        """The ``--json`` object of ``nmpc-offboard bench``."""
        default = FLY_BACKEND  # what flying uses by default
        base = self.baseline
        results = []
        for row in self.rows:
            d = row.as_dict()
            results.append({
                "backend": row.backend, "horizon": row.horizon, "median_ms": d["median_ms"],
                "p90_ms": d["p90_ms"], "p99_ms": d["p99_ms"], "max_ms": d["max_ms"],
                "iterations": d["iterations"], "rmse_pos": row.rmse_pos,
                "rmse_pos_rel_diff": self.rel_diff(row), "violations": row.violations,
                "speedup_vs_baseline": self.speedup(row), "qualifies": self.qualifies(row),
                "default": row.backend == default,
            })
        return {
            "machine": self.machine,
            "baseline": {"backend": base.backend, "horizon": base.horizon,
                         "median_ms": base.percentile_ms(50), "p99_ms": base.percentile_ms(99),
                         "rmse_pos": base.rmse_pos},
            "results": results,
        }


def machine_info() -> dict:
    """CPU model, cores, load, Python/CasADi/NumPy versions: what the figures depend on."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {"cpu": model, "cores": os.cpu_count(), "load_avg_1m": round(load[0], 2),
            "platform": platform.platform(), "python": platform.python_version(),
            "casadi": ca.__version__, "numpy": np.__version__}


def check_backends(backends: Sequence[str], horizons: Sequence[int]) -> None:
    """Reject unknown names and pairs that cannot be built (dense condensing at long H_p)."""
    for name in backends:
        if name not in BACKENDS:
            raise ParamsError("backend", name, f"one of {', '.join(BACKENDS)}")
    for h in horizons:
        if not isinstance(h, int) or h < 1:
            raise ParamsError("horizon", h, "an integer >= 1")


def run_backend(backend: str, horizon: int, missions: Sequence[str], scenario: str,
                duration_s: float | None, clock: Callable[[], float], tol: float | None = None,
                ) -> BenchRow:
    """Fly one backend at one horizon over the missions; step times pooled."""
    from nmpc_offboard.control.nmpc import Nmpc

    kwargs = {} if tol is None else {"tol": tol, "max_iter": 1000}
    config = NmpcConfig(horizon=horizon, backend=backend, **kwargs)
    start = clock()
    controller = Nmpc(config)
    build_s = clock() - start
    results: list[SimulationResult] = []
    for name in missions:
        results.append(run_closed_loop(controller, MISSIONS[name](), scenario,
                                       duration_s=duration_s, clock=clock))
    step_ms = np.concatenate([r.solve_ms for r in results])
    errors = np.concatenate([r.tracking_errors()[:, :3] for r in results])
    finite = np.all(np.isfinite(errors), axis=1)
    rmse = float(np.sqrt(np.mean(np.sum(errors[finite] ** 2, axis=1)))) if finite.any() else \
        float("inf")
    violations = sum(r.rotor_bound_violations() + r.state_bound_violations() for r in results)
    violations += sum(int(r.diverged) for r in results)
    fallbacks = sum(s in ("fallback_shifted", "fallback_hover") for r in results for s in r.status)
    iterations = float(np.mean(np.concatenate([r.iterations for r in results])))
    return BenchRow(backend, horizon, step_ms, iterations, rmse, int(violations), int(fallbacks),
                    build_s)


def run_bench(backends: Sequence[str] = DEFAULT_BACKENDS,
              horizons: Sequence[int] = DEFAULT_HORIZONS,
              missions: Sequence[str] = tuple(MISSIONS),
              scenario: str = "deterministic",
              duration_s: float | None = None,
              baseline_horizon: int = 10,
              progress: Progress | None = None,
              clock: Callable[[], float] = time.perf_counter) -> BenchReport:
    """Run the whole benchmark (see module docstring). ``duration_s`` shortens every mission."""
    check_backends(backends, horizons)
    for name in missions:
        if name not in MISSIONS:
            raise ParamsError("mission", name, f"one of {', '.join(MISSIONS)}")
    say = progress or (lambda _msg: None)
    machine = machine_info()
    say(f"baseline {BASELINE_BACKEND} at H_p={baseline_horizon}")
    baseline = run_backend(BASELINE_BACKEND, baseline_horizon, missions, scenario, duration_s,
                           clock)
    references: dict[int, BenchRow] = {}
    rows: list[BenchRow] = []
    for h in horizons:
        say(f"{REFERENCE_BACKEND} at H_p={h}")
        ref = run_backend("ipopt", h, missions, scenario, duration_s, clock, tol=REFERENCE_TOL)
        references[h] = BenchRow(REFERENCE_BACKEND, h, ref.step_ms, ref.iterations_mean,
                                 ref.rmse_pos, ref.violations, ref.fallbacks, ref.build_s)
        for name in backends:
            if name.startswith("rti-dense") and h > MAX_DENSE_HORIZON:
                say(f"skip {name} at H_p={h} (dense condensing is for H_p <= {MAX_DENSE_HORIZON})")
                continue
            say(f"{name} at H_p={h}")
            rows.append(run_backend(name, h, missions, scenario, duration_s, clock))
    return BenchReport(machine, baseline, references, rows, tuple(missions), scenario)


def recommended_backend(report: BenchReport, horizon: int | None = None) -> str | None:
    """The fastest backend (median step) that qualifies at ``horizon`` (default: the smallest
    horizon benchmarked) and also at every other benchmarked horizon it ran."""
    horizons = sorted(report.references)
    h = horizons[0] if horizon is None else horizon
    candidates = []
    for row in report.rows:
        if row.horizon != h:
            continue
        others = [r for r in report.rows if r.backend == row.backend]
        if all(report.qualifies(r) for r in others):
            candidates.append(row)
    if not candidates:
        return None
    return min(candidates, key=lambda r: r.percentile_ms(50)).backend
