"""Declared and detected rotor faults as limits, and what the contracted bounds give up."""

from __future__ import annotations

import pytest

from nmpc_offboard.intervals.rotor_faults import (
    MotorFault,
    describe_consequences,
    fault_consequences,
    faulted_params,
)
from nmpc_offboard.params import VehicleParams

P = VehicleParams(omega_min_rad_s=(50.0,) * 4)


def test_declared_then_detected_limits_combine_and_a_ceiling_never_raises_a_bound():
    p = faulted_params(P, [MotorFault(1.0, 2, 0.5)], {2: 300.0, 4: 280.0, 1: 0.0})
    assert p.omega_max_rad_s == (0.0, 200.0, 400.0, 280.0)  # rotor 2: the declared 200 stays
    assert p.omega_min_rad_s == (0.0, 50.0, 50.0, 50.0)  # Ω_min follows a dead rotor down
    assert faulted_params(P) is P


def test_a_70_percent_rotor_gives_up_nothing_at_hover_but_half_the_climb_authority():
    c = fault_consequences(VehicleParams().with_fault(1, 0.7))
    assert c == {"given_up": [], "thrust_to_weight": pytest.approx(1.539, abs=1e-3),
                 "thrust_to_weight_yaw_free": pytest.approx(2.34, abs=1e-3)}
    ok = fault_consequences(VehicleParams())
    assert ok["thrust_to_weight"] == ok["thrust_to_weight_yaw_free"] == pytest.approx(3.14, abs=0.01)


def test_a_rotor_below_hover_speed_gives_up_yaw():
    c = fault_consequences(VehicleParams().with_fault(3, 0.5))
    assert c["given_up"] == ["yaw"] and c["thrust_to_weight"] < 1.0 < c["thrust_to_weight_yaw_free"]
    assert describe_consequences(c).startswith("given up at hover: yaw; climb authority 0.79 × weight")


@pytest.mark.parametrize(("t_s", "rotor", "fraction", "field"), [
    (-1.0, 1, 0.5, "t_s"), (float("nan"), 1, 0.5, "t_s"), (1.0, 5, 0.5, "rotor"), (1.0, 2, 1.5, "fraction"),
])
def test_a_motor_fault_names_the_field_it_cannot_take(t_s, rotor, fraction, field):
    with pytest.raises(ValueError, match=field):
        MotorFault(t_s, rotor, fraction)
