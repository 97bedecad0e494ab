"""Vehicle parameters: an immutable, validated description of the quadcopter.

Defaults are Bouabdallah's OS4 quadrotor, whose notation (a1..a5, b1..b3) the paper's model (2)
uses (DESIGN.md §3). Everything derived from the base values (the a/b coefficients, the mixer
matrix of (3), the hover speed) is a property, never stored, so a changed value can never leave a
stale derived one behind.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nmpc_offboard.errors import ConfigFileError, ParamsError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

NUM_ROTORS = 4

# Per-field documentation: (unit, allowed range as text). Used in error messages and `--help`.
_POSITIVE = "a finite number > 0"
_NON_NEGATIVE = "a finite number >= 0"


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of a "+" quadcopter (rotor layout of (3), DESIGN.md §2).

    Attributes
    ----------
    mass_kg : m, total mass.
    arm_length_m : ℓ, distance from the centre to each rotor axis.
    ixx_kg_m2, iyy_kg_m2, izz_kg_m2 : principal moments of inertia (body FLU axes).
    jr_kg_m2 : J_r, rotor + propeller moment of inertia (gyroscopic term of (2a)-(2b)).
    thrust_coeff_n_s2 : b, thrust per squared rotor speed, N/(rad/s)^2.
    drag_coeff_nm_s2 : d, reaction torque per squared rotor speed, N·m/(rad/s)^2.
    gravity_m_s2 : g.
    omega_min_rad_s, omega_max_rad_s : per-rotor speed bounds of (4), rotors 1..4.
    """

    mass_kg: float = 0.65
    arm_length_m: float = 0.23
    ixx_kg_m2: float = 7.5e-3
    iyy_kg_m2: float = 7.5e-3
    izz_kg_m2: float = 1.3e-2
    jr_kg_m2: float = 6e-5
    thrust_coeff_n_s2: float = 3.13e-5
    drag_coeff_nm_s2: float = 7.5e-7
    gravity_m_s2: float = 9.81
    omega_min_rad_s: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    omega_max_rad_s: tuple[float, float, float, float] = (400.0, 400.0, 400.0, 400.0)

    def __post_init__(self) -> None:
        for name in (
            "mass_kg",
            "arm_length_m",
            "ixx_kg_m2",
            "iyy_kg_m2",
            "izz_kg_m2",
            "thrust_coeff_n_s2",
            "drag_coeff_nm_s2",
            "gravity_m_s2",
        ):
            _check_number(name, getattr(self, name), positive=True)
        _check_number("jr_kg_m2", self.jr_kg_m2, positive=False)
        lo = _rotor_tuple("omega_min_rad_s", self.omega_min_rad_s)
        hi = _rotor_tuple("omega_max_rad_s", self.omega_max_rad_s)
        object.__setattr__(self, "omega_min_rad_s", lo)
        object.__setattr__(self, "omega_max_rad_s", hi)
        for i in range(NUM_ROTORS):
            if lo[i] > hi[i]:
                raise ParamsError(
                    f"omega_min_rad_s[{i}]",
                    lo[i],
                    f"must not exceed omega_max_rad_s[{i}] = {hi[i]}",
                )

    # ---- derived coefficients of (2) -------------------------------------------------------
    @property
    def a1(self) -> float:
        return (self.iyy_kg_m2 - self.izz_kg_m2) / self.ixx_kg_m2

    @property
    def a2(self) -> float:
        return self.jr_kg_m2 / self.ixx_kg_m2

    @property
    def a3(self) -> float:
        return (self.izz_kg_m2 - self.ixx_kg_m2) / self.iyy_kg_m2

    @property
    def a4(self) -> float:
        return self.jr_kg_m2 / self.iyy_kg_m2

    @property
    def a5(self) -> float:
        return (self.ixx_kg_m2 - self.iyy_kg_m2) / self.izz_kg_m2

    @property
    def b1(self) -> float:
        return self.arm_length_m / self.ixx_kg_m2

    @property
    def b2(self) -> float:
        return self.arm_length_m / self.iyy_kg_m2

    @property
    def b3(self) -> float:
        return 1.0 / self.izz_kg_m2

    # ---- derived quantities -----------------------------------------------------------------
    @property
    def mixer(self) -> np.ndarray:
        """M of (3) (erratum 1: (3) is authoritative): [U1, U2, U3, U4] = M · Ω²."""
        b, d = self.thrust_coeff_n_s2, self.drag_coeff_nm_s2
        return np.array(
            [
                [b, b, b, b],
                [0.0, b, 0.0, -b],
                [-b, 0.0, b, 0.0],
                [-d, d, -d, d],
            ]
        )

    @property
    def hover_omega_rad_s(self) -> float:
        """Rotor speed at which four equal rotors carry the weight: √(mg / 4b)."""
        return math.sqrt(self.mass_kg * self.gravity_m_s2 / (4.0 * self.thrust_coeff_n_s2))

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def max_thrust_n(self) -> float:
        """T_max = b Σ Ω_max,i² (the 0..1 thrust scale of the MAVLink setpoints)."""
        return self.thrust_coeff_n_s2 * float(np.sum(np.square(self.omega_max_rad_s)))

    @property
    def omega_min(self) -> np.ndarray:
        return np.asarray(self.omega_min_rad_s, dtype=float)

    @property
    def omega_max(self) -> np.ndarray:
        return np.asarray(self.omega_max_rad_s, dtype=float)

    # ---- variants -----------------------------------------------------------------------------
    def replace(self, **changes: Any) -> VehicleParams:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def with_omega_max(self, omega_max_rad_s: float | Sequence[float]) -> VehicleParams:
        """A copy with new per-rotor maximum speeds (one value for all rotors, or four)."""
        if isinstance(omega_max_rad_s, (int, float)):
            omega_max_rad_s = (float(omega_max_rad_s),) * NUM_ROTORS
        return self.replace(omega_max_rad_s=tuple(omega_max_rad_s))

    def with_fault(self, rotor: int, fraction: float) -> VehicleParams:
        """A copy where rotor ``rotor`` (1..4) keeps only ``fraction`` (0..1) of its Ω_max.

        Ω_min of that rotor is lowered too if it would exceed the new maximum.
        """
        check_fault(rotor, fraction)
        hi = list(self.omega_max_rad_s)
        lo = list(self.omega_min_rad_s)
        hi[rotor - 1] = hi[rotor - 1] * fraction
        lo[rotor - 1] = min(lo[rotor - 1], hi[rotor - 1])
        return self.replace(omega_max_rad_s=tuple(hi), omega_min_rad_s=tuple(lo))

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (for logs and JSON); :func:`params_from_mapping` reads it back."""
        out = dataclasses.asdict(self)
        out["omega_min_rad_s"] = list(self.omega_min_rad_s)
        out["omega_max_rad_s"] = list(self.omega_max_rad_s)
        return out


def check_fault(rotor: int, fraction: float) -> None:
    """Validate a motor-fault declaration: rotor 1..4, remaining fraction 0..1."""
    if not isinstance(rotor, int) or isinstance(rotor, bool) or not 1 <= rotor <= NUM_ROTORS:
        raise ParamsError("rotor", rotor, "an integer 1..4 (rotor numbering of (3))")
    if not _is_finite_number(fraction) or not 0.0 <= float(fraction) <= 1.0:
        raise ParamsError("fraction", fraction, "a number in 0..1 (remaining share of Ω_max)")


def params_from_mapping(data: Mapping[str, Any], source: str | None = None) -> VehicleParams:
    """Build parameters from a mapping; unknown keys are rejected, missing ones take defaults.

    A scalar for ``omega_min_rad_s`` / ``omega_max_rad_s`` applies to all four rotors.
    """
    known = {f.name for f in dataclasses.fields(VehicleParams)}
    for key in data:
        if key not in known:
            raise ParamsError(key, data[key], f"unknown key; known keys: {', '.join(sorted(known))}",
                              source)
    values = dict(data)
    for key in ("omega_min_rad_s", "omega_max_rad_s"):
        if key in values and _is_finite_number(values[key]):
            values[key] = (float(values[key]),) * NUM_ROTORS
        elif key in values and isinstance(values[key], list):
            values[key] = tuple(values[key])
    try:
        return VehicleParams(**values)
    except ParamsError as exc:
        raise ParamsError(exc.field, exc.value, exc.allowed, source) from None


def load_params(path: str | Path | None) -> VehicleParams:
    """Read a TOML parameter file (keys as the fields of :class:`VehicleParams`).

    ``None`` gives the defaults. An optional ``[vehicle]`` table is accepted, so one file can
    hold several sections.
    """
    if path is None:
        return VehicleParams()
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigFileError(str(p), f"cannot read parameter file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ConfigFileError(str(p), "parameter file is not UTF-8 text") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigFileError(str(p), f"not valid TOML ({exc})") from None
    if "vehicle" in data and isinstance(data["vehicle"], dict):
        data = data["vehicle"]
    return params_from_mapping(data, source=str(p))


def _is_finite_number(value: object) -> bool:
    return (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(float(value))
    )


def _check_number(name: str, value: object, positive: bool) -> None:
    if not _is_finite_number(value):
        raise ParamsError(name, value, _POSITIVE if positive else _NON_NEGATIVE)
    v = float(value)  # type: ignore[arg-type]
    if (positive and v <= 0.0) or (not positive and v < 0.0):
        raise ParamsError(name, value, _POSITIVE if positive else _NON_NEGATIVE)


def _rotor_tuple(name: str, value: object) -> tuple[float, float, float, float]:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (tuple, list)) or len(value) != NUM_ROTORS:
        raise ParamsError(name, value, "four per-rotor values (rotors 1..4) or one for all")
    out = []
    for i, v in enumerate(value):
        if not _is_finite_number(v) or float(v) < 0.0:
            raise ParamsError(f"{name}[{i}]", v, _NON_NEGATIVE)
        out.append(float(v))
    return (out[0], out[1], out[2], out[3])
