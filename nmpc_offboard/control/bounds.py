"""State bounds for the NMPC from the interval enclosures of :mod:`nmpc_offboard.intervals.tightening`.

The enclosure of the prediction error grows quickly along an open-loop horizon (the noisy
scenario's z margin is 0.3 mm after one step but tens of metres after ten), so tightening every
step by its own margin makes Problem 1 infeasible, and margins that grow along the horizon make
the optimiser chatter against the constraint (it dives to the lightly tightened first step and
plans to climb back each time). What the closed loop needs is weaker: the predicted state one
step ahead, tightened by the one-step margin m_1, guarantees the TRUE state at the next sample
(the estimate starts each prediction afresh). So :func:`tightened_state_bounds` applies m_1 to
every step of the horizon (a uniform tightening).

Between samples the constraint is not checked at all; a trajectory whose samples respect a floor
can still dip below it in between. For positions the dip of the true trajectory below the chord
through its samples is at most A·Ts²/8 when |acceleration| ≤ A, so that margin is added too,
with A the largest acceleration the rotors allow (thrust T_max/m, gravity included on z).
"""

from __future__ import annotations

import math

import numpy as np

from nmpc_offboard.control.ocp import NmpcConfig
from nmpc_offboard.intervals.tightening import ModelErrorBounds, StateConstraints, prediction_error_margins
from nmpc_offboard.model import X, Y, Z
from nmpc_offboard.params import VehicleParams


def inter_sample_margins(params: VehicleParams, ts_s: float) -> np.ndarray:
    """(12,) bound on how far a position can leave the chord through two samples: A·Ts²/8."""
    thrust_acc = params.max_thrust_n / params.mass_kg
    margins = np.zeros(12)
    margins[[X, Y]] = thrust_acc * ts_s**2 / 8.0
    margins[Z] = max(thrust_acc - params.gravity_m_s2, params.gravity_m_s2) * ts_s**2 / 8.0
    return margins


def tightened_state_bounds(config: NmpcConfig, params: VehicleParams,
                           constraints: StateConstraints, error_bounds: ModelErrorBounds,
                           inter_sample: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per-step bounds (H_p, 12) for :meth:`Nmpc.set_state_bounds`.

    ``constraints`` are the original bounds the true state must keep (floor, geofence, tilt);
    ``error_bounds`` bound the model error of (6a) (e.g. the friction and disturbance of a
    scenario). Infinite bounds stay infinite; an over-tightened pair collapses to its midpoint.
    """
    margins = prediction_error_margins(params, error_bounds, config.ts_s, config.horizon)
    uniform = np.tile(np.asarray(margins[0]), (config.horizon, 1))
    if inter_sample:
        uniform = uniform + inter_sample_margins(params, config.ts_s)[None, :]
    return constraints.tightened(uniform)


def scenario_error_bounds(friction_per_s: tuple[float, float, float], noise_variance: float,
                          sigmas: float = 4.0) -> ModelErrorBounds:
    """Model-error bounds of a §5 scenario: its friction gains and ``sigmas``·σ of its noise
    (a Gaussian has no finite bound; 4σ is exceeded with probability 6e-5 per sample)."""
    return ModelErrorBounds(friction_max_per_s=tuple(friction_per_s),
                            disturbance_max_rad_s2=sigmas * math.sqrt(noise_variance))
