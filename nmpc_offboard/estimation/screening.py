"""The checks a measurement passes before the filter sees it: its values, then its time.

Kept apart from the filter (:mod:`nmpc_offboard.estimation.ekf`) because neither check needs
the filter's state beyond its time: the values must have the right shape and be finite, and the
time must be finite, not older than the filter (unless carried forward as late, see
``late_tolerance_s``) and not that of the last measurement of its kind. A run of
``clock_reset_after`` measurements older than the filter means the vehicle clock went back (a
reboot): the filter restarts instead of rejecting telemetry forever.

Nothing here changes when a check fails, and the time of a measurement is recorded only once
the filter accepts it (:meth:`TimeOrder.accept`). Numeric only: no sockets, no clock; times are
the vehicle's clock in seconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from nmpc_offboard.estimation.config import EstimatorConfig, UpdateStatus
from nmpc_offboard.estimation.measurement import Rejection, finite
from nmpc_offboard.estimation.process import TIME_EPS_S

__all__ = ["CLOCK_WENT_BACK", "TimeOrder", "screen_values"]

_WRONG_SHAPE: Rejection = (UpdateStatus.WRONG_SHAPE, "")
_NOT_FINITE: Rejection = (UpdateStatus.NOT_FINITE, "")
_DUPLICATE: Rejection = (UpdateStatus.DUPLICATE, "")
# Returned, as this very object, by TimeOrder.check when the vehicle clock went back: the
# caller restarts the filter and lets the measurement through.
CLOCK_WENT_BACK: Rejection = (UpdateStatus.OUT_OF_ORDER, "the vehicle clock went back")


def screen_values(t_s: object, values: Sequence[np.ndarray | None]) -> Rejection | None:
    """Why a measurement's time or values cannot be used, or None if they can.

    Parameters
    ----------
    t_s : the measurement's vehicle time as the caller gave it (s); anything but a finite
        number is rejected as not finite.
    values : the measurement's vectors, as :func:`~nmpc_offboard.estimation.measurement.vector`
        made them (empty when the shape is wrong); None for a part not given.

    Returns
    -------
    Rejection or None
        ``NOT_FINITE`` (with the time when it is the time) or ``WRONG_SHAPE``; None when all is
        usable.
    """
    if not finite(t_s):
        return (UpdateStatus.NOT_FINITE, f"t_s = {t_s!r}")
    for v in values:
        if v is not None and v.size == 0:
            return _WRONG_SHAPE
    for v in values:  # a few entries: Python's isfinite beats a NumPy reduction here
        if v is not None and not all(map(math.isfinite, v.tolist())):
            return _NOT_FINITE
    return None


class TimeOrder:
    """Per kind, the time of the last accepted measurement, and the run of measurements older
    than the filter: what the time checks remember between measurements.

    Parameters
    ----------
    config : the filter's settings: ``late_tolerance_s`` and ``clock_reset_after``.
    """

    def __init__(self, config: EstimatorConfig) -> None:
        self._late_tolerance_s = config.late_tolerance_s
        self._clock_reset_after = config.clock_reset_after
        self.restart()

    def restart(self) -> None:
        """Forget every time: the filter forgot the vehicle clock (start, reset, reboot)."""
        self._last_seen: dict[str, float] = {}
        self._out_of_order = 0

    def check(self, kind: str, t_s: float, filter_t_s: float | None) -> Rejection | None:
        """Whether a ``kind`` measurement at ``t_s`` is in time order, before anything changes.

        Parameters
        ----------
        kind : the measurement's kind.
        t_s : its vehicle time (s), finite (see :func:`screen_values`).
        filter_t_s : the filter's time (s), None before the first measurement after a restart.

        Returns
        -------
        Rejection or None
            ``OUT_OF_ORDER`` (with how much older than the filter) or ``DUPLICATE``; None when
            the measurement may go on; :data:`CLOCK_WENT_BACK` itself when this is the
            ``clock_reset_after``-th measurement in a row older than the filter: the times
            are forgotten and the caller restarts the filter.
        """
        older = filter_t_s is not None and t_s < filter_t_s - TIME_EPS_S
        if older and not self._late_ok(kind, t_s, filter_t_s):
            self._out_of_order += 1
            if self._out_of_order < self._clock_reset_after:
                return (UpdateStatus.OUT_OF_ORDER, f"{filter_t_s - t_s:.4f} s older than the filter")
            self.restart()
            return CLOCK_WENT_BACK
        self._out_of_order = 0
        last = self._last_seen.get(kind)
        if last is not None and abs(t_s - last) <= TIME_EPS_S:
            return _DUPLICATE
        return None

    def accept(self, kind: str, t_s: float) -> None:
        """Record the time of a ``kind`` measurement the filter takes. Only then: an implausible
        sample stamped ahead must not move the clock on (it would make the real ones look late)."""
        self._last_seen[kind] = t_s

    def _late_ok(self, kind: str, t_s: float, filter_t_s: float) -> bool:
        """A slightly late measurement may be carried forward (``late_tolerance_s``), if its own
        kind is still in time order."""
        last = self._last_seen.get(kind)
        return (filter_t_s - t_s <= self._late_tolerance_s
                and (last is None or t_s > last + TIME_EPS_S))
