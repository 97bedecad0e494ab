"""Missions placed where the vehicle stands: the start frame's transform and the take-off."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.placement import TAKEOFF_MIN_HEIGHT_M, StartFrame, takeoff_duration_s, with_takeoff
from nmpc_offboard.reference import circle_reference, hover_reference, paper_mission


def test_a_mission_x_axis_points_along_the_initial_heading():
    # PX4's SIH boots facing north (ψ = +π/2 in ENU), away from its local origin
    frame = StartFrame((2.0, -1.0, 0.3), math.pi / 2)
    local = frame.to_local(np.array([[1.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.5]]))
    np.testing.assert_allclose(local[0], [2.0, 0.0, 1.3, math.pi / 2], atol=1e-12)  # 1 m ahead: north
    np.testing.assert_allclose(local[1], [1.0, -1.0, 0.3, math.pi / 2 + 0.5], atol=1e-12)  # left: west


def test_to_mission_inverts_to_local_on_random_rows():
    rng = np.random.default_rng(4)
    for _ in range(20):
        frame = StartFrame(tuple(rng.uniform(-5, 5, 3)), float(rng.uniform(-7, 7)))
        rows = rng.uniform(-3, 3, (6, 4))
        np.testing.assert_allclose(frame.to_mission(frame.to_local(rows)), rows, atol=1e-12)


def test_distances_and_turns_are_kept_by_the_placement():
    frame = StartFrame((0.5, 0.5, 0.0), 2.3)
    ref = paper_mission()
    t = np.linspace(0.0, ref.duration_s, 201)
    a, b = ref.sample(t), frame.place(ref).sample(t)
    np.testing.assert_allclose(np.linalg.norm(np.diff(b[:, :3], axis=0), axis=1),
                               np.linalg.norm(np.diff(a[:, :3], axis=0), axis=1), atol=1e-12)
    np.testing.assert_allclose(np.diff(b[:, 3]), np.diff(a[:, 3]), atol=1e-12)


def test_the_identity_frame_returns_the_reference_itself():
    ref = paper_mission()
    assert StartFrame().place(ref) is ref


def test_a_mission_that_starts_in_the_air_gets_a_smooth_climb_first():
    ref = hover_reference((0.0, 0.0, 1.0), 0.0, duration_s=5.0)
    flown = with_takeoff(ref, climb_speed_m_s=0.5, min_duration_s=0.5)
    climb = takeoff_duration_s([0.0, 0.0, 1.0], 0.5, 0.5)
    assert climb == pytest.approx(2.0) and flown.duration_s == pytest.approx(7.0)
    np.testing.assert_allclose(flown.sample([0.0])[0], [0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(flown.sample([climb])[0], [0.0, 0.0, 1.0, 0.0])
    np.testing.assert_allclose(flown.sample([climb + 3.0])[0], ref.sample([3.0])[0])
    z = flown.sample(np.linspace(0.0, climb, 101))[:, 2]
    assert np.all(np.diff(z) >= -1e-12)  # a climb, never a dip
    dz = np.gradient(z, climb / 100)
    assert abs(dz[0]) < 0.02 and abs(dz[-1]) < 0.02  # starts and ends at rest


def test_the_climb_goes_to_the_first_point_of_a_circle_not_straight_up():
    ref = circle_reference(radius_m=1.0, altitude_m=1.0)
    flown = with_takeoff(ref)
    first = ref.sample([0.0])[0]
    climb = flown.duration_s - ref.duration_s
    np.testing.assert_allclose(flown.sample([climb])[0], first, atol=1e-12)


def test_a_mission_that_takes_off_by_itself_is_unchanged():
    ref = paper_mission()
    assert ref.sample([0.0])[0][2] < TAKEOFF_MIN_HEIGHT_M
    assert with_takeoff(ref) is ref


@pytest.mark.parametrize("kwargs", [{"origin_enu_m": (0.0, math.nan, 0.0)}, {"origin_enu_m": (1.0, 2.0)},
                                    {"heading_rad": math.inf}])
def test_a_bad_start_frame_names_the_field(kwargs):
    with pytest.raises(ParamsError, match=next(iter(kwargs))):
        StartFrame(**kwargs)


def test_a_bad_climb_speed_names_the_field():
    with pytest.raises(ParamsError, match="climb_speed_m_s"):
        with_takeoff(hover_reference(), climb_speed_m_s=0.0)
