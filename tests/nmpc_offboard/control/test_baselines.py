"""Tests of the baseline controllers (linear MPC at hover, cascaded PID) and their helpers.

The closed loops here are tiny on purpose (a few seconds of flight with simulate.run_closed_loop
against the plant (19)); the long comparison lives in bench/compare_controllers.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard import model
from nmpc_offboard.control.baselines import (
    CascadedPid,
    LinearMpc,
    LinearMpcConfig,
    PidConfig,
    checked_inputs,
    make_baseline,
    pd_gains_for_pole,
)
from nmpc_offboard.control.interface import SolveStatus
from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.model import DPHI, DZ, PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import hover_reference
from nmpc_offboard.sim.closed_loop import run_closed_loop

PARAMS = VehicleParams()
TS_S = 0.1
H = 10


def _fly(controller, target, x0, duration_s=4.0, faults=(), scenario="deterministic"):
    """A short closed loop against the plant (19) with a constant target; returns the run."""
    ref = hover_reference(position_m=target[:3], yaw_rad=target[3], duration_s=duration_s)
    return run_closed_loop(controller, ref, scenario, initial_state=np.asarray(x0, dtype=float),
                           faults=faults)


def _assert_within_rotor_bounds(results, params=PARAMS):
    """Every ControlResult commands rotor speeds inside the box, with the matching ũ of (3)."""
    for r in results:
        assert np.all(r.omega_rad_s >= params.omega_min - 1e-9)
        assert np.all(r.omega_rad_s <= params.omega_max + 1e-9)
        np.testing.assert_allclose(r.u_tilde, model.virtual_inputs(r.omega_rad_s, params))


CONTROLLERS = {
    "lmpc": lambda: LinearMpc(PARAMS),
    "pid": lambda: CascadedPid(PARAMS),
}


@pytest.fixture(scope="module", params=sorted(CONTROLLERS))
def controller(request):
    return CONTROLLERS[request.param]()


def test_holds_hover_from_perturbed_state(controller):
    x0 = model.hover_state((0.2, -0.1, 1.0), yaw_rad=0.3)
    x0[PHI], x0[DPHI], x0[THETA], x0[DZ] = 0.15, -0.5, -0.1, 0.4
    run = _fly(controller, [0.0, 0.0, 1.0, 0.0], x0, duration_s=5.0)
    final = run.x[-1]
    assert np.linalg.norm(final[[X, Y, Z]] - [0.0, 0.0, 1.0]) < 0.05
    assert abs(final[PSI]) < 0.05
    assert abs(final[PHI]) < 0.02 and abs(final[THETA]) < 0.02
    summary = run.summary()
    assert summary["fallbacks"] == 0 and summary["rotor_bound_violations"] == 0


@pytest.mark.parametrize("axis, target", [(X, [0.5, 0.0, 1.0, 0.0]), (Z, [0.0, 0.0, 1.5, 0.0])])
def test_tracks_a_step(controller, axis, target):
    run = _fly(controller, target, model.hover_state((0.0, 0.0, 1.0)), duration_s=4.0)
    pos = run.x[:, [X, Y, Z]]
    assert np.linalg.norm(pos[-1] - target[:3]) < 0.05
    # It moves towards the target without a large overshoot.
    start = 0.0 if axis == X else 1.0
    step = (target[0] if axis == X else target[2]) - start
    travelled = (run.x[:, axis] - start) / step
    assert travelled.max() < 1.25
    summary = run.summary()
    assert summary["fallbacks"] == 0 and summary["rotor_bound_violations"] == 0


def test_rotor_speeds_stay_in_bounds_on_an_extreme_demand_with_a_fault(controller):
    # Rotor 3 keeps 75 % of its speed from t = 0.5 s; the controller is told at that step.
    run = _fly(controller, [3.0, -3.0, 4.0, 2.0], model.hover_state((0, 0, 1.0)), duration_s=2.0,
               faults=[(0.5, 3, 0.75)])
    assert run.rotor_bound_violations() == 0
    late = run.omega_commanded[run.t >= 0.5]
    assert np.all(late[:, 2] <= 0.75 * PARAMS.omega_max[2] + 1e-9)
    at_bound = np.isclose(run.omega_commanded, run.omega_max) | np.isclose(run.omega_commanded, 0.0)
    assert at_bound.any(), "the demand should drive some rotor to a bound"


def test_heading_reference_is_taken_modulo_two_pi(controller):
    x = model.hover_state((0, 0, 1.0), yaw_rad=0.2)
    ref = np.tile([0.3, 0.0, 1.0, 0.4], (H + 1, 1))
    controller.reset()
    a = controller.step(0.0, x, ref)
    ref[:, 3] += 4.0 * math.pi
    controller.reset()
    b = controller.step(0.0, x, ref)
    np.testing.assert_allclose(a.omega_rad_s, b.omega_rad_s, rtol=1e-6, atol=1e-6)


def test_bad_inputs_give_a_hover_fallback(controller):
    controller.reset()
    ref = np.zeros((H + 1, 4))
    bad_x = model.hover_state()
    bad_x[Z] = math.nan
    results = [controller.step(0.0, bad_x, ref),
               controller.step(0.1, model.hover_state(), np.zeros((H + 1, 3))),
               controller.step(0.2, model.hover_state(), np.full((H + 1, 4), math.inf))]
    for r in results:
        assert r.status is SolveStatus.FALLBACK_HOVER
        assert "state" in r.info["fallback_reason"] or "reference" in r.info["fallback_reason"]
    assert controller.fallbacks == 3
    hover = model.virtual_inputs(results[0].omega_rad_s, PARAMS)
    assert hover[0] == pytest.approx(PARAMS.hover_thrust_n)
    _assert_within_rotor_bounds(results)


# ---- linear MPC specifics -------------------------------------------------------------------
def test_lmpc_prediction_matches_the_nonlinear_model_near_hover():
    # A heavy slew weight keeps the first move small, where the linearisation must be accurate.
    lmpc = LinearMpc(PARAMS, LinearMpcConfig(lambda_du=1e4))
    x = model.hover_state((0.0, 0.0, 1.0), yaw_rad=0.7)
    r = lmpc.step(0.0, x, np.tile([0.5, -0.5, 1.2, 0.9], (H + 1, 1)))
    F = model.discrete_model_function(PARAMS, TS_S, "rk4")
    x1 = np.asarray(F(x, r.u_tilde)).ravel()
    assert r.predicted_states.shape == (H + 1, 12)
    np.testing.assert_allclose(r.predicted_states[0], x)
    moved = np.linalg.norm(x1 - x)
    assert moved > 1e-3
    assert np.linalg.norm(r.predicted_states[1] - x1) < 0.02 * moved


def test_lmpc_agrees_with_the_nmpc_to_first_order_near_hover():
    """Twin check: same cost, horizon and input set, so near hover the two optima coincide
    up to the linearisation error, which is second order in the offset."""
    nmpc = Nmpc(NmpcConfig(), PARAMS)
    lmpc = LinearMpc(PARAMS)
    x = model.hover_state((0.0, 0.0, 1.0), yaw_rad=0.3)
    gaps = []
    for d in (0.001, 0.002):
        ref = np.tile([d, -d, 1.0 + d, 0.3 + d], (H + 1, 1))
        nmpc.reset()
        lmpc.reset()
        a, b = lmpc.step(0.0, x, ref), nmpc.step(0.0, x, ref)
        assert a.status is SolveStatus.OK and b.status is SolveStatus.OK
        assert np.abs(a.predicted_states - b.predicted_states).max() < 1e-3
        gaps.append(np.abs(a.omega_rad_s**2 - b.omega_rad_s**2).max())
    hover_w = PARAMS.hover_omega_rad_s**2
    assert gaps[0] < 1e-4 * hover_w
    assert 2.5 < gaps[1] / gaps[0] < 6.0  # quadrupled when the offset doubles


def test_lmpc_qp_solution_respects_its_constraints():
    cfg = LinearMpcConfig(max_angle_rad=0.3)
    lmpc = LinearMpc(PARAMS, cfg)
    x = model.hover_state((0.0, 0.0, 1.0))
    ref = np.tile([4.0, 3.0, 2.0, 0.0], (H + 1, 1))
    r = lmpc.step(0.0, x, ref)
    assert r.status is SolveStatus.OK
    assert r.info["qp_bound_violation"] <= 1e-6 * PARAMS.omega_max.max() ** 2
    angles = r.predicted_states[1:, [PHI, THETA]]
    assert np.abs(angles).max() <= cfg.max_angle_rad + 1e-6
    assert np.abs(angles).max() >= cfg.max_angle_rad - 1e-3, "the tilt bound should be active"


@pytest.mark.parametrize("solver", ["qpoases", "osqp", "qrqp"])
def test_lmpc_qp_solvers_agree(solver):
    x = model.hover_state((0.0, 0.0, 1.0))
    ref = np.tile([0.4, 0.2, 1.2, 0.3], (H + 1, 1))
    a = LinearMpc(PARAMS).step(0.0, x, ref)
    b = LinearMpc(PARAMS, LinearMpcConfig(qp_solver=solver)).step(0.0, x, ref)
    assert a.status is SolveStatus.OK and b.status is SolveStatus.OK
    np.testing.assert_allclose(a.omega_rad_s**2, b.omega_rad_s**2, atol=1e-3 * PARAMS.omega_max.max() ** 2)


def test_lmpc_falls_back_when_the_qp_is_infeasible():
    lmpc = LinearMpc(PARAMS, LinearMpcConfig(max_angle_rad=0.2))
    # Rolling at 8 rad/s past the bound: no input can bring φ back inside ±0.2 rad in one step.
    bad = model.hover_state((0.0, 0.0, 1.0))
    bad[PHI], bad[DPHI] = 0.19, 8.0
    first = lmpc.step(0.0, bad, np.tile([0, 0, 1.0, 0], (H + 1, 1)))
    assert first.status is SolveStatus.FALLBACK_HOVER
    ok = lmpc.step(0.1, model.hover_state((0.0, 0.0, 1.0)), np.tile([0.3, 0, 1.0, 0], (H + 1, 1)))
    assert ok.status is SolveStatus.OK
    shifted = [lmpc.step(0.2 + 0.1 * i, bad, np.tile([0, 0, 1.0, 0], (H + 1, 1))) for i in range(H)]
    # The plan of the good step is used up after H − 1 shifts; then hover.
    assert [r.status for r in shifted] == [SolveStatus.FALLBACK_SHIFTED] * (H - 1) + [
        SolveStatus.FALLBACK_HOVER]
    assert lmpc.fallbacks == H + 1 and shifted[-1].info["fallbacks"] == H + 1
    _assert_within_rotor_bounds([first, ok, *shifted])


def test_lmpc_config_is_validated():
    for kwargs in ({"horizon": 0}, {"qp_solver": "nope"}, {"max_angle_rad": 2.0}, {"ts_s": -0.1},
                   {"lambda_du": math.nan}):
        with pytest.raises(ParamsError):
            LinearMpcConfig(**kwargs)


# ---- PID specifics ----------------------------------------------------------------------------
def test_pd_pole_placement_gives_the_requested_poles():
    for pole in (0.0, 0.3, 0.65):
        kp, kd = pd_gains_for_pole(pole, TS_S)
        phi = np.array([[1.0, TS_S], [0.0, 1.0]])
        gamma = np.array([[TS_S**2 / 2.0], [TS_S]])
        closed = phi - gamma @ np.array([[kp, kd]])
        np.testing.assert_allclose(np.linalg.eigvals(closed), [pole, pole], atol=1e-6)


def test_pid_defaults_are_the_documented_poles():
    a, b = PidConfig(), PidConfig.from_poles()
    for name in a.__dataclass_fields__:
        assert getattr(a, name) == pytest.approx(getattr(b, name)), name


def test_pid_linearised_closed_loop_at_hover_is_well_damped():
    """Twin check of the tuning: finite-difference Jacobian of x ↦ F(x, pid(x)) at hover."""
    pid = CascadedPid(PARAMS, PidConfig(ki_xy_per_s3=0.0, ki_z_per_s3=0.0))
    F = model.discrete_model_function(PARAMS, TS_S, "rk4", 10)
    ref = np.tile([0.0, 0.0, 1.0, 0.7], (H + 1, 1))
    x0 = model.hover_state((0.0, 0.0, 1.0), yaw_rad=0.7)

    def closed(x):
        pid.reset()
        return np.asarray(F(x, pid.step(0.0, x, ref).u_tilde)).ravel()

    J = np.column_stack([(closed(x0 + e) - closed(x0 - e)) / 2e-6 for e in 1e-6 * np.eye(12)])
    eig = np.linalg.eigvals(J)
    assert np.max(np.abs(eig)) < 0.85
    worst = eig[np.argmax(np.abs(eig))]
    assert abs(worst.imag) < abs(worst.real)


def test_pid_for_period_keeps_the_continuous_poles():
    fast = PidConfig.for_period(0.01)
    kp, kd = pd_gains_for_pole(0.7**0.1, 0.01)
    assert (fast.kp_xy_per_s2, fast.kd_xy_per_s) == pytest.approx((kp, kd))
    # Close to the 0.1 s gains in continuous time (a pole's rate is kept, not its gains exactly).
    assert fast.kp_xy_per_s2 == pytest.approx(PidConfig().kp_xy_per_s2, rel=0.5)
    assert PidConfig.for_period(0.2).ts_s == 0.2


def test_pid_config_is_validated():
    for kwargs in ({"max_tilt_rad": 1.6}, {"kp_xy_per_s2": -1.0}, {"ts_s": 0.0},
                   {"k_rate_per_s": math.inf}):
        with pytest.raises(ParamsError):
            PidConfig(**kwargs)
    with pytest.raises(ParamsError):
        pd_gains_for_pole(1.0, TS_S)


def test_checked_inputs_unwrap_heading_by_whole_turns_only():
    ref = np.tile([0.0, 0.0, 1.0, 7.0], (H + 1, 1))
    x, out = checked_inputs(model.hover_state(yaw_rad=0.5), ref, H + 1)
    assert out[0, 3] == pytest.approx(7.0 - 2.0 * math.pi)
    assert ref[0, 3] == 7.0  # the caller's array is not modified
    assert isinstance(checked_inputs(model.hover_state(), ref, H + 2), str)


def test_make_baseline_builds_both_and_rejects_others():
    assert make_baseline("lmpc", PARAMS).name == "lmpc"
    pid = make_baseline("pid", PARAMS, ts_s=0.05)
    assert pid.name == "pid" and pid.config.ts_s == 0.05 and pid.ts_s == 0.05
    assert make_baseline("pid", PARAMS).config == PidConfig()
    lmpc = make_baseline("lmpc", PARAMS, ts_s=0.05, horizon=6)
    assert (lmpc.ts_s, lmpc.horizon) == (0.05, 6)
    with pytest.raises(ParamsError, match="controller"):
        make_baseline("nmpc", PARAMS)
