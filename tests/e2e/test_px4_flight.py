"""The measuring chain of PX4 flights, on a real PX4 SIH flown by PX4's own position control.

Marked ``px4`` (skipped with the reason when ``$NMPC_OFFBOARD_PX4_SITL`` is unset); one PX4
process, booted for the test and always stopped. PX4 hovers 10 s at 1 m after a 2 s climb
(``--trajectory hover``'s mission), placed where it stands, and the flight is scored the way our
controller's flights are (:func:`tests.support.px4_flight.score_flight`).

What the chain must get right shows in three places: PX4's estimate of its own flight, scored
in the mission frame, must be a hover at 1 m above the start (setpoints, frames, start frame,
mission time, take-off window); the truth, mapped into its own start frame, must agree with it
to within the estimator's error; and the heading PX4 started with must be the truth's. The
truth's own error is larger than the estimate's: SIH's EKF2 (a drifting simulated baro, a
noisy simulated GPS) is off by tenths of a metre in flight, 0.6 m in height at worst, and a
controller that flies on it cannot do better (docs/px4.md). The bounds are therefore far above
the 0.3 m a validation of the chain alone would take.
"""

from __future__ import annotations

import pytest

from tests.support.px4_position import fly_px4_position
from tests.support.px4_sitl import Px4Sitl, skip_reason

pytestmark = [pytest.mark.px4, pytest.mark.slow]

SETTLED_S = 3.0  # PX4's take-off ramp (MPC_TKO_RAMP_T 3 s) outlasts the 2 s climb of the mission
# PX4's own hover on this SIH wanders: 0.2-0.4 m RMSE about the setpoint on its own estimate,
# 0.4-0.85 m on the truth, EKF2's height 0.3-0.6 m off (docs/px4.md); a broken chain (a sign, a
# frame, the origin, the clock) is off by metres
MAX_BELIEVED_RMSE_M = 0.6
MAX_TRUE_RMSE_M = 1.0


def test_px4_position_control_hovers_where_the_truth_says_it_does():
    reason = skip_reason()
    if reason is not None:
        pytest.skip(reason)
    with Px4Sitl() as px4:
        outcome = fly_px4_position(px4, "hover")
    assert outcome.summary is not None and outcome.summary["ok"], outcome.describe()
    truth, believed, estimator = outcome.require_errors(), outcome.estimate_errors, outcome.estimator
    assert believed is not None and estimator is not None
    print(f"truth after take-off {truth.after_takeoff}\nbelieved {believed.after_takeoff}\n"
          f"estimator {estimator}")
    assert truth.takeoff_s == pytest.approx(2.0) and truth.end_s == pytest.approx(12.0)
    assert truth.after_takeoff.samples >= 0.8 * 10.0 * 25  # SIH's truth at 25 Hz
    assert truth.after_takeoff.max_gap_s < 0.5
    # PX4 hovers at 1 m above where it started, as it believes and as it truly does: a sign,
    # frame, origin or clock error in the chain shows as metres, PX4's own wander as tenths
    settled_from_s = truth.takeoff_s + SETTLED_S
    assert believed.between(settled_from_s).rmse_pos_m < MAX_BELIEVED_RMSE_M, believed.between(settled_from_s)
    assert truth.between(settled_from_s).rmse_pos_m < MAX_TRUE_RMSE_M, truth.between(settled_from_s)
    # the truth and PX4's estimate, each in its own start frame, tell the same flight: the
    # horizontal estimate is GPS-aided, the height rests on a drifting simulated baro
    assert max(estimator.rmse_x_m, estimator.rmse_y_m) < 0.35, estimator
    assert estimator.rmse_z_m < MAX_TRUE_RMSE_M, estimator
    assert abs(truth.heading_offset_rad) < 0.05
    assert truth.after_takeoff.max_tilt_rad < 0.3  # a hover, not a tumble
