"""Distributions of a campaign spec: how one uncertain quantity is drawn for each run.

A spec writes a distribution as a number (a fixed value) or a one-key TOML table naming it::

    mass_kg = { relative = 0.2 }          # nominal × U(0.8, 1.2)
    ixx_kg_m2 = { uniform = [6e-3, 9e-3] }
    thrust_coeff_n_s2 = { normal = [3.13e-5, 1e-6] }   # truncated at mean ± 3 std
    rotor = { choice = [1, 2, 3, 4] }

Every distribution knows its support (the smallest and largest value it can draw), so a spec
is checked against the allowed range of each quantity once, when it is read, and never fails
on a worker halfway through a campaign. The normal is truncated at ±3 standard deviations for
that reason (rejection sampling: 0.3 % of the draws are redrawn).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nmpc_offboard.errors import ParamsError

KINDS: tuple[str, ...] = ("fixed", "uniform", "normal", "relative", "choice")
NORMAL_TRUNCATION_STD = 3.0


@dataclass(frozen=True)
class Distribution:
    """One uncertain quantity: ``kind`` with its ``values`` (see :data:`KINDS`).

    Attributes
    ----------
    kind : fixed (values = (v,)), uniform ((low, high)), normal ((mean, std), truncated at
        ±3 std), relative ((spread,): nominal × U(1 − spread, 1 + spread)) or choice (the
        values, drawn with equal probability).
    values : the parameters of the distribution.
    field : the spec key it belongs to, for error messages (e.g. ``uncertainty.mass_kg``).
    """

    kind: str
    values: tuple[float, ...]
    field: str = "value"

    def __post_init__(self) -> None:
        v = self.values
        if self.kind not in KINDS:
            raise ParamsError(self.field, {self.kind: list(v)}, f"a distribution: one of {', '.join(KINDS)}")
        if not v or not all(_finite(x) for x in v):
            raise ParamsError(self.field, {self.kind: list(v)}, "finite numbers")
        shapes = {"fixed": 1, "uniform": 2, "normal": 2, "relative": 1}
        want = shapes.get(self.kind)
        if want is not None and len(v) != want:
            form = {"fixed": "v", "uniform": "[low, high]", "normal": "[mean, std]",
                    "relative": "spread"}[self.kind]
            raise ParamsError(self.field, {self.kind: list(v)}, f"{self.kind} takes {form}")
        if self.kind == "uniform" and v[0] > v[1]:
            raise ParamsError(self.field, {"uniform": list(v)}, "uniform takes [low, high] with low <= high")
        if self.kind == "normal" and v[1] < 0.0:
            raise ParamsError(self.field, {"normal": list(v)}, "normal takes [mean, std] with std >= 0")
        if self.kind == "relative" and not 0.0 <= v[0] < 1.0:
            raise ParamsError(self.field, {"relative": v[0]}, "relative takes a spread in [0, 1)")

    def support(self, nominal: float = 1.0) -> tuple[float, float]:
        """The smallest and largest value a draw can take (``nominal`` scales ``relative``)."""
        v = self.values
        if self.kind == "uniform":
            return v[0], v[1]
        if self.kind == "normal":
            return v[0] - NORMAL_TRUNCATION_STD * v[1], v[0] + NORMAL_TRUNCATION_STD * v[1]
        if self.kind == "relative":
            ends = (nominal * (1.0 - v[0]), nominal * (1.0 + v[0]))
            return min(ends), max(ends)
        return min(v), max(v)

    def draw(self, rng: np.random.Generator, nominal: float = 1.0) -> float:
        """One value; always in :meth:`support`."""
        v = self.values
        if self.kind == "fixed":
            return float(v[0])
        if self.kind == "uniform":
            return float(rng.uniform(v[0], v[1]))
        if self.kind == "relative":
            return float(nominal * rng.uniform(1.0 - v[0], 1.0 + v[0]))
        if self.kind == "choice":
            return float(v[int(rng.integers(len(v)))])
        while True:
            z = float(rng.standard_normal())
            if abs(z) <= NORMAL_TRUNCATION_STD:
                return v[0] + v[1] * z

    def is_fixed(self) -> bool:
        """True when every draw gives the same value (no spread to study)."""
        lo, hi = self.support()
        return lo == hi

    def check_support(self, low: float, high: float, allowed: str, nominal: float = 1.0) -> None:
        """Raise :class:`ParamsError` naming the key unless every draw lies in [low, high]."""
        lo, hi = self.support(nominal)
        if lo < low or hi > high:
            raise ParamsError(self.field, self.as_spec(), f"{allowed}; this distribution reaches "
                              f"[{lo:.6g}, {hi:.6g}]")

    def as_spec(self) -> float | dict[str, object]:
        """The TOML form it was read from (numbers as floats)."""
        if self.kind == "fixed":
            return self.values[0]
        if self.kind == "relative":
            return {"relative": self.values[0]}
        return {self.kind: list(self.values)}


def parse_distribution(field: str, value: object) -> Distribution:
    """A :class:`Distribution` from its TOML form (a number or a one-key table)."""
    if _finite(value):
        return Distribution("fixed", (float(value),), field)  # type: ignore[arg-type]
    if not isinstance(value, dict) or len(value) != 1:
        raise ParamsError(field, value, "a number or a one-key table naming a distribution, e.g. "
                          "{ uniform = [0.5, 0.8] }; one of " + ", ".join(KINDS))
    (kind, args), = value.items()
    if kind not in KINDS:
        raise ParamsError(field, value, f"unknown distribution {kind!r}; one of {', '.join(KINDS)}")
    items: Sequence[object] = args if isinstance(args, list) else [args]
    if not items or not all(_finite(x) for x in items):
        raise ParamsError(field, value, f"{kind} takes finite numbers")
    return Distribution(kind, tuple(float(x) for x in items), field)  # type: ignore[arg-type]


def _finite(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
