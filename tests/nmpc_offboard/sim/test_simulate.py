"""The closed loop against (19): scenarios, acceptance checks on short missions, faults."""

import json
import math

import numpy as np
import pytest

from nmpc_offboard.control.bounds import scenario_error_bounds, tightened_state_bounds
from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.intervals.tightening import StateConstraints
from nmpc_offboard.model import DZ, PSI, X, Y, Z, hover_state, virtual_inputs
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import StepEvent, hover_reference, step_sequence
from nmpc_offboard.sim.closed_loop import SCENARIOS, Scenario, run_closed_loop
from nmpc_offboard.sim.plots import write_plots

P = VehicleParams()
SUMMARY_KEYS = {"scenario", "controller", "steps", "rmse", "rmse_pos", "max_abs_error",
                "rotor_bound_violations", "state_bound_violations", "fallbacks", "solve_ms"}


def short_mission():
    """A 5 s version of the paper mission: take-off, x, y and heading moves."""
    events = [StepEvent(0.0, 2, 1.0), StepEvent(1.0, 0, 0.5), StepEvent(2.0, 1, 0.5),
              StepEvent(3.0, 3, 0.5)]
    return step_sequence("short", (0.0, 0.0, 0.0, 0.0), events, 5.0, blend_s=1.0)


class ConstantHover:
    """A trivial controller: four equal rotor speeds (optionally out of bounds)."""

    name = "const"
    horizon = 10

    def __init__(self, omega=None):
        self.omega = np.full(4, P.hover_omega_rad_s) if omega is None else np.asarray(omega)

    def reset(self):
        pass

    def step(self, t_s, x_hat, reference, params=None):
        return ControlResult(self.omega, virtual_inputs(self.omega, P), SolveStatus.OK, 0.0)


@pytest.fixture(scope="module")
def nmpc():
    return Nmpc(NmpcConfig(), P)


def test_scenarios_carry_the_paper_values():
    assert SCENARIOS == ("deterministic", "resistant", "noisy", "disturbance")
    assert Scenario.from_name("resistant").friction_per_s == (2.91, 2.91, 4.36)
    assert Scenario.from_name("noisy").noise_variance == 0.05
    assert Scenario.from_name("disturbance").impulses == ((80, 0.5), (120, -0.5))
    with pytest.raises(ParamsError, match="scenario"):
        Scenario.from_name("windy")
    with pytest.raises(ParamsError):
        Scenario("bad", friction_per_s=(-1.0, 0.0, 0.0))


def test_plant_hover_is_an_equilibrium_and_friction_brakes():
    ref = hover_reference((0.0, 0.0, 1.0), duration_s=1.0)
    r = run_closed_loop(ConstantHover(), ref, "deterministic")
    assert np.allclose(r.fine_x, hover_state((0, 0, 1)), atol=1e-9)
    x0 = hover_state((0, 0, 1))
    x0[DZ] = 1.0
    r = run_closed_loop(ConstantHover(), ref, "resistant", initial_state=x0)
    assert r.fine_x[-1, DZ] == pytest.approx(math.exp(-4.36 * 1.0), rel=1e-6)  # ż' = −K_a^z ż


def test_out_of_bound_commands_are_counted_and_clipped_by_the_motors():
    ref = hover_reference((0.0, 0.0, 1.0), duration_s=0.5)
    r = run_closed_loop(ConstantHover(np.full(4, 450.0)), ref, "deterministic")
    s = r.summary()
    assert s["rotor_bound_violations"] == r.steps == 5
    assert np.all(r.omega <= 400.0)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_nmpc_flies_each_scenario_without_violations_or_fallbacks(nmpc, scenario):
    r = run_closed_loop(nmpc, short_mission(), scenario, seed=3)
    s = r.summary()
    assert SUMMARY_KEYS <= set(s)
    json.dumps(s, allow_nan=False)
    assert s["steps"] == 50
    assert s["rotor_bound_violations"] == 0
    assert s["state_bound_violations"] == 0
    assert s["fallbacks"] == 0
    limit = 0.08 if scenario == "resistant" else 0.02  # friction makes it lag (Figure 2)
    assert s["rmse_pos"] < limit
    assert s["rmse"]["psi"] < 0.05
    final = r.x[-1]
    assert final[[X, Y, Z, PSI]] == pytest.approx([0.5, 0.5, 1.0, 0.5], abs=0.02)


def test_position_is_held_after_the_impulses_of_figure_5(nmpc):
    scen = Scenario("kicks", impulses=((10, 0.5), (25, -0.5)))
    r = run_closed_loop(nmpc, hover_reference((0.0, 0.0, 1.0), duration_s=4.0), scen)
    err = np.abs(r.x[:, Z] - 1.0)
    assert r.x[10, DZ] == pytest.approx(0.5, abs=1e-6)  # the kick is applied before step 10
    assert err[10:14].max() > 0.01  # the kick is visible...
    assert err[20:25].max() < 2e-3 and err[-5:].max() < 2e-3  # ...and rejected
    assert r.summary()["fallbacks"] == 0


def test_noise_is_seeded(nmpc):
    ref = hover_reference((0.0, 0.0, 1.0), duration_s=1.0)
    a = run_closed_loop(nmpc, ref, "noisy", seed=1)
    b = run_closed_loop(nmpc, ref, "noisy", seed=1)
    c = run_closed_loop(nmpc, ref, "noisy", seed=2)
    assert np.array_equal(a.fine_x, b.fine_x)
    assert not np.allclose(a.fine_x, c.fine_x)


def test_motor_degraded_mid_flight_is_flown_through(nmpc):
    climb = step_sequence("climb", (0.0, 0.0, 1.0, 0.0), [StepEvent(1.0, 2, 2.5),
                                                           StepEvent(1.0, 0, 1.0)], 4.0, 0.8)
    healthy = run_closed_loop(nmpc, climb, "deterministic")
    assert healthy.omega[10:, 2].max() > 300.0  # the manoeuvre needs more than 75 % of rotor 3
    r = run_closed_loop(nmpc, climb, "deterministic", faults=[(0.5, 3, 0.75)])
    s = r.summary()
    assert s["rotor_bound_violations"] == 0 and s["fallbacks"] == 0
    assert np.all(r.omega_max[5:, 2] == pytest.approx(300.0))
    assert r.omega_commanded[5:, 2].max() <= 300.0 + 1e-9
    assert r.x[-1, [X, Z]] == pytest.approx([1.0, 2.5], abs=0.05)
    assert s["faults"] == [[0.5, 3, 0.75]]


def test_a_fault_is_declared_on_the_nominal_model_when_the_plant_differs():
    told = []

    class Listener(ConstantHover):
        def step(self, t_s, x_hat, reference, params=None):
            if params is not None:
                told.append(params)
            return super().step(t_s, x_hat, reference, params)

    heavy = P.replace(mass_kg=0.8, omega_max_rad_s=(390.0, 390.0, 390.0, 390.0))
    r = run_closed_loop(Listener(), hover_reference(duration_s=1.0), "deterministic", params=heavy,
                        faults=[(0.5, 2, 0.5)], nominal=P)
    assert told == [P.with_fault(2, 0.5)]  # the rotor's loss, not the plant's true mass
    assert r.omega_max[-1].tolist() == [390.0, 195.0, 390.0, 390.0]  # the plant keeps its own


def test_bad_arguments_are_rejected(nmpc):
    ref = hover_reference(duration_s=1.0)
    with pytest.raises(ParamsError):
        run_closed_loop(nmpc, ref, "deterministic", faults=[(1.0, 5, 0.5)])
    with pytest.raises(ParamsError):
        run_closed_loop(nmpc, ref, "deterministic", ts_s=0.05)  # not the controller's Ts
    with pytest.raises(ParamsError):
        run_closed_loop(nmpc, ref, "deterministic", duration_s=-1.0)


def test_fallbacks_are_counted_in_the_summary():
    class Failing(ConstantHover):
        def step(self, t_s, x_hat, reference, params=None):
            res = super().step(t_s, x_hat, reference, params)
            return ControlResult(res.omega_rad_s, res.u_tilde, SolveStatus.FALLBACK_HOVER, 0.0)

    s = run_closed_loop(Failing(), hover_reference(duration_s=0.3), "deterministic").summary()
    assert s["fallbacks"] == 3


def test_plots_write_the_four_figures(nmpc, tmp_path):
    scen = Scenario("disturbance", impulses=((5, 0.5),))
    r = run_closed_loop(nmpc, hover_reference(duration_s=1.0), scen)
    paths = write_plots(r, tmp_path)
    assert [p.name for p in paths] == ["figure2_tracking.png", "figure3_rotors.png",
                                      "figure4_trajectory.png", "figure5_disturbance.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


def test_rotor_below_hover_speed_relaxes_yaw_and_keeps_position(nmpc):
    # Rotor 3 at 40 % (160 rad/s < 226 rad/s hover): no torque-free hover exists, so the heading
    # cannot be held; the NMPC gives up ψ (λ_ψ = 0) instead of trading altitude for it.
    r = run_closed_loop(nmpc, hover_reference((0.0, 0.0, 1.0), duration_s=3.0), "deterministic",
                        faults=[(0.5, 3, 0.4)])
    s = r.summary()
    assert s["fallbacks"] == 0 and s["rotor_bound_violations"] == 0
    assert s["rmse_pos"] < 0.01
    assert abs(r.x[-1, PSI]) > 1.0  # the vehicle spins, as it must
    assert nmpc.yaw_relaxed
    nmpc.reset()
    assert not nmpc.yaw_relaxed


def test_offset_free_option_removes_the_steady_wind_offset():
    windy = Scenario("windy", friction_per_s=(0.5, 0.5, 0.5), wind_enu_m_s=(3.0, -2.0, 0.0))
    ref = hover_reference((0.0, 0.0, 1.0), duration_s=5.0)
    plain = run_closed_loop(Nmpc(NmpcConfig(), P), ref, windy)
    offset_free = Nmpc(NmpcConfig(offset_free=True), P)
    fixed = run_closed_loop(offset_free, ref, windy)
    assert np.hypot(*plain.x[-1, [X, Y]]) > 0.03  # the paper's NMPC is pushed off by the wind
    assert np.hypot(*fixed.x[-1, [X, Y]]) < 1e-3
    # Force per mass = K_a · wind, estimated as the bias.
    assert offset_free.bias_m_s2 == pytest.approx([1.5, -1.0, 0.0], abs=0.02)


def test_offset_free_ignores_impulses(nmpc):
    scen = Scenario("kick", impulses=((10, 0.5),))
    ref = hover_reference((0.0, 0.0, 1.0), duration_s=2.0)
    c = Nmpc(NmpcConfig(offset_free=True), P)
    r = run_closed_loop(c, ref, scen)
    plain = run_closed_loop(nmpc, ref, scen)
    assert np.max(np.abs(c.bias_m_s2)) < 1e-6  # the kick was not mistaken for a force
    assert r.x[:, Z] == pytest.approx(plain.x[:, Z], abs=1e-6)


def floor_mission():
    """Hover at 1 m, then a reference below the floor at 0.5 m: the floor constraint is active."""
    return step_sequence("descend", (0.0, 0.0, 1.0, 0.0), [StepEvent(0.5, 2, 0.0),
                                                          StepEvent(1.0, 0, 1.0)], 3.0, 1.0)


def test_interval_tightened_floor_holds_where_the_plain_floor_is_crossed():
    # Noisy scenario of §5; the reference dives below a floor at 0.5 m, so the floor is active.
    floor, scen = 0.5, Scenario.from_name("noisy")
    config = NmpcConfig(z_floor_m=floor)
    plain = run_closed_loop(Nmpc(config, P), floor_mission(), scen, seed=1)
    tightened = Nmpc(config, P)
    lo, hi = tightened_state_bounds(config, P, StateConstraints(z_floor_m=floor),
                                    scenario_error_bounds(scen.friction_per_s, scen.noise_variance))
    assert np.all(lo[:, Z] > floor)
    tightened.set_state_bounds(lo, hi)
    safe = run_closed_loop(tightened, floor_mission(), scen, seed=1)
    assert plain.fine_x[:, Z].min() < floor and plain.summary()["state_bound_violations"] > 0
    assert safe.fine_x[:, Z].min() >= floor and safe.summary()["state_bound_violations"] == 0
    assert plain.summary()["fallbacks"] == safe.summary()["fallbacks"] == 0
    assert safe.fine_x[-1, Z] == pytest.approx(lo[0, Z], abs=2e-3)  # it rests on the tightened floor
