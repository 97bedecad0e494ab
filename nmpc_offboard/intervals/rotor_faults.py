"""Rotor faults, declared or detected, as the controller's limits and as a report of their cost.

Why a module: the offboard loop applies two kinds of fault (declared ``--motor-fault``, and
detected by :mod:`nmpc_offboard.estimation.motor_health`) to the same rotor limits, and reports for both
what the contracted bounds give up. Numeric only (codac is imported when a fault is reported).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from nmpc_offboard.faults import MotorFault
from nmpc_offboard.params import VehicleParams


def faulted_params(params: VehicleParams, declared: Sequence[MotorFault] = (),
                   ceilings_rad_s: Mapping[int, float] | None = None) -> VehicleParams:
    """``params`` with the declared faults applied (as :meth:`VehicleParams.with_fault`), then
    each detected rotor's Ω_max lowered to its ceiling (never raised; Ω_min follows it down if
    needed)."""
    for fault in declared:
        params = params.with_fault(fault.rotor, fault.fraction)
    if not ceilings_rad_s:
        return params
    hi, lo = list(params.omega_max_rad_s), list(params.omega_min_rad_s)
    for rotor, ceiling in ceilings_rad_s.items():
        hi[rotor - 1] = min(hi[rotor - 1], float(ceiling))
        lo[rotor - 1] = min(lo[rotor - 1], hi[rotor - 1])
    return params.replace(omega_max_rad_s=tuple(hi), omega_min_rad_s=tuple(lo))


def fault_consequences(params: VehicleParams) -> dict[str, Any]:
    """What degraded rotor bounds cost, from the contractor: the components given up at hover
    (``check_demand``: e.g. yaw with a rotor below the hover speed) and the torque-free thrust
    left as a multiple of the weight, holding yaw and giving it up (the climb authority)."""
    from nmpc_offboard.intervals.contractors import check_hover, max_torque_free_thrust_n

    weight_n = params.mass_kg * params.gravity_m_s2
    held, free = (max_torque_free_thrust_n(params, hold_yaw=h) / weight_n for h in (True, False))
    return {"given_up": list(check_hover(params).given_up), "thrust_to_weight": round(held, 3),
            "thrust_to_weight_yaw_free": round(free, 3)}


def describe_consequences(consequences: Mapping[str, Any]) -> str:
    """One line of :func:`fault_consequences` for the log."""
    given_up = ", ".join(consequences["given_up"]) or "nothing"
    return (f"given up at hover: {given_up}; climb authority {consequences['thrust_to_weight']:.2f} × "
            f"weight holding yaw, {consequences['thrust_to_weight_yaw_free']:.2f} × giving yaw up")
