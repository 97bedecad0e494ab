"""PX4's thrust scales: normalised collective thrust ↔ newtons, and THR_MDL_FAC's motor curve.

What PX4 does (v1.14+, control allocation), read from its sources:

- A SET_ATTITUDE_TARGET thrust u ∈ [0, 1] becomes the vehicle thrust setpoint; the control
  allocator (``ControlAllocationPseudoInverse``, effectiveness from ``ActuatorEffectivenessRotors``:
  thrust = CT·axis per rotor) turns it into per-motor *relative thrust* t_i, linearly; its
  ``normalizeControlAllocationMatrix`` scales the thrust column of the mix to a mean of 1 over
  the motors, so at zero torque the t_i average u (all equal u on a symmetric frame). So u is a
  fraction of the full collective thrust.
- Only then ``FunctionMotors::updateValues`` (src/lib/mixer_module/functions/FunctionMotors.hpp)
  maps each relative thrust to a motor *signal* x with the inverse of THR_MDL_FAC's curve
  ``rel_thrust = f·x² + (1 − f)·x`` (parameter doc of THR_MDL_FAC; applied for 0 < f ≤ 1):
  x = −(1 − f)/(2f) + √((1 − f)²/(4f²) + t/f). The signal goes to the ESCs (PWM, or SIH).

So with THR_MDL_FAC describing the motors, newtons are linear in u: T(u) = u·T_full, and the
hover thrust fixes the scale: MPC_THR_HOVER = u_hover gives m·g, T_full = m·g/u_hover. The curve
matters between relative thrust and the motor signal — e.g. reading motor outputs (PWM in
ACTUATOR_OUTPUT_STATUS / SERVO_OUTPUT_RAW) back as thrust. (A THR_MDL_FAC that does not match
the motors makes the real thrust nonlinear in u; the hover-thrust scale is then right at hover
only.)

Pure numerics: floats or NumPy arrays in, the same out; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.params import VehicleParams

ArrayLike = Any  # float or np.ndarray


def relative_thrust_from_signal(signal: ArrayLike, thr_mdl_fac: float) -> ArrayLike:
    """THR_MDL_FAC's curve: motor signal x ∈ [0, 1] → relative thrust f·x² + (1 − f)·x."""
    f = _check_factor(thr_mdl_fac)
    x = np.clip(np.asarray(signal, dtype=float), 0.0, 1.0)
    return _out(f * x * x + (1.0 - f) * x)


def signal_from_relative_thrust(rel_thrust: ArrayLike, thr_mdl_fac: float) -> ArrayLike:
    """PX4's inverse of the curve (FunctionMotors): relative thrust t ∈ [0, 1] → signal x.

    For f = 0 the curve is the identity (PX4 skips the mapping); for 0 < f ≤ 1 the positive root
    of f·x² + (1 − f)·x − t = 0, written as PX4 writes it.
    """
    f = _check_factor(thr_mdl_fac)
    t = np.clip(np.asarray(rel_thrust, dtype=float), 0.0, 1.0)
    if f == 0.0:
        return _out(t)
    b = 1.0 - f
    tmp1 = b / (2.0 * f)
    tmp2 = b * b / (4.0 * f * f)
    return _out(np.where(t > 0.0, -tmp1 + np.sqrt(tmp2 + t / f), 0.0))


def signal_from_pwm(pwm_us: ArrayLike, pwm_min_us: float = 1000.0, pwm_max_us: float = 2000.0
                    ) -> ArrayLike:
    """A PWM output (µs, e.g. ACTUATOR_OUTPUT_STATUS on PX4) → motor signal x ∈ [0, 1], linear
    between the output's minimum and maximum (PX4's PWM_MAIN_MINn / PWM_MAIN_MAXn)."""
    if not (math.isfinite(pwm_min_us) and math.isfinite(pwm_max_us) and pwm_max_us > pwm_min_us):
        raise ParamsError("pwm_max_us", pwm_max_us, f"finite and > pwm_min_us = {pwm_min_us}")
    x = (np.asarray(pwm_us, dtype=float) - pwm_min_us) / (pwm_max_us - pwm_min_us)
    return _out(np.clip(x, 0.0, 1.0))


@dataclass(frozen=True)
class ThrustModel:
    """PX4's normalised collective thrust u ↔ newtons: T = u·``full_thrust_n`` (module docstring).

    Attributes
    ----------
    full_thrust_n : collective thrust at u = 1 (all motors at full relative thrust), N.
    thr_mdl_fac : PX4's THR_MDL_FAC (0..1), for the motor-signal conversions.
    source : where the scale came from (for logs: "MPC_THR_HOVER 0.5 read from the vehicle", ...).
    """

    full_thrust_n: float
    thr_mdl_fac: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        if not (isinstance(self.full_thrust_n, (int, float)) and math.isfinite(self.full_thrust_n)
                and self.full_thrust_n > 0.0):
            raise ParamsError("full_thrust_n", self.full_thrust_n, "a finite number > 0 (N)")
        _check_factor(self.thr_mdl_fac)

    @classmethod
    def from_hover(cls, weight_n: float, hover_thrust: float, thr_mdl_fac: float = 0.0,
                   source: str = "") -> ThrustModel:
        """The scale from the hover thrust: u = ``hover_thrust`` (PX4's MPC_THR_HOVER, or its
        hover thrust estimate) carries ``weight_n`` = m·g."""
        if not (isinstance(hover_thrust, (int, float)) and math.isfinite(hover_thrust)
                and 0.0 < hover_thrust < 1.0):
            raise ParamsError("hover_thrust", hover_thrust,
                              "a normalised thrust strictly between 0 and 1 (MPC_THR_HOVER)")
        if not (isinstance(weight_n, (int, float)) and math.isfinite(weight_n) and weight_n > 0.0):
            raise ParamsError("weight_n", weight_n, "a finite number > 0 (N)")
        return cls(weight_n / hover_thrust, thr_mdl_fac, source)

    @classmethod
    def from_params(cls, params: VehicleParams, thr_mdl_fac: float = 0.0,
                    source: str = "vehicle file") -> ThrustModel:
        """The scale of a vehicle file: u = 1 is b·ΣΩ_max² (DESIGN.md §6's T_max)."""
        return cls(params.max_thrust_n, thr_mdl_fac, source)

    def hover_thrust(self, weight_n: float) -> float:
        """The normalised thrust that carries ``weight_n`` (N)."""
        return weight_n / self.full_thrust_n

    def newtons(self, thrust: ArrayLike) -> ArrayLike:
        """Normalised collective thrust u (clipped to 0..1) → N."""
        return _out(np.clip(np.asarray(thrust, dtype=float), 0.0, 1.0) * self.full_thrust_n)

    def normalised(self, thrust_n: ArrayLike) -> ArrayLike:
        """N → normalised collective thrust u, clipped to 0..1 (what PX4 would do with more)."""
        return _out(np.clip(np.asarray(thrust_n, dtype=float) / self.full_thrust_n, 0.0, 1.0))

    def rotor_thrust_from_signal(self, signal: ArrayLike, rotors: int = 4) -> ArrayLike:
        """Thrust of one rotor (N) from its motor signal x ∈ [0, 1], through THR_MDL_FAC's curve
        (its full thrust: ``full_thrust_n / rotors``)."""
        rel = relative_thrust_from_signal(signal, self.thr_mdl_fac)
        return _out(np.asarray(rel) * (self.full_thrust_n / rotors))


def _check_factor(f: object) -> float:
    if not (isinstance(f, (int, float)) and not isinstance(f, bool) and math.isfinite(f)
            and 0.0 <= f <= 1.0):
        raise ParamsError("thr_mdl_fac", f, "a number in 0..1 (PX4's THR_MDL_FAC)")
    return float(f)


def _out(a: np.ndarray) -> ArrayLike:
    """A float for a scalar input, the array otherwise."""
    return float(a) if np.ndim(a) == 0 else a
