"""Physics of the stub: integrator accuracy, ground contact, scenarios, disturbances, faults."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from nmpc_offboard.model import DX, DZ, PHI, STATE_NAMES, Z, continuous_dynamics, virtual_inputs
from nmpc_offboard.params import VehicleParams
from sitl_stub.config import Impulse, MotorFault, PhysicsConfig
from sitl_stub.physics import Physics

P = VehicleParams()
HOVER = P.hover_omega_rad_s


def make(**kw) -> Physics:
    return Physics(PhysicsConfig(**kw), np.random.default_rng(0))


def run(ph: Physics, omega, seconds: float) -> None:
    ph.command(np.asarray(omega, dtype=float))
    for _ in range(round(seconds * 1e6 / ph.dt_us)):
        ph.step()


def test_rk4_at_500hz_agrees_with_a_tight_adaptive_reference():
    ka, wind = (2.91, 2.91, 4.36), (1.0, -0.5, 0.2)
    ph = make(scenario="resistant", wind_enu_m_s=wind, initial_position_enu_m=(0.0, 0.0, 50.0))
    omega = np.array([HOVER * 1.02, HOVER * 1.01, HOVER * 0.99, HOVER * 1.0])
    x0 = ph.x.copy()
    run(ph, omega, 2.0)
    u = virtual_inputs(omega, P)
    ref = solve_ivp(lambda t, x: continuous_dynamics(x, u, P, ka, None, wind), (0.0, 2.0), x0,
                    method="DOP853", rtol=1e-11, atol=1e-12)
    assert ref.success
    err = np.abs(ph.x - ref.y[:, -1])
    assert np.max(err) < 1e-8, dict(zip(STATE_NAMES, err, strict=True))
    assert np.max(np.abs(ph.x - x0)) > 0.1  # the test really moved the vehicle


def test_hover_speed_holds_altitude_in_the_air():
    ph = make(initial_position_enu_m=(0.0, 0.0, 5.0))
    run(ph, [HOVER] * 4, 1.0)
    assert ph.x[Z] == pytest.approx(5.0, abs=1e-9) and not ph.on_ground


def test_ground_carries_the_vehicle_and_it_cannot_fall_through():
    ph = make()
    run(ph, [HOVER * 0.9] * 4, 1.0)
    assert ph.on_ground and ph.x[Z] == 0.0 and ph.x[DZ] == 0.0
    ph2 = make(initial_position_enu_m=(0.0, 0.0, 1.0))
    run(ph2, [0.0] * 4, 2.0)  # free fall from 1 m
    assert ph2.on_ground and ph2.x[Z] == 0.0
    assert ph2.touchdown_speed_m_s == pytest.approx(np.sqrt(2 * 9.81 * 1.0), rel=0.02)


def test_more_than_hover_thrust_lifts_off():
    ph = make()
    run(ph, [HOVER * 1.05] * 4, 1.0)
    assert not ph.on_ground and ph.x[Z] > 0.3


def test_resistant_friction_slows_a_moving_vehicle():
    free, resist = (make(scenario=s, initial_position_enu_m=(0, 0, 20.0)) for s in ("deterministic",
                                                                                     "resistant"))
    for ph in (free, resist):
        ph.x[DX] = 2.0
        run(ph, [HOVER] * 4, 1.0)
    assert free.x[DX] == pytest.approx(2.0)
    assert resist.x[DX] == pytest.approx(2.0 * np.exp(-2.91), rel=1e-3)


def test_impulse_is_added_once_at_its_time():
    ph = make(initial_position_enu_m=(0, 0, 5.0), impulses=(Impulse(0.5, "dz", 0.5),))
    run(ph, [HOVER] * 4, 0.498)
    assert ph.x[DZ] == 0.0
    run(ph, [HOVER] * 4, 0.01)
    assert ph.x[DZ] == pytest.approx(0.5)
    run(ph, [HOVER] * 4, 0.1)
    assert ph.x[DZ] == pytest.approx(0.5) and ph.events


def test_motor_fault_caps_the_rotor_from_its_time_on():
    ph = make(initial_position_enu_m=(0, 0, 50.0), motor_faults=(MotorFault(0.2, 2, 0.5),))
    run(ph, [300.0] * 4, 0.1)
    assert ph.omega_rad_s[1] == 300.0
    run(ph, [300.0] * 4, 0.2)
    assert ph.omega_rad_s[1] == pytest.approx(200.0) and ph.omega_rad_s[0] == 300.0
    assert ph.x[PHI] < 0.0  # weaker left rotor: rolls left (FLU roll negative)


def test_motor_lag_is_first_order():
    ph = make(initial_position_enu_m=(0, 0, 50.0), motor_time_constant_s=0.05)
    run(ph, [200.0] * 4, 0.05)
    assert ph.omega_rad_s[0] == pytest.approx(200.0 * (1 - np.exp(-1.0)), rel=0.02)


def test_noisy_scenario_is_deterministic_per_seed_and_has_the_paper_variance():
    def trajectory(seed: int) -> np.ndarray:
        ph = Physics(PhysicsConfig(scenario="noisy", initial_position_enu_m=(0, 0, 50.0)),
                     np.random.default_rng(seed))
        samples = []
        ph.command(np.full(4, HOVER))
        for _ in range(3000):
            ph.step()
            samples.append(ph.disturbance.omega_rad_s2)
        return np.array(samples)

    a, b, c = trajectory(1), trajectory(1), trajectory(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    held = a[::50]  # one value per 0.1 s noise period
    assert np.var(held) == pytest.approx(0.05, rel=0.3)


def test_gust_changes_the_air_velocity_with_the_given_spread():
    ph = make(scenario="resistant", gust_sigma_m_s=1.0, gust_time_constant_s=0.05,
              initial_position_enu_m=(0, 0, 50.0))
    winds = []
    ph.command(np.full(4, HOVER))
    for _ in range(8000):
        ph.step()
        winds.append(ph.disturbance.wind_enu_m_s)
    assert np.std(np.array(winds)[1000:]) == pytest.approx(1.0, rel=0.3)
