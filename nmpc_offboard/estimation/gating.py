"""One measurement update of the EKF behind its gates, and the recovery that forces one in.

Kept apart from the filter's policy (:mod:`nmpc_offboard.estimation.ekf`: when to predict, when
to undo, when to recover, what health makes of it) because this is the algebra of one update at
the filter's current x̂ and P: the measured states' selection, heading unwrapped against x̂
(erratum 9), a position innovation longer than ``position_jump_gate_m`` refused outright (a
reset of the vehicle's own position estimate, whatever the covariance says), the χ² gate on the
normalised innovation squared, and, on divergence, the covariance of the measured states
replaced by the size of the innovation so that the measurement is believed.

Numeric only: no sockets, no clock.
"""

from __future__ import annotations

import math

import numpy as np

from nmpc_offboard.estimation.config import EstimatorConfig, UpdateStatus
from nmpc_offboard.estimation.kalman import ModelEkf, chi2_quantile
from nmpc_offboard.estimation.measurement import GROUP_OF_INDEX, WRAPPED, Measurement
from nmpc_offboard.frames import unwrap_to

__all__ = ["GatedUpdate", "Selection"]


class Selection:
    """Per state selection ``idx``: its columns as an index array, the wrapped angles in it
    (position in z, state index), the state groups it refreshes, its dof and its χ² gate."""

    __slots__ = ("columns", "dof", "gate", "groups", "wrapped")

    def __init__(self, idx: tuple[int, ...], gate: float) -> None:
        self.columns = np.array(idx, dtype=np.intp)
        self.dof = len(idx)
        self.gate = gate
        self.groups = tuple(dict.fromkeys(GROUP_OF_INDEX[i] for i in idx))
        self.wrapped = tuple((j, i) for j, i in enumerate(idx) if i in WRAPPED)


class GatedUpdate:
    """The gated update and the recovery, on the x̂ and P of one :class:`ModelEkf`.

    Parameters
    ----------
    ekf : the filter's state, read and replaced (never written into) by every call.
    config : the filter's settings: ``gate_probability`` (the χ² gates, one per dof) and
        ``position_jump_gate_m``.
    """

    def __init__(self, ekf: ModelEkf, config: EstimatorConfig) -> None:
        self._ekf = ekf
        self._gates = {dof: chi2_quantile(config.gate_probability, dof) for dof in range(1, 7)}
        self._jump_gate_m = config.position_jump_gate_m
        self._selections: dict[tuple[int, ...], Selection] = {}

    def selection(self, idx: tuple[int, ...]) -> Selection:
        """What an update of the states ``idx`` needs besides the values, made once per selection."""
        sel = self._selections.get(idx)
        if sel is None:
            sel = self._selections[idx] = Selection(idx, self._gates[len(idx)])
        return sel

    def apply(self, m: Measurement, sel: Selection) -> tuple[UpdateStatus | None, float | None]:
        """Gate ``m`` (of the states ``sel``) against x̂ and fuse it unless it is a jump.

        Returns
        -------
        verdict : UpdateStatus or None
            None when fused; ``JUMP`` (x̂ and P untouched) or ``INNOVATION_GATE`` (fused all
            the same: the caller undoes the update, e.g. from a snapshot of x̂ and P) when not.
        nis : float or None
            The normalised innovation squared, None for a jump (no update formed).
        """
        z = self._unwrapped(m, sel)
        if m.kind == "position" and self._jump_m(z, sel) > self._jump_gate_m:
            return UpdateStatus.JUMP, None
        nis = self._ekf.update_selected(m.idx, z, m.std * m.std)
        return (UpdateStatus.INNOVATION_GATE if nis > sel.gate else None), nis

    def recover(self, m: Measurement, sel: Selection) -> None:
        """Divergence: forget what the filter believed about the measured states (decorrelate
        them, variance of the innovation's size), then fuse ``m`` without a gate."""
        z = self._unwrapped(m, sel)
        innovation = z - self._ekf.x[sel.columns]
        P = self._ekf.P.copy()  # a snapshot may hold the old P: it is replaced, not written into
        for i, e, s in zip(m.idx, innovation, m.std, strict=True):
            P[i, :] = 0.0
            P[:, i] = 0.0
            P[i, i] = 4.0 * e * e + s * s
        self._ekf.P = P
        self._ekf.update_selected(m.idx, z, m.std * m.std)

    def _unwrapped(self, m: Measurement, sel: Selection) -> np.ndarray:
        """z with the wrapped angles unwrapped against x̂ (erratum 9: heading stays continuous);
        ``m.z`` itself when nothing wraps (it is never written into)."""
        if not sel.wrapped:
            return m.z
        x = self._ekf.x
        z = m.z.copy()
        for j, i in sel.wrapped:
            z[j] = unwrap_to(z[j], x[i])
        return z

    def _jump_m(self, z: np.ndarray, sel: Selection) -> float:
        innovation = z - self._ekf.x[sel.columns]
        return math.sqrt(float(innovation @ innovation))
