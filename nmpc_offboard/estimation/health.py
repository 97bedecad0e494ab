"""The estimator's health verdict: whether x̂ may be flown on and, if not, the first reason.

Kept apart from the filter (:mod:`nmpc_offboard.estimation.ekf`) because the verdict is
bookkeeping over the filter's events, not Kalman algebra: the filter tells a
:class:`HealthMonitor` when it restarts, initialises, fuses, rejects or recovers a measurement,
and asks it for a verdict at a vehicle time with its covariance. The reasons, in the order in
which the first one found wins (the more specific diagnosis first):

1. not initialised, with the groups the initialisation still waits for;
2. diverging: one kind rejected ``max_consecutive_rejections`` times in a row (rejected
   measurements also age their groups, so this comes before their age);
3. a required group not fused since a reset that gave no time, or fused longer ago than
   ``max_measurement_age_s``;
4. the covariance not finite, not symmetric, not positive semi-definite, or its trace over the
   bounded states above ``max_covariance_trace``
   (:func:`~nmpc_offboard.estimation.kalman.covariance_problem`);
5. innovations inconsistent: the running mean of NIS/dof above ``max_mean_nis``;
6. settling: fewer than ``settle_updates`` fusions since the (re)initialisation or a recovery.

Numeric only: no sockets, no clock; times are the vehicle's clock in seconds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from nmpc_offboard.estimation.config import EstimatorConfig, Health
from nmpc_offboard.estimation.kalman import covariance_problem
from nmpc_offboard.estimation.measurement import KINDS, REQUIRED, UNOBSERVABLE_PAPER20
from nmpc_offboard.model import NX

__all__ = ["HealthMonitor"]

_HEALTHY = Health(True)  # immutable: one instance serves every healthy verdict


class HealthMonitor:
    """The evidence behind the health verdict of one filter, updated as the filter is told.

    Parameters
    ----------
    config : the filter's settings: the health limits, the settling count, the NIS window and
        the measurement set (which groups must stay fresh, which states the trace bound covers).

    Notes
    -----
    Not thread-safe, like the filter that owns it. Starts as after :meth:`restart`.
    """

    def __init__(self, config: EstimatorConfig) -> None:
        self._config = config
        self._required = REQUIRED[config.measurements]
        # Under (20) the unobservable states grow without bound by design (erratum 10).
        self._bounded = [i for i in range(NX) if not (config.paper20 and i in UNOBSERVABLE_PAPER20)]
        self._cov_check: tuple[bytes, str] = (b"", "")
        self.restart()

    def restart(self) -> None:
        """Forget the evidence: the filter starts initialising again (construction, reset, a
        gap in the measurements or a vehicle clock restart), so nothing before counts."""
        self._anchor_s: float | None = None
        self._last_fused: dict[str, float] = {}
        self._consecutive: dict[str, int] = dict.fromkeys(KINDS, 0)
        self._mean_nis = 1.0
        self._settle_left = self._config.settle_updates

    def initialised(self, t_s: float | None, groups: Sequence[str]) -> None:
        """The filter has a first state, measured at ``t_s`` for the state ``groups``.

        Parameters
        ----------
        t_s : vehicle time of the first state (s); None for a reset that gave no time, which
            leaves the groups unfused until the first measurement is fused.
        groups : the state groups that first state measured: they count as fused at ``t_s``.
        """
        self._anchor_s = t_s
        self._last_fused = {} if t_s is None else dict.fromkeys(groups, float(t_s))

    def fused(self, kind: str, t_s: float, groups: Sequence[str], nis: float, dof: int) -> None:
        """A ``kind`` measurement at ``t_s`` passed the gates and refreshed ``groups``.

        Parameters
        ----------
        kind, t_s : the measurement's kind and vehicle time (s).
        groups : the state groups it measured.
        nis, dof : its normalised innovation squared and degrees of freedom, which move the
            running mean of NIS/dof by 1/``nis_window`` of the difference.
        """
        self._mean_nis += (nis / dof - self._mean_nis) / self._config.nis_window
        self._refreshed(kind, t_s, groups)

    def rejected(self, kind: str) -> bool:
        """A ``kind`` measurement failed a gate; True once the run of them in a row is longer
        than ``max_consecutive_rejections``: the filter, not the telemetry, is wrong and must
        recover (then report :meth:`recovered`)."""
        self._consecutive[kind] += 1
        return self._consecutive[kind] > self._config.max_consecutive_rejections

    def recovered(self, kind: str, t_s: float, groups: Sequence[str]) -> None:
        """The filter forgot what it believed about ``groups`` and fused a ``kind`` measurement
        at ``t_s`` into them: the innovation statistics start over, and the settling count with
        them (the recovering update itself does not count towards it)."""
        self._mean_nis = 1.0
        self._settle_left = self._config.settle_updates + 1
        self._refreshed(kind, t_s, groups)

    def _refreshed(self, kind: str, t_s: float, groups: Sequence[str]) -> None:
        """What every update that reached the filter proves: the run of rejections of its kind
        is over, and its groups are fresh at ``t_s``."""
        self._consecutive[kind] = 0
        if self._anchor_s is None:
            self._anchor_s = t_s
        last_fused = self._last_fused
        for group in groups:
            last_fused[group] = t_s
        if self._settle_left > 0:
            self._settle_left -= 1

    def verdict(self, t_s: float | None, P: np.ndarray, waiting_for: Sequence[str] | None) -> Health:
        """Whether x̂ may be flown on at vehicle time ``t_s``, with the first reason if not.

        Parameters
        ----------
        t_s : vehicle time the estimate is for (s); None skips the age check (no time known).
        P : the filter's covariance (12×12), never written into.
        waiting_for : None once the filter is initialised; before that, the required groups
            the initialisation still waits for.

        Returns
        -------
        Health
            Healthy, or unhealthy with the first reason in the order of the module docstring.
        """
        if waiting_for is not None:
            return Health(False, f"not initialised: waiting for {', '.join(waiting_for) or 'data'}")
        cfg = self._config
        for kind, n in self._consecutive.items():
            if n >= cfg.max_consecutive_rejections:
                return Health(False, f"diverging: {n} {kind} measurements rejected in a row")
        for group in self._required:
            last = self._last_fused.get(group, self._anchor_s)
            if last is None:
                return Health(False, "no measurement fused since the reset")
            if t_s is not None and t_s - last > cfg.max_measurement_age_s:
                return Health(False, f"no {group} measurement fused for {t_s - last:.2f} s")
        problem = self._covariance_problem(P)
        if problem:
            return Health(False, problem)
        if self._mean_nis > cfg.max_mean_nis:
            return Health(False, f"innovations inconsistent: mean NIS/dof {self._mean_nis:.1f} "
                                 f"> {cfg.max_mean_nis}")
        if self._settle_left > 0:
            return Health(False, f"settling: {self._settle_left} more updates after (re)initialisation")
        return _HEALTHY

    def _covariance_problem(self, P: np.ndarray) -> str:
        """What is wrong with P ("" if nothing); cached on P's bytes, as the loop asks every
        control step and the eigenvalue check dominates the cost."""
        key = P.tobytes()
        if self._cov_check[0] != key:
            self._cov_check = (key, covariance_problem(P, self._bounded, self._config.max_covariance_trace))
        return self._cov_check[1]
