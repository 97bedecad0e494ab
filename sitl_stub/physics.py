"""The simulated world: (19) integrated with RK4 at ≥ 500 Hz, plus ground, wind, faults, noise.

Pure numerics: time comes in as integer microseconds, randomness from the generators handed in.
Per step, in order: scheduled impulses and motor faults take effect; the commanded rotor speeds
go through the optional first-order motor lag and the (possibly faulted) per-rotor limits; the
process noise ω of (19a-c) is resampled every ``noise_period_s`` (zero-order hold); the gust
evolves as a Gauss–Markov process; then one RK4 step of ``model.continuous_dynamics`` with
everything held over the step.

Fast path: :meth:`Physics.advance` runs several steps with the command held. It does
the per-step bookkeeping above in Python (same order, same random draws) and integrates all
the steps in ONE call of a CasADi function built from ``model.continuous_dynamics`` and
``model.rk4_step`` (no second copy of (19)): the same RK4 steps, ~10× cheaper than the NumPy
path for scalars. The chunk is accepted only if the vehicle stayed clear of the ground (every
state before a step above ``GROUND_EPS_M``, none below z = 0), where the per-step path takes no
ground branch; otherwise it is redone step by step from the recorded inputs. Results equal the
step-by-step path to round-off (``tests/sitl_stub/test_physics.py`` compares them).

Ground contact (a simplification of landing gear): the ground is z = 0. A vehicle on the ground
whose vertical thrust cannot lift its weight rests there (velocities, rates, roll and pitch zero,
heading kept). A vehicle that reaches z < 0 is put back on the ground; its vertical speed at
that moment is kept as :attr:`Physics.touchdown_speed_m_s`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from nmpc_offboard.model import (
    DPHI,
    DPSI,
    DTHETA,
    DX,
    DY,
    DZ,
    NX,
    PHI,
    THETA,
    Z,
    continuous_dynamics,
    hover_state,
    rk4_step,
    virtual_inputs,
)
from nmpc_offboard.params import VehicleParams
from sitl_stub.config import PhysicsConfig

US_PER_S = 1_000_000
GROUND_EPS_M = 1e-9
CHUNK_CALLS = [0]  # chunks integrated in one call (for tests and benchmarks)


@dataclass(frozen=True)
class _Coefficients:
    """The derived values of :class:`VehicleParams` that (19) and (3) read, computed once.

    ``VehicleParams`` derives them in properties on every access (so they can never go stale);
    the integrator reads them ~40 times per step, so it hands the model this frozen snapshot
    instead (same attribute names; rebuilt whenever the true parameters change, e.g. a fault).
    """

    a1: float
    a2: float
    a3: float
    a4: float
    a5: float
    b1: float
    b2: float
    b3: float
    mass_kg: float
    gravity_m_s2: float
    mixer: np.ndarray
    omega_r_coefficients: tuple[float, float, float, float]

    @classmethod
    def of(cls, p: VehicleParams) -> _Coefficients:
        return cls(p.a1, p.a2, p.a3, p.a4, p.a5, p.b1, p.b2, p.b3, p.mass_kg, p.gravity_m_s2, p.mixer,
                   p.omega_r_coefficients)


@dataclass(frozen=True)
class Disturbance:
    """The uncertainty acting right now: process noise ω (rad/s²) and air velocity (ENU m/s)."""

    omega_rad_s2: np.ndarray
    wind_enu_m_s: np.ndarray

    def as_list(self) -> list[float]:
        return [*map(float, self.omega_rad_s2), *map(float, self.wind_enu_m_s)]


class Physics:
    """State (5a) of the true vehicle and its integrator.

    ``fast=False`` makes :meth:`advance` step by step through the NumPy path (the reference the
    fast path is tested against).
    """

    def __init__(self, config: PhysicsConfig, rng: np.random.Generator, fast: bool = True):
        self.config = config
        self.fast = bool(fast)
        self._dt_us = config.physics_dt_us  # derived in a property: read several times per step
        self.nominal_params = config.params
        self.params: VehicleParams = config.params  # true, possibly faulted
        self._rng = rng
        self.t_us = 0
        self.x = hover_state(config.initial_position_enu_m, config.initial_yaw_rad)
        self._omega_lo, self._omega_hi = self.params.omega_min, self.params.omega_max
        self._coef = _Coefficients.of(self.params)
        self._chunks: dict[int, _ChunkIntegrator] = {}  # by length, for the current params
        self.omega_rad_s = np.zeros(4)
        self.omega_cmd_rad_s = np.zeros(4)
        self._friction = np.asarray(config.friction, dtype=float)
        self._noise_std = math.sqrt(config.noise_variance)
        self._noise = np.zeros(3)
        self._next_noise_us = 0
        self._gust = np.zeros(3)
        self._wind = np.asarray(config.wind_enu_m_s, dtype=float)
        self._pending_impulses = sorted(config.impulses, key=lambda e: e.time_s)
        self._pending_faults = sorted(config.motor_faults, key=lambda e: e.t_s)
        self.on_ground = bool(self.x[Z] <= GROUND_EPS_M)
        self.touchdown_speed_m_s: float | None = None
        self.events: list[str] = []  # human-readable notes (impulses, faults) for STATUSTEXT

    @property
    def dt_us(self) -> int:
        return self._dt_us

    @property
    def t_s(self) -> float:
        return self.t_us / US_PER_S

    @property
    def disturbance(self) -> Disturbance:
        return Disturbance(self._noise.copy(), self._wind + self._gust)

    def command(self, omega_rad_s: np.ndarray) -> None:
        """Hold these rotor speeds (rad/s) until the next command (clipped to the limits)."""
        w = np.asarray(omega_rad_s, dtype=float)
        if w.shape != (4,) or not np.all(np.isfinite(w)):
            return
        self.omega_cmd_rad_s = _clip(w, self._omega_lo, self._omega_hi)

    @property
    def next_event_us(self) -> int | None:
        """Sim time (µs, rounded up to a step start) of the next scheduled impulse or fault."""
        times = ([self._pending_impulses[0].time_s] if self._pending_impulses else []) + \
            ([self._pending_faults[0].t_s] if self._pending_faults else [])
        if not times:
            return None
        first_us = min(times) * US_PER_S
        return math.ceil(first_us / self.dt_us) * self.dt_us  # applied at the first step start >= it

    def step(self) -> None:
        """Advance one physics step of ``dt_us``."""
        dt_s = self.dt_us / US_PER_S
        self._apply_scheduled()
        self._update_rotors(dt_s)
        self._update_noise()
        self._update_gust(dt_s)
        self._integrate(self.omega_rad_s, self._noise, self._wind + self._gust, dt_s)
        self.t_us += self.dt_us

    def advance(self, n: int) -> None:
        """``n`` physics steps with the command held: the same as ``n`` calls of :meth:`step`."""
        while n > 0:
            if not self.fast:
                for _ in range(n):
                    self.step()
                return
            m = min(n, self.steps_before_event())
            self._advance_chunk(m)
            n -= m

    def steps_before_event(self) -> int:
        """Steps from now (≥ 1) whose starts, after the first, come before the next scheduled
        event: a chunk that long applies an event, if any, in its first step only."""
        nxt = self.next_event_us
        if nxt is None or nxt <= self.t_us:
            return 1 << 30 if nxt is None else 1
        return max(1, -(-(nxt - self.t_us) // self.dt_us))

    def _advance_chunk(self, m: int) -> None:
        """``m`` steps, no scheduled event after the first: bookkeeping per step, one integration."""
        dt_s = self.dt_us / US_PER_S
        self._apply_scheduled()  # only the first step start can have one (see advance)
        x0 = self.x.copy()
        t0_us, on_ground0 = self.t_us, self.on_ground
        chunk = self._chunks.get(m)
        if chunk is None:
            chunk = self._chunks[m] = _ChunkIntegrator(_chunk_function(self.params, dt_s, m))
        inputs = chunk.inputs
        inputs[4:7, :] = self._friction[:, None]
        if self.config.motor_time_constant_s <= 0.0 and self.config.gust_sigma_m_s <= 0.0:
            # Rotor speeds and air velocity held: only the noise can change, at its period.
            self._update_rotors(dt_s)
            inputs[0:4, :] = self.omega_rad_s[:, None]
            inputs[10:13, :] = (self._wind + self._gust)[:, None]
            k = 0
            while k < m:
                self._update_noise()
                k_next = m
                if self._noise_std > 0.0:  # the next resampling step start
                    k_next = min(m, k + max(1, -(-(self._next_noise_us - self.t_us) // self.dt_us)))
                inputs[7:10, k:k_next] = self._noise[:, None]
                self.t_us += (k_next - k) * self.dt_us
                k = k_next
        else:
            for k in range(m):
                self._update_rotors(dt_s)
                self._update_noise()
                self._update_gust(dt_s)
                inputs[0:4, k] = self.omega_rad_s
                inputs[7:10, k] = self._noise
                inputs[10:13, k] = self._wind + self._gust
                self.t_us += self.dt_us
        traj = chunk.run(x0)
        CHUNK_CALLS[0] += 1
        if x0[Z] > GROUND_EPS_M and np.all(traj[Z, :-1] > GROUND_EPS_M) and traj[Z, -1] >= 0.0:
            self.x = traj[:, -1].copy()
            self.on_ground = False
            return
        # Near the ground: step by step from the recorded inputs (the random draws are made).
        self.x, self.on_ground = x0, on_ground0
        for k in range(m):
            self._integrate(inputs[0:4, k].copy(), inputs[7:10, k].copy(), inputs[10:13, k].copy(),
                            dt_s)
        self.t_us = t0_us + m * self.dt_us

    def _integrate(self, omega_rad_s: np.ndarray, noise: np.ndarray, wind: np.ndarray,
                   dt_s: float) -> None:
        """One RK4 step of (19) with ground contact, NumPy path (see the module docstring)."""
        coef: Any = self._coef  # duck-types VehicleParams for the model (see _Coefficients)
        u = virtual_inputs(omega_rad_s, coef)
        if self._resting(u):
            self._rest()
            return

        def f(x: np.ndarray, uu: np.ndarray) -> np.ndarray:
            return continuous_dynamics(x, uu, coef, self._friction, noise, wind)

        self.x = rk4_step(f, self.x, u, dt_s)
        self.on_ground = False
        if self.x[Z] < 0.0:
            self.touchdown_speed_m_s = float(-self.x[DZ])
            self._rest()

    def acceleration_enu_m_s2(self) -> np.ndarray:
        """The true linear acceleration now (zero while resting on the ground)."""
        if self.on_ground:
            return np.zeros(3)
        u = virtual_inputs(self.omega_rad_s, self.params)
        xdot = continuous_dynamics(self.x, u, self.params, self._friction, self._noise,
                                   self._wind + self._gust)
        return np.array([xdot[DX], xdot[DY], xdot[DZ]])

    # ---- internals -------------------------------------------------------------------------
    def _apply_scheduled(self) -> None:
        while self._pending_impulses and self._pending_impulses[0].time_s * US_PER_S <= self.t_us:
            imp = self._pending_impulses.pop(0)
            self.x[imp.index] += imp.magnitude  # on the ground, _resting() decides if it lifts
            self.events.append(f"disturbance {imp.state} {imp.magnitude:+g} at t={self.t_s:.2f}s")
        while self._pending_faults and self._pending_faults[0].t_s * US_PER_S <= self.t_us:
            fault = self._pending_faults.pop(0)
            self.params = self.params.with_fault(fault.rotor, fault.fraction)
            self._omega_lo, self._omega_hi = self.params.omega_min, self.params.omega_max
            self._coef = _Coefficients.of(self.params)
            self._chunks.clear()
            self.omega_cmd_rad_s = _clip(self.omega_cmd_rad_s, self._omega_lo, self._omega_hi)
            self.events.append(f"motor {fault.rotor} fault: {fault.fraction:.0%} of max speed")

    def _update_rotors(self, dt_s: float) -> None:
        tau = self.config.motor_time_constant_s
        cmd = self.omega_cmd_rad_s
        if tau <= 0.0:
            self.omega_rad_s = cmd.copy()
        else:
            w = self.omega_rad_s + (cmd - self.omega_rad_s) * (1.0 - math.exp(-dt_s / tau))
            self.omega_rad_s = _clip(w, self._omega_lo, self._omega_hi)

    def _update_noise(self) -> None:
        if self._noise_std <= 0.0 or self.t_us < self._next_noise_us:
            return
        self._noise = self._rng.normal(0.0, self._noise_std, size=3)
        self._next_noise_us = self.t_us + round(self.config.noise_period_s * US_PER_S)

    def _update_gust(self, dt_s: float) -> None:
        sigma = self.config.gust_sigma_m_s
        if sigma <= 0.0:
            return
        a = math.exp(-dt_s / self.config.gust_time_constant_s)
        self._gust = a * self._gust + sigma * math.sqrt(1.0 - a * a) * self._rng.normal(size=3)

    def _resting(self, u: np.ndarray) -> bool:
        """On the ground and unable to lift off (the ground carries the rest of the weight)."""
        if self.x[Z] > GROUND_EPS_M or self.x[DZ] > 0.0:
            return False
        p = self.params
        lift = math.cos(self.x[PHI]) * math.cos(self.x[THETA]) * u[0] / p.mass_kg
        return lift <= p.gravity_m_s2

    def _rest(self) -> None:
        for i in (PHI, DPHI, THETA, DTHETA, DPSI, Z, DZ, DX, DY):
            self.x[i] = 0.0
        self.on_ground = True


@lru_cache(maxsize=32)
def _chunk_function(params: VehicleParams, dt_s: float, steps: int) -> ca.Function:
    """``F(x0[12], inputs[13×steps]) -> states[12×steps]``: ``steps`` RK4 steps of (19).

    Built from ``model.continuous_dynamics`` and ``model.rk4_step`` on CasADi SX symbols (one
    definition of (19)); the steps are chained with ``mapaccum`` and expanded into one SX
    function. One column of inputs per step: [Ω1..Ω4, K_a (3), ω (3), wind (3)].
    """
    x = ca.SX.sym("x", NX)
    p = ca.SX.sym("p", 13)
    omega, ka, w, wind = p[0:4], p[4:7], p[7:10], p[10:13]
    x_next = rk4_step(lambda xx, uu: continuous_dynamics(xx, uu, params, ka, w, wind),
                      x, virtual_inputs(omega, params), dt_s)
    step = ca.Function("stub_rk4_step", [x, p], [x_next])
    xs = ca.SX.sym("x0", NX)
    ps = ca.SX.sym("inputs", 13, steps)
    states = step.mapaccum("stub_rk4_chunk", steps)(xs, ps)
    return ca.Function("stub_rk4_chunk", [xs, ps], [states]).expand()


class _ChunkIntegrator:
    """Evaluates a :func:`_chunk_function` on NumPy arrays bound in place (one per Physics).

    CasADi's buffer API reads :attr:`inputs` and writes :attr:`states` directly, without the
    DM conversions of a plain call (which cost more than the arithmetic here).
    """

    def __init__(self, function: ca.Function):
        steps = function.size2_in(1)
        self._x0 = np.zeros(NX)
        self._p = np.zeros(13 * steps)
        self._out = np.zeros(NX * steps)
        self.inputs = self._p.reshape(steps, 13).T  # column k = step k (column-major, as CasADi)
        self.states = self._out.reshape(steps, NX).T  # column k = the state after step k
        self._buffer, self._evaluate = function.buffer()
        self._buffer.set_arg(0, memoryview(self._x0))
        self._buffer.set_arg(1, memoryview(self._p))
        self._buffer.set_res(0, memoryview(self._out))

    def run(self, x0: np.ndarray) -> np.ndarray:
        """The states after each step (12 × steps), from ``x0`` with the current inputs."""
        self._x0[:] = x0
        self._evaluate()
        return self.states


def _clip(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """np.clip without its overhead (this runs several times per physics step)."""
    return np.minimum(np.maximum(v, lo), hi)
