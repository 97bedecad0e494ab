"""Physics of the stub: integrator accuracy, ground contact, scenarios, disturbances, faults."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from nmpc_offboard.faults import MotorFault
from nmpc_offboard.model import DX, DZ, PHI, STATE_NAMES, Z, continuous_dynamics, virtual_inputs
from nmpc_offboard.params import VehicleParams
from sitl_stub.config import Impulse, PhysicsConfig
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


# ---- the fast path (Physics.advance: one CasADi call per chunk) against the NumPy step path ----
def _twins(**kw) -> tuple[Physics, Physics]:
    cfg = PhysicsConfig(**kw)
    return (Physics(cfg, np.random.default_rng(7), fast=True),
            Physics(cfg, np.random.default_rng(7), fast=False))


def _fly_both(fast: Physics, ref: Physics, commands: list[tuple[np.ndarray, int]]) -> int:
    """Same commands, each held for a chunk of steps; the states must agree after every chunk.
    Returns how many chunks the fast twin integrated in one call."""
    calls_before = _chunk_calls()
    for omega, steps in commands:
        for ph in (fast, ref):
            ph.command(omega)
            ph.advance(steps)
        assert fast.t_us == ref.t_us
        np.testing.assert_allclose(fast.x, ref.x, rtol=1e-10, atol=1e-9)
        np.testing.assert_array_equal(fast.omega_rad_s, ref.omega_rad_s)
        assert fast.on_ground == ref.on_ground
        assert fast.events == ref.events
        np.testing.assert_array_equal(fast.disturbance.omega_rad_s2, ref.disturbance.omega_rad_s2)
        np.testing.assert_array_equal(fast.disturbance.wind_enu_m_s, ref.disturbance.wind_enu_m_s)
    return _chunk_calls() - calls_before


def _chunk_calls() -> int:
    from sitl_stub import physics

    return physics.CHUNK_CALLS[0]


def _random_commands(seed: int, n: int, around: float, spread: float) -> list[tuple[np.ndarray, int]]:
    rng = np.random.default_rng(seed)
    return [(around * (1.0 + spread * rng.uniform(-1, 1, 4)), int(rng.integers(1, 60)))
            for _ in range(n)]


def test_fast_path_matches_the_step_path_with_lag_noise_wind_and_gust():
    fast, ref = _twins(scenario="noisy", friction_per_s=(2.91, 2.91, 4.36), wind_enu_m_s=(1.0, -0.5, 0.2),
                       gust_sigma_m_s=0.8, gust_time_constant_s=0.3, motor_time_constant_s=0.03,
                       initial_position_enu_m=(1.0, 2.0, 30.0), initial_yaw_rad=0.7)
    chunks = _fly_both(fast, ref, _random_commands(1, 40, HOVER, 0.05))
    assert chunks >= 30  # the fast twin really took its fast path
    assert abs(fast.x[PHI]) > 1e-3 and np.max(np.abs(fast.x[[DX, DZ]])) > 0.05  # it moved


def test_fast_path_matches_the_step_path_across_faults_and_impulses():
    fast, ref = _twins(scenario="resistant", motor_time_constant_s=0.02,
                       motor_faults=(MotorFault(0.137, 2, 0.6), MotorFault(0.5, 4, 0.8)),
                       impulses=(Impulse(0.0501, "dz", 0.4), Impulse(0.3, "dphi", 0.2),
                                 Impulse(0.3, "dx", -0.3)),
                       initial_position_enu_m=(0.0, 0.0, 20.0))
    _fly_both(fast, ref, [(np.full(4, 330.0), 50), (np.full(4, 330.0), 137), (np.full(4, HOVER), 200)])
    assert fast.params.omega_max[1] == pytest.approx(0.6 * 400.0) and len(fast.events) == 5


def test_fast_path_matches_the_step_path_through_ground_contact():
    fast, ref = _twins(motor_time_constant_s=0.02, gust_sigma_m_s=0.3)
    commands = [(np.full(4, HOVER * 0.8), 40),  # rests on the ground
                (np.full(4, HOVER * 1.08), 300),  # lifts off
                (np.full(4, HOVER * 0.85), 50), (np.full(4, HOVER * 0.85), 400),  # falls, lands
                (np.array([HOVER * 1.1, HOVER, HOVER * 1.1, HOVER]), 100)]
    _fly_both(fast, ref, commands)
    assert fast.touchdown_speed_m_s == pytest.approx(ref.touchdown_speed_m_s, rel=1e-9)
    assert fast.touchdown_speed_m_s is not None and fast.touchdown_speed_m_s > 0.1
