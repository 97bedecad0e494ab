"""In-process closed loop of §5: a controller against the uncertain simulator model (19).

The plant integrates (19) with classical RK4 sub-steps of at most 2 ms, the rotor speeds held
between control steps (zero-order hold, as a motor controller would). The controller sees the
true state (no estimator here), the reference window of its horizon, and — when a motor fault
happens — the degraded rotor limits through its ``params`` argument.

Scenarios (§5): ``deterministic`` (the nominal model), ``resistant`` (friction
K_a^z = 4.36, K_a^x = K_a^y = 2.91 1/s, erratum 6), ``noisy`` (ω_1..3 ~ N(0, 0.05) on the
angular accelerations, erratum 7; one sample per control step, held over the step: white noise
re-drawn every 2 ms sub-step would average out and leave almost no trace) and ``disturbance``
(the deterministic plant with +0.5 m/s and −0.5 m/s impulses in ż at k = 80 and k = 120,
Figure 5). Every run is seeded and deterministic.

This module is numeric: no printing, no argv. Wall time is measured around each controller step
with an injectable clock (``time.perf_counter`` by default) because that is the statistic the
user asks for.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from nmpc_offboard.control.interface import Controller
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.faults import MotorFault
from nmpc_offboard.model import (
    DZ,
    NX,
    PHI,
    THETA,
    hover_state,
    rk4_step,
    uncertain_dynamics_function,
    virtual_inputs,
)
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import Reference
from nmpc_offboard.sim.result import SimulationResult, TimedFault

MAX_SUBSTEP_S = 0.002


@dataclass(frozen=True)
class Scenario:
    """Uncertainty of the simulator model (19) and the impulses of Figure 5.

    Attributes
    ----------
    name : scenario name.
    friction_per_s : K_a = (K_a^x, K_a^y, K_a^z), 1/s.
    noise_variance : variance of each ω_i of (19a-c), (rad/s²)².
    impulses : (k, Δż m/s) velocity kicks applied before the controller's step k.
    wind_enu_m_s : steady air velocity; with friction it is a constant force (not in §5).
    """

    name: str
    friction_per_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    noise_variance: float = 0.0
    impulses: tuple[tuple[int, float], ...] = ()
    wind_enu_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if len(self.friction_per_s) != 3 or not all(
                math.isfinite(v) and v >= 0.0 for v in self.friction_per_s):
            raise ParamsError("friction_per_s", self.friction_per_s, "three finite numbers >= 0")
        if not (math.isfinite(self.noise_variance) and self.noise_variance >= 0.0):
            raise ParamsError("noise_variance", self.noise_variance, "a finite number >= 0")
        if len(self.wind_enu_m_s) != 3 or not all(math.isfinite(v) for v in self.wind_enu_m_s):
            raise ParamsError("wind_enu_m_s", self.wind_enu_m_s, "three finite numbers (m/s)")
        for k, dv in self.impulses:
            if not (isinstance(k, int) and k >= 0 and math.isfinite(dv)):
                raise ParamsError("impulses", self.impulses, "pairs (step k >= 0, finite Δż)")

    @classmethod
    def from_name(cls, name: str) -> Scenario:
        """One of :data:`SCENARIOS` with the values of §5."""
        if name == "deterministic":
            return cls(name)
        if name == "resistant":
            return cls(name, friction_per_s=(2.91, 2.91, 4.36))
        if name == "noisy":
            return cls(name, noise_variance=0.05)
        if name == "disturbance":
            return cls(name, impulses=((80, 0.5), (120, -0.5)))
        raise ParamsError("scenario", name, f"one of {', '.join(SCENARIOS)}")


SCENARIOS: tuple[str, ...] = ("deterministic", "resistant", "noisy", "disturbance")


@functools.lru_cache(maxsize=8)
def plant_function(params: VehicleParams, ts_s: float, substeps: int) -> ca.Function:
    """``P(x, ũ, ka, ω, wind) -> (x_next, trajectory 12×substeps)``: (19) over one control
    step, inputs and disturbances held."""
    f = uncertain_dynamics_function(params)
    x0 = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", 5)
    ka = ca.SX.sym("ka", 3)
    w = ca.SX.sym("w", 3)
    wind = ca.SX.sym("wind", 3)
    h = ts_s / substeps
    x = x0
    samples = []
    for _ in range(substeps):
        x = rk4_step(lambda xx, uu: f(xx, uu, ka, w, wind), x, u, h)
        samples.append(x)
    return ca.Function("plant", [x0, u, ka, w, wind], [x, ca.horzcat(*samples)])


def run_closed_loop(
    controller: Controller,
    reference: Reference,
    scenario: Scenario | str,
    duration_s: float | None = None,
    seed: int = 0,
    params: VehicleParams | None = None,
    faults: Sequence[TimedFault] = (),
    ts_s: float = 0.1,
    progress: Callable[[int, int], None] | None = None,
    initial_state: np.ndarray | None = None,
    clock: Callable[[], float] = time.perf_counter,
    nominal: VehicleParams | None = None,
) -> SimulationResult:
    """Fly ``controller`` along ``reference`` against the plant (19) of ``scenario``.

    Parameters
    ----------
    duration_s : flight time (s); default the end of the reference.
    seed : seed of the process noise.
    params : the true vehicle (and the controller's nominal one); default VehicleParams().
    faults : (t_s, rotor, fraction): from t_s on, rotor keeps ``fraction`` of its Ω_max; the
        plant clips to it and the controller is told through ``params`` at that step.
    ts_s : control period; must match the controller's ``ts_s`` attribute if it has one.
    progress : called as ``progress(k, steps)`` after each step.
    initial_state : start state; default hover at the reference's first point and heading.
    clock : wall clock (s) for the step-time statistic.
    nominal : the vehicle the controller believes in, when it differs from the plant (a
        robustness study): a fault is then declared as this model with the fault's rotor
        limits, so the controller learns the degraded rotor but not the true mass or inertia.
        Default: the plant itself.

    The controller's ``horizon`` attribute (default 10) sizes the reference window; its optional
    ``state_bounds()`` method gives the untightened constraints (7) the violations are counted
    against (default: roll and pitch within ±π/2).
    """
    scen = Scenario.from_name(scenario) if isinstance(scenario, str) else scenario
    plant = VehicleParams() if params is None else params
    duration = _checked_duration(controller, reference, duration_s, ts_s)
    timed = _check_faults(faults)
    horizon = int(getattr(controller, "horizon", 10))
    steps = max(1, round(duration / ts_s))
    substeps = max(1, math.ceil(ts_s / MAX_SUBSTEP_S - 1e-9))
    step_plant = plant_function(plant, ts_s, substeps)
    state_lo, state_hi = controller_state_bounds(controller)
    rng = np.random.default_rng(seed)
    sigma = math.sqrt(scen.noise_variance)
    ka = np.asarray(scen.friction_per_s, dtype=float)
    wind = np.asarray(scen.wind_enu_m_s, dtype=float)
    impulses = dict(scen.impulses)

    x = _initial_state(reference, initial_state)
    controller.reset()
    rec = _Recorder(steps, substeps)
    pending = list(timed)
    believed = plant if nominal is None else nominal
    diverged = False
    for k in range(steps):
        t = k * ts_s
        plant, believed, declare = _faults_due(pending, t, plant, believed)
        if k in impulses:
            x[DZ] += impulses[k]
        window = reference.window(t, ts_s, horizon)
        t0 = clock()
        res = controller.step(t, x.copy(), window, declare)
        wall_ms = 1e3 * (clock() - t0)
        commanded = np.asarray(res.omega_rad_s, dtype=float).reshape(4)
        applied = np.clip(np.nan_to_num(commanded, nan=0.0), plant.omega_min, plant.omega_max)
        u = virtual_inputs(applied, plant)
        noise = sigma * rng.standard_normal(3) if sigma > 0.0 else np.zeros(3)
        x_next, traj = step_plant(x, u, ka, noise, wind)
        timing = (wall_ms, res.solve_ms, res.iterations, float(res.info.get("solver_cpu_ms", 0.0)))
        rec.add(k, t, x, window[0], applied, commanded, plant, u, timing, res.status.value,
                np.asarray(traj).T)
        x = np.asarray(x_next).reshape(NX)
        if progress is not None:
            progress(k + 1, steps)
        if not np.all(np.isfinite(x)):
            diverged = True
            break
    return rec.result(scen, getattr(controller, "name", type(controller).__name__), ts_s, seed,
                      state_lo, state_hi, tuple(timed), diverged, substeps)


def _checked_duration(controller: Controller, reference: Reference, duration_s: float | None,
                      ts_s: float) -> float:
    """The flight time, after checking the control period against the controller's."""
    if not (math.isfinite(ts_s) and ts_s > 0.0):
        raise ParamsError("ts_s", ts_s, "a finite number > 0")
    ctrl_ts = getattr(controller, "ts_s", None)
    if ctrl_ts is not None and abs(float(ctrl_ts) - ts_s) > 1e-12:
        raise ParamsError("ts_s", ts_s, f"must equal the controller's sampling time {ctrl_ts}")
    duration = reference.duration_s if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and duration > 0.0):
        raise ParamsError("duration_s", duration_s, "a finite number > 0 (s)")
    return duration


def _initial_state(reference: Reference, initial_state: np.ndarray | None) -> np.ndarray:
    """The given start state, or hover at the reference's first point and heading."""
    if initial_state is None:
        r0 = reference.sample([0.0])[0]
        return hover_state(r0[:3], r0[3])
    return np.asarray(initial_state, dtype=float).reshape(NX).copy()


def _faults_due(pending: list[TimedFault], t_s: float, plant: VehicleParams, believed: VehicleParams
                ) -> tuple[VehicleParams, VehicleParams, VehicleParams | None]:
    """Apply the faults due by ``t_s`` (taken off ``pending``) to the plant and to the vehicle
    the controller believes in: both from now on, and the parameters to declare to the
    controller at this step (None when nothing changed)."""
    declare = None
    while pending and pending[0][0] <= t_s + 1e-9:
        _, rotor, fraction = pending.pop(0)
        plant = plant.with_fault(rotor, fraction)
        believed = believed.with_fault(rotor, fraction)
        declare = believed
    return plant, believed, declare


class _Recorder:
    """Preallocated arrays of one run."""

    def __init__(self, steps: int, substeps: int):
        self.n = 0
        self.substeps = substeps
        self.t = np.zeros(steps)
        self.x = np.zeros((steps, NX))
        self.ref = np.zeros((steps, 4))
        self.omega = np.zeros((steps, 4))
        self.cmd = np.zeros((steps, 4))
        self.lo = np.zeros((steps, 4))
        self.hi = np.zeros((steps, 4))
        self.u = np.zeros((steps, 5))
        self.ms = np.zeros(steps)
        self.reported = np.zeros(steps)
        self.iterations = np.zeros(steps, dtype=int)
        self.cpu = np.zeros(steps)
        self.status: list[str] = []
        self.fine = np.zeros((steps * substeps, NX))

    def add(self, k: int, t: float, x: np.ndarray, ref: np.ndarray, omega: np.ndarray,
            cmd: np.ndarray, plant: VehicleParams, u: np.ndarray,
            timing: tuple[float, float, int, float], status: str, traj: np.ndarray) -> None:
        self.t[k], self.x[k], self.ref[k], self.omega[k], self.cmd[k] = t, x, ref, omega, cmd
        self.lo[k], self.hi[k], self.u[k] = plant.omega_min, plant.omega_max, u
        self.ms[k], self.reported[k], self.iterations[k], self.cpu[k] = timing
        self.status.append(status)
        self.fine[k * self.substeps:(k + 1) * self.substeps] = traj
        self.n = k + 1

    def result(self, scen: Scenario, name: str, ts_s: float, seed: int, lo: np.ndarray,
               hi: np.ndarray, faults: tuple[TimedFault, ...], diverged: bool, substeps: int
               ) -> SimulationResult:
        n = self.n
        fine_n = n * substeps
        return SimulationResult(
            scenario=scen.name, controller=name, ts_s=ts_s, seed=seed, t=self.t[:n],
            x=self.x[:n], reference=self.ref[:n], omega=self.omega[:n],
            omega_commanded=self.cmd[:n], omega_min=self.lo[:n], omega_max=self.hi[:n],
            u_tilde=self.u[:n], solve_ms=self.ms[:n], status=self.status[:n],
            reported_ms=self.reported[:n], iterations=self.iterations[:n],
            solver_cpu_ms=self.cpu[:n],
            fine_t=(np.arange(fine_n) + 1) * (ts_s / substeps), fine_x=self.fine[:fine_n],
            state_lo=lo, state_hi=hi, impulses=scen.impulses, faults=faults, diverged=diverged,
        )


def _check_faults(faults: Sequence[TimedFault]) -> list[TimedFault]:
    """The faults validated (as :class:`MotorFault`), in time order."""
    checked = [MotorFault(*item) for item in faults]
    return sorted(((float(f.t_s), int(f.rotor), float(f.fraction)) for f in checked), key=lambda f: f[0])


def controller_state_bounds(controller: Controller) -> tuple[np.ndarray, np.ndarray]:
    """The state bounds (12,) lo/hi a controller flies with, to count violations against:
    its own ``state_bounds()`` if it has one, else (1a)-(1b) on roll and pitch."""
    getter = getattr(controller, "state_bounds", None)
    if callable(getter):
        lo, hi = getter()
        return np.asarray(lo, dtype=float).reshape(NX), np.asarray(hi, dtype=float).reshape(NX)
    lo, hi = np.full(NX, -np.inf), np.full(NX, np.inf)
    lo[[PHI, THETA]], hi[[PHI, THETA]] = -math.pi / 2, math.pi / 2
    return lo, hi


__all__ = ["SCENARIOS", "Scenario", "TimedFault", "plant_function",
           "run_closed_loop"]
