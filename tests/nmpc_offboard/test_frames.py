"""Frame conversions: round trips and known values (DESIGN.md §2)."""

import math

import numpy as np
import pytest

from nmpc_offboard.frames import (
    attitude_from_ned,
    body_rates_from_euler_rates,
    enu_to_ned,
    euler_rates_from_body_rates,
    euler_zyx_from_rotation,
    flu_to_frd,
    frd_to_flu,
    quaternion_wxyz_from_rotation,
    quaternions_wxyz_from_euler_zyx,
    rotation_enu_flu_to_ned_frd,
    rotation_from_euler_zyx,
    rotation_from_quaternion_wxyz,
    rotation_ned_frd_to_enu_flu,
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


def _random_attitudes(n: int, seed: int = 0) -> np.ndarray:
    """(roll, pitch, yaw) rows, uniform, with some pitches at and near ±π/2."""
    rng = np.random.default_rng(seed)
    e = rng.uniform([-math.pi, -math.pi / 2, -math.pi], [math.pi, math.pi / 2, math.pi], size=(n, 3))
    e[::25, 1] = rng.choice([-1.0, 1.0], size=len(e[::25])) * (math.pi / 2 - rng.choice(
        [0.0, 1e-12, 1e-8, 1e-5, 1e-3], size=len(e[::25])))
    return e


def test_hand_written_rotations_match_scipy_rotation():
    """Twin check: the written-out conversions (no scipy on the hot path) against Rotation."""
    from scipy.spatial.transform import Rotation

    for roll, pitch, yaw in _random_attitudes(2000):
        R = rotation_from_euler_zyx(roll, pitch, yaw)
        ref = Rotation.from_euler("ZYX", [yaw, pitch, roll])
        np.testing.assert_allclose(R, ref.as_matrix(), atol=1e-14)
        q = quaternion_wxyz_from_rotation(R)
        x, y, z, w = ref.as_quat()
        q_ref = np.array([w, x, y, z]) * (1.0 if w >= 0 else -1.0)
        assert q[0] >= 0.0 and abs(np.linalg.norm(q) - 1.0) < 1e-14
        if q[0] > 1e-9:  # at w = 0, q and −q are both valid
            np.testing.assert_allclose(q, q_ref, atol=1e-14)
        np.testing.assert_allclose(rotation_from_quaternion_wxyz(q), R, atol=1e-14)
        back = euler_zyx_from_rotation(R)
        # Near ±π/2 only ψ ∓ φ is defined: compare the attitudes, not the angles.
        np.testing.assert_allclose(rotation_from_euler_zyx(*back), R, atol=1e-7)
        if abs(abs(pitch) - math.pi / 2) > 1e-4:
            ys, ps, rs = ref.as_euler("ZYX")
            np.testing.assert_allclose(back, [rs, ps, ys], atol=1e-9)
            np.testing.assert_allclose(back, [roll, pitch, yaw], atol=1e-9)


def test_vectorised_quaternions_match_the_scalar_conversion():
    """The logs' path quaternions (one call for N states) against rotation → Shepperd."""
    angles = _random_attitudes(2000)
    q = quaternions_wxyz_from_euler_zyx(angles)
    assert q.shape == (2000, 4) and np.all(q[:, 0] >= 0.0)
    for a, qa in zip(angles, q, strict=True):
        ref = quaternion_wxyz_from_rotation(rotation_from_euler_zyx(*a))
        if ref[0] > 1e-9:  # at w = 0, q and −q are both valid
            np.testing.assert_allclose(qa, ref, atol=1e-14)
    assert quaternions_wxyz_from_euler_zyx(np.zeros(3)).tolist() == [[1.0, 0.0, 0.0, 0.0]]


def test_attitude_from_ned_equals_the_composed_conversions():
    """The written-out telemetry conversion against quaternion → R → paper frames → ZYX."""
    rng = np.random.default_rng(3)
    for roll, pitch, yaw in _random_attitudes(2000):
        R_ned_frd = rotation_enu_flu_to_ned_frd(rotation_from_euler_zyx(roll, pitch, yaw))
        q = quaternion_wxyz_from_rotation(R_ned_frd) * rng.uniform(0.5, 2.0)  # not unit: normalised
        rates = rng.normal(size=3)
        y_ref = rng.uniform(-10.0, 10.0)
        R = rotation_ned_frd_to_enu_flu(rotation_from_quaternion_wxyz(q))
        r, p, y = euler_zyx_from_rotation(R)
        try:
            expected_rates = euler_rates_from_body_rates(r, p, frd_to_flu(rates))
        except ValueError:
            with pytest.raises(ValueError):
                attitude_from_ned(q, rates, y_ref)
            continue
        angles, got_rates = attitude_from_ned(q, rates, y_ref)
        np.testing.assert_allclose(angles, [r, p, unwrap_to(y, y_ref)], atol=1e-12)
        np.testing.assert_allclose(got_rates, expected_rates, rtol=1e-9, atol=1e-9)
    for bad in ([0.0, 0.0, 0.0, 0.0], [float("nan"), 0.0, 0.0, 1.0], [1.0, 0.0, 0.0]):
        with pytest.raises(ValueError):
            attitude_from_ned(bad, None)


def test_euler_of_a_gimbal_locked_attitude_puts_the_heading_in_yaw():
    R = rotation_from_euler_zyx(0.0, math.pi / 2, 0.7)
    roll, pitch, yaw = euler_zyx_from_rotation(R)
    assert roll == 0.0 and pitch == pytest.approx(math.pi / 2) and yaw == pytest.approx(0.7)
