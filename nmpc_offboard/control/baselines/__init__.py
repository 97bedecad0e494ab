"""The controllers the paper argues against: a linear MPC at hover and a cascaded PID.

Both implement :class:`nmpc_offboard.control.interface.Controller`, run at the same period as the NMPC and
command rotor speeds directly, so the comparison (``bench/compare_controllers.py``) isolates the
control law:

* :class:`~.lmpc.LinearMpc` — the model (2) linearised at hover and discretised exactly as the NMPC's
  prediction (the Jacobians of the RK4 step (10a)), the same cost (12)–(14) (squared errors,
  erratum 8), horizon, period and the exact rotor set: it optimises w = Ω² in the per-rotor box
  [Ω_min², Ω_max²] with U = M·w of (3), which is linear, so each step is one convex QP. The
  hover point is taken at the current heading estimate (a family of hover linearisations
  scheduled on ψ, the usual practice); ``linearise_at_heading=False`` keeps ψ = 0.
* :class:`~.pid.CascadedPid` — position PID (with the reference's velocity and acceleration as
  feed-forward) → thrust vector → roll/pitch setpoints with a tilt limit → attitude P → Euler-rate
  P → torques, then the lower level Ω = √(M⁻¹U) of (18)/erratum 3 with the saturation priority of
  :func:`nmpc_offboard.allocation.allocate` (thrust, then roll/pitch, then yaw).
"""

from nmpc_offboard.control.baselines.common import checked_inputs
from nmpc_offboard.control.baselines.lmpc import QP_SOLVERS, LinearMpc, LinearMpcConfig, hover_linearisation
from nmpc_offboard.control.baselines.pid import CascadedPid, PidConfig, pd_gains_for_pole
from nmpc_offboard.control.baselines.registry import BASELINES, make_baseline

__all__ = ["BASELINES", "QP_SOLVERS", "CascadedPid", "LinearMpc", "LinearMpcConfig", "PidConfig",
           "checked_inputs", "hover_linearisation", "make_baseline", "pd_gains_for_pole"]
