"""A declared motor fault: the one definition the controller, the simulation and the stub share."""

from __future__ import annotations

import math
from dataclasses import dataclass

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.params import check_fault


@dataclass(frozen=True)
class MotorFault:
    """A declared motor fault: from mission time ``t_s`` on, rotor ``rotor`` (1..4, numbering of
    (3)) keeps ``fraction`` (0..1) of its Ω_max.

    The field names are those of the run summary's ``motor_faults`` entries and of
    ``--motor-fault T:ROTOR:FRACTION``.
    """

    t_s: float
    rotor: int
    fraction: float

    def __post_init__(self) -> None:
        if not (isinstance(self.t_s, (int, float)) and math.isfinite(self.t_s) and self.t_s >= 0.0):
            raise ParamsError("motor fault t_s", self.t_s, "a finite time >= 0 s (mission time)")
        check_fault(self.rotor, self.fraction)
