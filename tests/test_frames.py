"""Frame conversions: round trips and known values (DESIGN.md §2)."""

import math

import numpy as np
import pytest

from nmpc_offboard.frames import (
    attitude_from_ned,
    body_rates_from_euler_rates,
    enu_to_ned,
    euler_rates_from_body_rates,
    flu_to_frd,
    state_from_ned,
    state_to_ned,
    unwrap_to,
)
from nmpc_offboard.model import NX, PSI, THETA, hover_state


def test_known_vectors():
    assert enu_to_ned([1, 2, 3]) == pytest.approx([2, 1, -3])
    assert flu_to_frd([1, 2, 3]) == pytest.approx([1, -2, -3])


def test_heading_east_is_yaw_90_degrees_in_ned():
    t = state_to_ned(hover_state())
    assert t.euler_ned_rad == pytest.approx((0.0, 0.0, math.pi / 2))


def test_heading_north_is_yaw_zero_in_ned():
    t = state_to_ned(hover_state(yaw_rad=math.pi / 2))
    assert t.euler_ned_rad == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_nose_down_pitch_in_flu_is_negative_pitch_in_frd():
    x = hover_state()
    x[THETA] = 0.2  # positive pitch about FLU y (left) tilts the nose down, thrust toward +x
    roll, pitch, _ = state_to_ned(x).euler_ned_rad
    assert pitch == pytest.approx(-0.2)


def test_state_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = rng.normal(size=NX)
        x[[0, 2]] = rng.uniform(-1.4, 1.4, size=2)
        x[PSI] = rng.uniform(-20, 20)
        back = state_from_ned(state_to_ned(x), yaw_reference_rad=x[PSI] + 0.3)
        assert back == pytest.approx(x, abs=1e-9)


def test_euler_rate_matrix_inverts():
    rng = np.random.default_rng(1)
    for _ in range(100):
        phi, th = rng.uniform(-1.4, 1.4, size=2)
        rates = rng.normal(size=3)
        pqr = body_rates_from_euler_rates(phi, th, rates)
        assert euler_rates_from_body_rates(phi, th, pqr) == pytest.approx(rates, abs=1e-9)


def test_yaw_rate_in_flu_is_negative_r_in_frd():
    x = hover_state()
    x[5] = 0.5  # turning left (counter-clockwise seen from above)
    assert state_to_ned(x).body_rates_frd_rad_s == pytest.approx([0, 0, -0.5])


def test_unwrap_keeps_heading_continuous():
    assert unwrap_to(-3.1, 3.1) == pytest.approx(-3.1 + 2 * math.pi)
    assert unwrap_to(0.1, 4 * math.pi) == pytest.approx(4 * math.pi + 0.1)


def test_zero_quaternion_is_rejected():
    with pytest.raises(ValueError, match="quaternion"):
        attitude_from_ned([0, 0, 0, 0], None)
