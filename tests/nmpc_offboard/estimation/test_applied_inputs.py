"""The applied-input schedule (commands sent + the vehicle's ACTUATOR_OUTPUT_STATUS reports), the
EKF's switching-time uncertainty, and the EKF adapter that waits for the reports."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from nmpc_offboard import model as mdl
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.estimation.applied_inputs import AppliedInputs
from nmpc_offboard.estimation.ekf import Estimator
from nmpc_offboard.mavlink.streams import applied_rotor_speeds
from nmpc_offboard.offboard.telemetry import EkfEstimator
from nmpc_offboard.params import VehicleParams

P = VehicleParams()
A = np.full(4, 200.0)
B = np.array([210.0, 190.0, 210.0, 190.0])


def test_a_report_places_the_change_between_reports_where_the_command_was_expected():
    ai = AppliedInputs(match_tol_rad_s=0.1)
    assert ai.report(1.00, A)[0].t_s == 1.00
    ai.command(1.005, B)  # sent at 1.005; no latency learned yet
    changes = ai.report(1.02, B)
    assert changes[0].t_s == pytest.approx(1.00) and np.allclose(changes[0].omega_rad_s, A)
    assert changes[1].t_s == pytest.approx(1.005) and np.allclose(changes[1].omega_rad_s, B)
    assert changes[1].timing_std_s == pytest.approx(0.02 / math.sqrt(12.0))
    assert ai.matched == 1 and ai.latency_s == 0.0  # 0 lies inside the bracket [0, 15 ms]


def test_the_latency_is_learned_from_brackets_and_places_commands_in_flight():
    ai = AppliedInputs(match_tol_rad_s=0.1)
    t, w = 0.0, A
    ai.report(t, w)
    for k in range(60):  # commands take 30-40 ms to show up in the 20 ms reports
        w = B if k % 2 == 0 else A
        t_sent = 0.1 * k + 0.001
        ai.command(t_sent, w)
        for j in range(1, 6):
            ai.report(0.1 * k + 0.02 * j, w if j >= 2 else (A if w is B else B))
    assert 0.015 <= ai.latency_s <= 0.045
    change = ai.command(10.0, B)
    assert change.t_s == pytest.approx(10.0 + ai.latency_s)


def test_an_unchanged_report_cancels_a_predicted_change_and_old_reports_are_ignored():
    ai = AppliedInputs(match_tol_rad_s=0.1)
    ai.report(1.0, A)
    ai.command(1.0, B)  # lost on the way: the vehicle keeps A
    changes = ai.report(1.02, A)
    assert changes[0].t_s == 1.0 and np.allclose(changes[0].omega_rad_s, A)
    assert changes[1].t_s > 1.02 and np.allclose(changes[1].omega_rad_s, B)  # still in flight
    assert ai.report(1.02, B) is None and ai.report(0.5, B) is None


def test_a_switching_time_uncertainty_grows_the_rate_covariance_once():
    def run(std_s: float) -> Estimator:
        est = Estimator(P)
        est.reset(mdl.hover_state((0.0, 0.0, 1.0)), np.full(mdl.NX, 1e-4), t_s=0.0)
        u = np.array(mdl.hover_virtual_input(P), dtype=float)
        u2 = u.copy()
        u2[2] += 0.5  # a pitch torque
        est.set_input(u2, 0.01, timing_std_s=std_s)
        est.predict_to(0.02, commit=True)
        return est

    plain, uncertain = run(0.0), run(0.005)
    dtheta = mdl.DTHETA
    grown = uncertain.covariance[dtheta, dtheta] - plain.covariance[dtheta, dtheta]
    thdd = P.b2 * 0.5  # (19b) at rest: θ̈ = b2·U3
    assert grown == pytest.approx((0.005 * thdd) ** 2, rel=0.05)
    np.testing.assert_allclose(uncertain.state, plain.state)
    with pytest.raises(ParamsError, match="timing_std_s"):
        plain.set_input(np.zeros(5), 1.0, timing_std_s=-1.0)


def _actuator(t_s: float, omega, active: int = 0b1111):
    return SimpleNamespace(get_type=lambda: "ACTUATOR_OUTPUT_STATUS", time_usec=round(t_s * 1e6),
                           active=active, actuator=[*omega, *([0.0] * 28)])


def _attitude(t_s: float):
    return SimpleNamespace(get_type=lambda: "ATTITUDE_QUATERNION", time_boot_ms=round(t_s * 1e3),
                           q1=1.0, q2=0.0, q3=0.0, q4=0.0, rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0)


@pytest.mark.parametrize("bad", [[math.nan, 1, 1, 1], [-1.0, 1, 1, 1], [1e6, 1, 1, 1]])
def test_implausible_actuator_reports_are_rejected(bad):
    assert applied_rotor_speeds(_actuator(1.0, bad), P) is None
    assert applied_rotor_speeds(_actuator(1.0, [1, 1, 1, 1], active=0b0111), P) is None
    ekf = EkfEstimator(Estimator(P), P)
    ekf.on_message(_actuator(1.0, bad))
    assert ekf.rejected == 1 and ekf.applied.reports == 0


def test_measurements_wait_for_the_report_that_covers_them():
    est = Estimator(P)
    ekf = EkfEstimator(est, P)
    ekf.on_message(_actuator(0.98, A))
    ekf.on_message(_attitude(1.0))
    assert est.counters["attitude.collected"] == 0 and ekf.counters["bridge.held"] == 1
    ekf.on_message(_actuator(1.0, A))
    assert est.counters["attitude.collected"] == 1 and ekf.counters["bridge.held"] == 0
    ekf.on_message(_attitude(1.02))  # its report is lost: released once telemetry moves on
    ekf.on_message(_attitude(1.10))
    assert est.counters["attitude.fused"] + est.counters["attitude.collected"] >= 2
