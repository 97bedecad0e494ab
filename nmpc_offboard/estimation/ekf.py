"""The state estimator: an EKF over the 12 states (5a).

The process model is the nominal dynamics (2) (:func:`nmpc_offboard.model.continuous_dynamics`)
driven by the applied virtual inputs ũ — or, behind the vehicle's own rate loop, (2)'s
translation under the commanded thrust with a first-order body-rate response
(``EstimatorConfig.inner_loop``, :func:`nmpc_offboard.estimation.process.inner_loop_dynamics`) —
integrated by RK4 over each interval between measurements; its Jacobian comes from CasADi, as
one Function of (x, ũ, dt) built once per vehicle and inner loop. Measurements arrive in the
paper's frames (ENU world, Euler angles and Euler rates; the bridge converts MAVLink with
:mod:`nmpc_offboard.frames`) and carry the vehicle's timestamps in seconds. The Kalman algebra
(filterpy's ``ExtendedKalmanFilter``'s, written for this filter's structure) is
:class:`~nmpc_offboard.estimation.kalman.ModelEkf`; this module is the policy a flying filter
needs around it: the input history, initialisation from the first measurements,
re-initialisation after a gap or a vehicle reboot, when to predict, when to undo an update and
when to recover. Its parts live in modules of their own, under :mod:`nmpc_offboard.estimation`:
what a measurement is and how its values are checked (``measurement``), the checks before the
filter sees one (``screening``), the gated update and the recovery (``gating``), the health
verdict the control loop respects (``health``), the prediction through the input history
(``process``).

Not thread-safe: one owner (the offboard loop) calls it. Numeric only: no sockets, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.estimation.config import (
    Estimate,
    EstimatorConfig,
    Health,
    UpdateResult,
    UpdateStatus,
)
from nmpc_offboard.estimation.gating import GatedUpdate
from nmpc_offboard.estimation.health import HealthMonitor
from nmpc_offboard.estimation.kalman import ModelEkf
from nmpc_offboard.estimation.measurement import (
    KINDS,
    REQUIRED,
    SELECTIONS,
    InitialisationWindow,
    Measurement,
    Rejection,
    attitude_measurement,
    carried_forward,
    covariance_matrix,
    finite,
    finite_vector,
    position_measurement,
    reduced_measurement,
    vector,
    velocity_measurement,
    zero_counters,
)
from nmpc_offboard.estimation.process import (
    TIME_EPS_S,
    InputHistory,
    ProcessNoise,
    process_model,
    process_model_function,
    propagate,
)
from nmpc_offboard.estimation.screening import CLOCK_WENT_BACK, TimeOrder, screen_values
from nmpc_offboard.model import NX, hover_state
from nmpc_offboard.params import VehicleParams

__all__ = [
    "KINDS",
    "Estimate",
    "Estimator",
    "EstimatorConfig",
    "Health",
    "UpdateResult",
    "UpdateStatus",
    "process_model_function",
]


# Counter keys per (kind, status) and per rejection status, built once: the f-strings cost
# more than the counting.
_COUNTER_KEY = {(kind, status): f"{kind}.{status.value}" for kind in KINDS for status in UpdateStatus}
_REJECTED_KEY = {status: f"rejected.{status.value}" for status in UpdateStatus if status.rejected}


class Estimator:
    """EKF of the quadcopter state (5a) from telemetry in the paper's frames.

    Usage per control period: ``update_*`` as telemetry arrives (any order of kinds, each kind in
    time order), ``predict_to(t_control)`` for the NMPC's x̂, then ``set_input(ũ)`` with the
    command sent. Until an attitude and a position measurement (a velocity and ψ̇ under (20))
    have arrived within ``init_window_s`` the filter is not initialised: ``state`` is NaN and it
    is unhealthy. The ``healthy`` property judges at the latest time the estimator was told
    about; the loop should use the health of :meth:`predict_to` (or :meth:`health_at`), which
    also sees telemetry that stopped.
    """

    def __init__(self, params: VehicleParams | None = None,
                 config: EstimatorConfig | None = None) -> None:
        self._params = params if params is not None else VehicleParams()
        self._config = config if config is not None else EstimatorConfig()
        cfg = self._config
        self._model = process_model(self._params, cfg.rk4_substeps, cfg.inner_loop,
                                    cfg.rate_time_constant_s, cfg.attitude_gains_per_s)
        self._ekf = ModelEkf(self._model.step)
        self._ekf.prepare(SELECTIONS[self._config.measurements])
        self._process_noise = ProcessNoise(self._config.angular_accel_var_rad2_s4,
                                           self._config.linear_accel_var_m2_s4)
        self._update = GatedUpdate(self._ekf, self._config)
        self._health = HealthMonitor(self._config)
        self._order = TimeOrder(self._config)
        self._counters = zero_counters()
        self._inputs = InputHistory(self._model.hover_input)
        self._prior = np.array(self._config.initial_state) if self._config.initial_state else hover_state()
        self._restart_clock(count=False)

    # ---- public state ---------------------------------------------------------------------
    @property
    def config(self) -> EstimatorConfig:
        return self._config

    @property
    def initialised(self) -> bool:
        return self._initialised

    @property
    def time_s(self) -> float | None:
        """The filter's time (vehicle clock, s): that of the last fused measurement."""
        return self._t_s

    @property
    def state(self) -> np.ndarray:
        """x̂ (5a) at :attr:`time_s`; NaN before initialisation."""
        return self._ekf.x.copy() if self._initialised else np.full(NX, np.nan)

    @property
    def covariance(self) -> np.ndarray:
        return self._ekf.P.copy() if self._initialised else np.full((NX, NX), np.nan)

    @property
    def covariance_diagonal(self) -> np.ndarray:
        return np.diag(self._ekf.P).copy() if self._initialised else np.full(NX, np.nan)

    @property
    def counters(self) -> dict[str, int]:
        """Per kind and status (``"position.duplicate"``), per rejection reason
        (``"rejected.jump"``), and events (initialisations, recoveries, clock resets...)."""
        return dict(self._counters)

    @property
    def healthy(self) -> bool:
        return self.health_at(self._now_s).healthy

    @property
    def health_reason(self) -> str:
        return self.health_at(self._now_s).reason

    # ---- inputs and resets ------------------------------------------------------------------
    def set_input(self, u_tilde: Sequence[float], t_s: float | None = None,
                  timing_std_s: float = 0.0) -> None:
        """Record the applied input ũ (the virtual inputs (9), or what the model of
        ``config.inner_loop`` takes), held from ``t_s`` (default: the latest time the estimator
        knows, i.e. the control instant of the last :meth:`predict_to`).

        Times before the filter time are clamped to it: the past is not re-filtered.
        ``timing_std_s`` is the uncertainty of ``t_s`` (a command over a link with jitter): when
        the prediction crosses the change, the covariance grows by that of the state error an
        error δt in the switching time causes, (f(x, ũ_new) − f(x, ũ_old))·δt.
        """
        u = finite_vector("u_tilde", u_tilde, self._model.nu)
        if t_s is not None and not finite(t_s):
            raise ParamsError("t_s", t_s, "a finite time in seconds (vehicle clock)")
        if not finite(timing_std_s) or timing_std_s < 0.0:
            raise ParamsError("timing_std_s", timing_std_s, "a finite number >= 0 (s)")
        t_from = t_s if t_s is not None else self._now_s
        t_from = -math.inf if t_from is None else float(t_from)
        if self._t_s is not None:
            t_from = max(t_from, self._t_s)
        self._inputs.set(u, t_from, timing_std_s)
        self._prune_inputs()

    def reset(self, x0: Sequence[float] | None = None, P0: np.ndarray | None = None,
              t_s: float | None = None) -> None:
        """Restart the filter: from ``x0``/``P0`` (P0 a 12×12 covariance or 12 variances;
        default ``initial_std``²) at ``t_s`` (default: the next measurement's time), or, with no
        ``x0``, uninitialised, to be initialised again from the next measurements.

        Counters are kept: they describe the whole run.
        """
        if x0 is None:
            self._restart_clock(count=False)
            return
        x = finite_vector("x0", x0, NX)
        P = covariance_matrix("P0", P0, np.square(self._config.initial_std))
        if t_s is not None and not finite(t_s):
            raise ParamsError("t_s", t_s, "a finite time in seconds (vehicle clock)")
        self._restart_clock(count=False)  # only once everything is valid
        self._ekf.x, self._ekf.P = x.copy(), P
        self._t_s = None if t_s is None else float(t_s)
        self._now_s = self._t_s
        self._mark_initialised(t_s, self._required())

    # ---- measurements -------------------------------------------------------------------------
    def update_attitude(self, t_s: float, angles_rad: Sequence[float],
                        euler_rates_rad_s: Sequence[float] | None = None,
                        std_rad: float | Sequence[float] | None = None,
                        rate_std_rad_s: float | Sequence[float] | None = None) -> UpdateResult:
        """Fuse (φ, θ, ψ) and optionally the Euler rates (φ̇, θ̇, ψ̇) at vehicle time ``t_s``.

        ψ may be wrapped (telemetry gives (−π, π]); it is unwrapped against the estimate
        (erratum 9). Under (20) only ψ̇ is used.
        """
        angles = vector(angles_rad, 3)
        rates = None if euler_rates_rad_s is None else vector(euler_rates_rad_s, 3)
        early = self._screen("attitude", t_s, angles, rates)
        if early is not None:
            return early
        return self._take("attitude", t_s, attitude_measurement(self._config, t_s, angles, rates,
                                                                std_rad, rate_std_rad_s))

    def update_position(self, t_s: float, position_enu_m: Sequence[float],
                        std_m: float | Sequence[float] | None = None) -> UpdateResult:
        """Fuse the position (x, y, z) ENU. Ignored (and counted) under (20)."""
        p = vector(position_enu_m, 3)
        early = self._screen("position", t_s, p)
        if early is not None:
            return early
        return self._take("position", t_s, position_measurement(self._config, t_s, p, std_m))

    def update_velocity(self, t_s: float, velocity_enu_m_s: Sequence[float],
                        std_m_s: float | Sequence[float] | None = None) -> UpdateResult:
        """Fuse the velocity (ẋ, ẏ, ż) ENU."""
        v = vector(velocity_enu_m_s, 3)
        early = self._screen("velocity", t_s, v)
        if early is not None:
            return early
        return self._take("velocity", t_s, velocity_measurement(self._config, t_s, v, std_m_s))

    def update_reduced(self, t_s: float, y: Sequence[float],
                       std: float | Sequence[float] | None = None) -> UpdateResult:
        """Fuse the paper's measurement (20), y = [ẋ, ẏ, ż, ψ̇], in either measurement set."""
        yv = vector(y, 4)
        early = self._screen("reduced", t_s, yv)
        if early is not None:
            return early
        return self._take("reduced", t_s, reduced_measurement(self._config, t_s, yv, std))

    def _take(self, kind: str, t_s: float, built: Measurement | Rejection) -> UpdateResult:
        """Fuse a screened measurement, or count why it is not fused."""
        if isinstance(built, Measurement):
            return self._ingest(built)
        return self._finish(kind, t_s, built[0], detail=built[1])

    # ---- prediction for the control step ----------------------------------------------------
    def predict_to(self, t_s: float, commit: bool = False) -> Estimate:
        """x̂ at vehicle time ``t_s`` (the control instant), predicted from the last measurement
        with the recorded inputs, at most ``max_prediction_s`` ahead.

        By default the filter itself is not advanced, so measurements stamped slightly before
        ``t_s`` that arrive later are still fused; ``commit=True`` advances it.
        """
        if not finite(t_s):
            raise ParamsError("t_s", t_s, "a finite time in seconds (vehicle clock)")
        t_s = float(t_s)
        self._now_s = t_s if self._now_s is None else max(self._now_s, t_s)
        health = self.health_at(t_s)
        if not self._initialised:
            return Estimate(t_s, np.full(NX, np.nan), np.full(NX, np.nan), health.healthy, health.reason)
        self._counters["predictions"] += 1
        start = t_s if self._t_s is None else self._t_s
        target = min(max(t_s, start), start + self._config.max_prediction_s)
        saved = self._snapshot()
        self._propagate(target)
        ekf = self._ekf
        est = Estimate(t_s, ekf.x.copy(), ekf.P.diagonal().copy(), health.healthy, health.reason,
                       target - start)
        if not commit:
            self._restore(saved)
        return est

    # ---- health -----------------------------------------------------------------------------
    def health_at(self, t_s: float | None) -> Health:
        """Whether x̂ may be flown on at vehicle time ``t_s``, with the first reason if not (the
        reasons and their order: :mod:`nmpc_offboard.estimation.health`)."""
        waiting_for = None if self._initialised else self._window.missing()
        return self._health.verdict(t_s, self._ekf.P, waiting_for)

    # ---- internals: screening and bookkeeping -------------------------------------------------
    def _screen(self, kind: str, t_s: float, *values: np.ndarray | None) -> UpdateResult | None:
        """The checks of :mod:`nmpc_offboard.estimation.screening`, before anything changes; a
        vehicle clock that went back (a reboot) restarts the filter and lets the measurement on."""
        rejection = screen_values(t_s, values)
        if rejection is None:
            rejection = self._order.check(kind, float(t_s), self._t_s)
            if rejection is CLOCK_WENT_BACK:
                self._restart_clock(count=True)
                return None
        return None if rejection is None else self._finish(kind, t_s, rejection[0], detail=rejection[1])

    def _carry_forward(self, m: Measurement) -> Measurement:
        """A late measurement as it would read at the filter time (see :func:`carried_forward`)."""
        self._counters["late_carried_forward"] += 1
        xdot = self._model.derivative(self._ekf.x, self._inputs.at(self._t_s)[0])
        return carried_forward(m, self._t_s, np.asarray(xdot, dtype=float), self._ekf.P, self._config)

    def _finish(self, kind: str, t_s: float, status: UpdateStatus, nis: float | None = None,
                dof: int = 0, detail: str = "") -> UpdateResult:
        counters = self._counters
        counters[_COUNTER_KEY[kind, status]] += 1
        rejected_key = _REJECTED_KEY.get(status)
        if rejected_key is not None:
            counters["rejected"] += 1
            counters[rejected_key] += 1
        if t_s.__class__ is not float or not math.isfinite(t_s):  # a caller's value, unscreened
            t_s = float(t_s) if finite(t_s) else math.nan
        return UpdateResult._unchecked(kind, t_s, status, nis, dof, detail)

    def _ingest(self, m: Measurement) -> UpdateResult:
        # Times count only from here, once every check passed (see TimeOrder.accept).
        self._order.accept(m.kind, m.t_s)
        self._now_s = m.t_s if self._now_s is None else max(self._now_s, m.t_s)
        if self._initialised and self._t_s is not None and m.t_s - self._t_s > self._config.max_gap_s:
            self._counters["gap_reinitialisations"] += 1
            self._begin_initialisation(keep_prior=True)
        if not self._initialised:
            return self._collect(m)
        if self._t_s is None:  # reset to a state without a time: it holds at the first measurement
            self._t_s = m.t_s
        if m.t_s < self._t_s - TIME_EPS_S:
            m = self._carry_forward(m)
        return self._fuse(m)

    def _required(self) -> tuple[str, ...]:
        return REQUIRED[self._config.measurements]

    # ---- internals: initialisation ------------------------------------------------------------
    def _restart_clock(self, count: bool) -> None:
        """Forget everything tied to the vehicle clock (start, reset, or a vehicle reboot)."""
        if count:
            self._counters["clock_resets"] += 1
        self._begin_initialisation(keep_prior=getattr(self, "_initialised", False))
        self._t_s: float | None = None
        self._now_s: float | None = None
        self._order.restart()
        self._inputs.restart()

    def _begin_initialisation(self, keep_prior: bool) -> None:
        if keep_prior and getattr(self, "_initialised", False):
            self._prior = self._ekf.x.copy()
        self._initialised = False
        self._window = InitialisationWindow(self._required(), self._config.init_window_s)
        self._health.restart()

    def _collect(self, m: Measurement) -> UpdateResult:
        """Hold a measurement until the required groups are present, then initialise from them."""
        self._t_s = m.t_s if self._t_s is None else max(self._t_s, m.t_s)
        if self._window.add(m, self._t_s):
            self._ekf.x, self._ekf.P = self._window.initial_state(self._prior, self._config.initial_std)
            self._mark_initialised(self._t_s, tuple(self._window.pending))
            self._window.pending = {}
        return self._finish(m.kind, m.t_s, UpdateStatus.COLLECTED)

    def _mark_initialised(self, t_s: float | None, groups: Sequence[str]) -> None:
        self._initialised = True
        self._counters["initialisations"] += 1
        self._health.initialised(t_s, groups)
        self._prune_inputs()

    # ---- internals: prediction and update -----------------------------------------------------
    def _propagate(self, t_to: float) -> None:
        """Advance x̂ and P to ``t_to`` through the input history, steps ≤ ``max_step_s``."""
        if self._t_s == t_to:
            return  # the other measurements of a sample: nothing to predict
        if self._t_s is not None:
            propagate(self._ekf, self._inputs, self._process_noise, self._model.derivative,
                      self._t_s, t_to, self._config.max_step_s)
        self._t_s = t_to if self._t_s is None else max(self._t_s, t_to)

    def _prune_inputs(self) -> None:
        if self._t_s is not None:
            self._inputs.prune(self._t_s)

    def _snapshot(self) -> tuple[np.ndarray, np.ndarray, float | None]:
        """x̂, P and the filter time, to undo a prediction or a gated update. References, not
        copies: :class:`ModelEkf` replaces its ``x`` and ``P`` with new arrays on every
        prediction and update and never writes into them, and neither does this class (the
        recovery writes into a copy), so the arrays held here stay as they were."""
        return self._ekf.x, self._ekf.P, self._t_s

    def _restore(self, saved: tuple[np.ndarray, np.ndarray, float | None]) -> None:
        self._ekf.x, self._ekf.P, self._t_s = saved

    def _fuse(self, m: Measurement) -> UpdateResult:
        """Predict to the measurement, gate it, update; a gated measurement leaves no trace."""
        saved = self._snapshot()
        self._propagate(m.t_s)
        sel = self._update.selection(m.idx)
        kind, t_s, dof = m.kind, m.t_s, sel.dof
        verdict, nis = self._update.apply(m, sel)
        status = UpdateStatus.FUSED
        if verdict is None:
            self._health.fused(kind, t_s, sel.groups, nis, dof)
        else:
            self._restore(saved)
            if not self._health.rejected(kind):
                return self._finish(kind, t_s, verdict, nis, dof, m.detail)
            self._propagate(t_s)  # again: the snapshot undid it
            self._update.recover(m, sel)
            self._counters["recoveries"] += 1
            status, nis = UpdateStatus.RECOVERED, None
            self._health.recovered(kind, t_s, sel.groups)
        self._prune_inputs()
        return self._finish(kind, t_s, status, nis, dof, m.detail)
