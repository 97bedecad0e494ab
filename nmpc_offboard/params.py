"""Vehicle parameters: an immutable, validated description of the quadcopter.

Defaults are Bouabdallah's OS4 quadrotor, whose notation (a1..a5, b1..b3) the paper's model (2)
uses (DESIGN.md §3). Everything derived from the base values (the a/b coefficients, the mixer
matrix of (3), the hover speed) is a property, never stored, so a changed value can never leave a
stale derived one behind.

**Rotor geometry.** The paper's (3) is the "+" layout (rotor 1 front, 2 left, 3 rear, 4 right at
the arm length ℓ; 1 and 3 counter-clockwise). Any other quadrotor is described by the positions of
its four rotors in the body frame and their spin directions; M of (3) and the Ω_r combination are
derived from them. The rows keep the paper's units so that (2) stays as printed: U1 = Σ T_i (N),
U2 = τ_x/ℓ and U3 = τ_y/ℓ (N, so that b1·U2 = τ_x/Ixx with b1 = ℓ/Ixx), U4 = τ_z (N·m), with
T_i = bΩ_i² the thrust of rotor i at (x_i, y_i) (FLU, m), τ_x = Σ y_i T_i, τ_y = −Σ x_i T_i
(r × F for a force along +z), and τ_z = −Σ s_i dΩ_i², s_i = +1 for a rotor turning
counter-clockwise seen from above (its drag turns the body clockwise, −z in FLU). ℓ is then only
the reference length of U2, U3; any ℓ > 0 gives the same torques. The signs s_i are those of
PX4's CA_ROTORn_KM ("positive for a rotor with CCW rotation": moment = CT·(r × axis) −
CT·KM·axis with axis = (0, 0, −1) in FRD, ActuatorEffectivenessRotors.cpp). With the default
layout every entry of M is the paper's to the bit.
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
# The file key for rotor positions in PX4's body frame FRD (CA_ROTORn_PX, CA_ROTORn_PY).
FRD_POSITIONS_KEY = "rotor_positions_frd_m"
# Spin of the rotors of (3): 1 and 3 counter-clockwise (+1, PX4's KM > 0), 2 and 4 clockwise.
PAPER_ROTOR_SPIN: tuple[int, int, int, int] = (1, -1, 1, -1)
# Below this reciprocal condition number of the normalised M the rotors cannot produce the four
# virtual inputs independently (e.g. all four on one line).
_MIN_RCOND = 1e-6

# Per-field documentation: (unit, allowed range as text). Used in error messages and `--help`.
_POSITIVE = "a finite number > 0"
_NON_NEGATIVE = "a finite number >= 0"


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of a quadcopter; by default the "+" layout of (3) (DESIGN.md §2).

    Attributes
    ----------
    mass_kg : m, total mass.
    arm_length_m : ℓ of (2)/(3). Without ``rotor_positions_flu_m`` the distance from the centre
        to each rotor axis of the "+" layout; with them only the reference length of U2, U3.
    ixx_kg_m2, iyy_kg_m2, izz_kg_m2 : principal moments of inertia (body FLU axes).
    jr_kg_m2 : J_r, rotor + propeller moment of inertia (gyroscopic term of (2a)-(2b)).
    thrust_coeff_n_s2 : b, thrust per squared rotor speed, N/(rad/s)^2.
    drag_coeff_nm_s2 : d, reaction torque per squared rotor speed, N·m/(rad/s)^2.
    gravity_m_s2 : g.
    omega_min_rad_s, omega_max_rad_s : per-rotor speed bounds of (4), rotors 1..4.
    rotor_positions_flu_m : (x, y) of rotors 1..4 in the body frame FLU (x forward, y left), m;
        ``None`` is the "+" layout at ℓ. Rotor axes are vertical (+z), the rotor plane holds the
        centre of gravity (a height offset gives no torque from vertical thrust).
    rotor_spin : +1 for a rotor turning counter-clockwise seen from above, −1 clockwise, rotors
        1..4 (the sign of PX4's CA_ROTORn_KM); two of each, as hover without yaw torque needs.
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
    rotor_positions_flu_m: tuple[tuple[float, float], ...] | None = None
    rotor_spin: tuple[int, int, int, int] = PAPER_ROTOR_SPIN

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
        if self.rotor_positions_flu_m is not None:
            object.__setattr__(self, "rotor_positions_flu_m",
                               _positions("rotor_positions_flu_m", self.rotor_positions_flu_m))
        object.__setattr__(self, "rotor_spin", _spins(self.rotor_spin))
        if self.rotor_positions_flu_m is None and self.rotor_spin == PAPER_ROTOR_SPIN:
            return  # the layout of (3): M is invertible for any ℓ, b, d > 0
        row_max = np.max(np.abs(self.mixer), axis=1, keepdims=True)
        sv = np.linalg.svd(self.mixer / np.where(row_max > 0.0, row_max, 1.0), compute_uv=False)
        if sv[-1] < _MIN_RCOND * sv[0]:
            raise ParamsError(
                "rotor_positions_flu_m", self.rotor_positions_flu_m,
                f"rotors that produce thrust, roll, pitch and yaw independently (M of (3) is "
                f"singular with spins {list(self.rotor_spin)}; e.g. rotors on one line)")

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
    def rotor_xy_flu_m(self) -> tuple[tuple[float, float], ...]:
        """(x, y) of rotors 1..4 in FLU, m: the given positions or the "+" layout of (3) at ℓ."""
        if self.rotor_positions_flu_m is not None:
            return self.rotor_positions_flu_m
        ell = self.arm_length_m
        return ((ell, 0.0), (0.0, ell), (-ell, 0.0), (0.0, -ell))

    @property
    def mixer(self) -> np.ndarray:
        """M of (3) (erratum 1: (3) is authoritative): [U1, U2, U3, U4] = M · Ω².

        Derived from the rotor geometry (module docstring); ``+ 0.0`` turns the −0.0 of a rotor
        on an axis into 0.0, so the default layout gives the paper's matrix bit for bit.
        """
        b, d, ell = self.thrust_coeff_n_s2, self.drag_coeff_nm_s2, self.arm_length_m
        if self.rotor_positions_flu_m is None and self.rotor_spin == PAPER_ROTOR_SPIN:
            # (3) as printed: what the derivation below gives for this layout, bit for bit
            # (tests/test_rotor_geometry.py), at half the cost (the model reads M every call).
            return np.array([[b, b, b, b], [0.0, b, 0.0, -b], [-b, 0.0, b, 0.0], [-d, d, -d, d]])
        xy = self.rotor_xy_flu_m
        return np.array(
            [
                [b, b, b, b],
                [b * (y / ell) + 0.0 for _, y in xy],  # τ_x / ℓ
                [b * (-x / ell) + 0.0 for x, _ in xy],  # τ_y / ℓ
                [-float(s) * d for s in self.rotor_spin],  # τ_z
            ]
        )

    @property
    def omega_r_coefficients(self) -> tuple[float, float, float, float]:
        """c with Ω_r = c · Ω (the gyroscopic rotor speed of (2)): −1 for a counter-clockwise
        rotor, +1 for a clockwise one, so the paper's layout gives Ω_r = −Ω1 + Ω2 − Ω3 + Ω4."""
        c = [-float(s) for s in self.rotor_spin]
        return (c[0], c[1], c[2], c[3])

    @property
    def is_paper_layout(self) -> bool:
        """True when M and Ω_r are those of (3) exactly: the closed forms that exploit the "+"
        layout (allocation, interval projection) apply."""
        if self.rotor_spin != PAPER_ROTOR_SPIN:
            return False
        if self.rotor_positions_flu_m is None:
            return True
        b, d = self.thrust_coeff_n_s2, self.drag_coeff_nm_s2
        paper = np.array([[b, b, b, b], [0.0, b, 0.0, -b], [-b, 0.0, b, 0.0], [-d, d, -d, d]])
        return bool(np.array_equal(self.mixer, paper))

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
        out["rotor_spin"] = list(self.rotor_spin)
        if self.rotor_positions_flu_m is None:
            del out["rotor_positions_flu_m"]  # the "+" layout at ℓ (TOML has no null)
        else:
            out["rotor_positions_flu_m"] = [list(p) for p in self.rotor_positions_flu_m]
        return out


def check_fault(rotor: int, fraction: float) -> None:
    """Validate a motor-fault declaration: rotor 1..4, remaining fraction 0..1."""
    if not isinstance(rotor, int) or isinstance(rotor, bool) or not 1 <= rotor <= NUM_ROTORS:
        raise ParamsError("rotor", rotor, "an integer 1..4 (rotor numbering of (3))")
    if not _is_finite_number(fraction) or not 0.0 <= float(fraction) <= 1.0:
        raise ParamsError("fraction", fraction, "a number in 0..1 (remaining share of Ω_max)")


def params_from_mapping(data: Mapping[str, Any], source: str | None = None) -> VehicleParams:
    """Build parameters from a mapping; unknown keys are rejected, missing ones take defaults.

    A scalar for ``omega_min_rad_s`` / ``omega_max_rad_s`` applies to all four rotors. Rotor
    positions may be given in FLU (``rotor_positions_flu_m``, our body frame) or, copied from
    PX4's CA_ROTORn_PX/PY, in FRD (``rotor_positions_frd_m``: y is negated), not both. A file
    that gives positions but no ``arm_length_m`` takes ℓ = the mean distance of the rotors from
    the centre (ℓ only scales U2, U3 then; the torques do not depend on it).
    """
    known = {f.name for f in dataclasses.fields(VehicleParams)} | {FRD_POSITIONS_KEY}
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
        if FRD_POSITIONS_KEY in values:
            if "rotor_positions_flu_m" in values:
                raise ParamsError(FRD_POSITIONS_KEY, values[FRD_POSITIONS_KEY],
                                  "give rotor positions once: rotor_positions_flu_m or "
                                  "rotor_positions_frd_m, not both")
            frd = _positions(FRD_POSITIONS_KEY, values.pop(FRD_POSITIONS_KEY))
            values["rotor_positions_flu_m"] = tuple((x, -y + 0.0) for x, y in frd)
        positions = values.get("rotor_positions_flu_m")
        if isinstance(positions, list):
            positions = values["rotor_positions_flu_m"] = _positions("rotor_positions_flu_m",
                                                                     positions)
        if positions is not None and "arm_length_m" not in values:
            values["arm_length_m"] = sum(math.hypot(x, y) for x, y in positions) / NUM_ROTORS
        if isinstance(values.get("rotor_spin"), list):
            values["rotor_spin"] = tuple(values["rotor_spin"])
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


def _positions(name: str, value: object) -> tuple[tuple[float, float], ...]:
    """Four (x, y) pairs of finite numbers (m), as a tuple of tuples of floats."""
    allowed = "four [x, y] pairs in m, rotors 1..4"
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (tuple, list)) or len(value) != NUM_ROTORS:
        raise ParamsError(name, value, allowed)
    out = []
    for i, pair in enumerate(value):
        if not isinstance(pair, (tuple, list)) or len(pair) != 2 \
                or not all(_is_finite_number(v) for v in pair):
            raise ParamsError(f"{name}[{i}]", pair, f"{allowed}: [x, y] as finite numbers")
        out.append((float(pair[0]), float(pair[1])))
    if any(math.hypot(x, y) == 0.0 for x, y in out):
        raise ParamsError(name, value, f"{allowed}, none at the centre (0, 0)")
    return tuple(out)


def _spins(value: object) -> tuple[int, int, int, int]:
    """Four spin signs ±1 (PX4's KM sign), two of each."""
    allowed = ("four values +1 (counter-clockwise seen from above, PX4 CA_ROTORn_KM > 0) or -1 "
               "(clockwise, KM < 0), two of each")
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (tuple, list)) or len(value) != NUM_ROTORS:
        raise ParamsError("rotor_spin", value, allowed)
    out = []
    for i, v in enumerate(value):
        if not _is_finite_number(v) or float(v) not in (1.0, -1.0):
            raise ParamsError(f"rotor_spin[{i}]", v, allowed)
        out.append(int(v))
    if out.count(1) != 2:
        raise ParamsError("rotor_spin", value, allowed)
    return (out[0], out[1], out[2], out[3])
