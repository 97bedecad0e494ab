"""The campaign spec: a TOML file read into frozen, validated dataclasses.

A campaign is the product missions × scenarios × controllers × fault schedules (the *cells*),
each flown ``seeds`` times; every run draws the plant from the ``[uncertainty]`` distributions.
Everything is checked when the file is read — unknown keys, distributions whose support leaves
the allowed range of their quantity, unknown missions, scenarios, controllers or backends — so a
mistake is one line naming the key before any run starts, not a failure on a worker an hour in.
``docs/campaigns.md`` describes every key; ``docs/campaigns/*.toml`` are examples.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nmpc_offboard.campaign.distributions import Distribution, parse_distribution
from nmpc_offboard.errors import ConfigFileError, ParamsError
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import REFERENCE_NAMES, Reference, read_reference_table, reference_from_name

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

KINDS: tuple[str, ...] = ("simulate", "sitl")
CONTROLLERS: tuple[str, ...] = ("nmpc", "lmpc", "pid")
SIM_SCENARIOS: tuple[str, ...] = ("deterministic", "resistant", "noisy", "disturbance")
SITL_SCENARIOS: tuple[str, ...] = ("deterministic", "resistant", "noisy")  # the stub's --scenario
# What each run kind's command flies by default: `simulate` the reference solver, `fly` rti-c.
DEFAULT_BACKEND = {"simulate": "ipopt", "sitl": "rti-c"}
MAX_SEEDS = 100_000
TINY = 5e-324  # the smallest positive float: "> 0" as a closed lower bound

# Uncertain quantities: key -> (nominal, low, high, what is allowed). Friction's nominal is the
# scenario's K_a, known only per cell (a relative spread needs no value to be checked).
_NOMINAL = VehicleParams()
_POSITIVE = (TINY, math.inf, "a number > 0")
UNCERTAIN: dict[str, tuple[float, float, float, str]] = {
    **{name: (float(getattr(_NOMINAL, name)), *_POSITIVE) for name in (
        "mass_kg", "arm_length_m", "ixx_kg_m2", "iyy_kg_m2", "izz_kg_m2", "thrust_coeff_n_s2",
        "drag_coeff_nm_s2")},
    "jr_kg_m2": (_NOMINAL.jr_kg_m2, 0.0, math.inf, "a number >= 0"),
    "inertia": (1.0, TINY, math.inf, "a factor > 0 on Ixx, Iyy and Izz together"),
    "omega_max_rad_s": (_NOMINAL.omega_max_rad_s[0], TINY, math.inf,
                        "a rotor speed > 0 rad/s (drawn for each rotor)"),
    "friction_xy_per_s": (1.0, 0.0, math.inf, "a friction K_a^x = K_a^y >= 0 (1/s)"),
    "friction_z_per_s": (1.0, 0.0, math.inf, "a friction K_a^z >= 0 (1/s)"),
}


@dataclass(frozen=True)
class Mission:
    """A reference to fly: a built-in name, or the rows of a CSV file (carried in the spec, so a
    worker on another machine needs no file)."""

    name: str
    table: tuple[tuple[float, ...], ...] = ()

    def reference(self) -> Reference:
        """The :class:`~nmpc_offboard.reference.Reference` this mission flies."""
        if not self.table:
            return reference_from_name(self.name)
        a = np.asarray(self.table, dtype=float)
        return Reference.from_table(self.name, a[:, 0], a[:, 1:])

    def key(self) -> dict[str, Any]:
        """Its identity in a run's key: the name, and the table's hash for a CSV file."""
        if not self.table:
            return {"name": self.name}
        digest = hashlib.sha256(json.dumps(self.table).encode()).hexdigest()
        return {"name": self.name, "sha256": digest}


@dataclass(frozen=True)
class ControllerSpec:
    """One controller of the comparison.

    Attributes
    ----------
    name : nmpc, lmpc or pid.
    label : its name in the tables and plots (default: name, with the backend for nmpc).
    backend : NMPC solver backend (nmpc only; default the run kind's, see DEFAULT_BACKEND).
    horizon : H_p (steps).
    max_tilt_rad : NMPC limit on |roll| and |pitch| (nmpc only; None: the command's default).
    lambda_du : NMPC slew weight (nmpc only; None: the command's default).
    """

    name: str
    label: str = ""
    backend: str | None = None
    horizon: int = 10
    max_tilt_rad: float | None = None
    lambda_du: float | None = None

    def __post_init__(self) -> None:
        from nmpc_offboard.control.ocp import BACKENDS

        if self.name not in CONTROLLERS:
            raise ParamsError("controllers.name", self.name, f"one of {', '.join(CONTROLLERS)}")
        if self.name != "nmpc":
            for key in ("backend", "max_tilt_rad", "lambda_du"):
                if getattr(self, key) is not None:
                    raise ParamsError(f"controllers.{key}", getattr(self, key),
                                      f"applies to nmpc only, not to {self.name}")
        if self.backend is not None and self.backend not in BACKENDS:
            raise ParamsError("controllers.backend", self.backend, f"one of {', '.join(BACKENDS)}")
        _check_int("controllers.horizon", self.horizon, 1, 200)
        if self.max_tilt_rad is not None and not (_number(self.max_tilt_rad)
                                                  and 0.0 < self.max_tilt_rad <= math.pi / 2):
            raise ParamsError("controllers.max_tilt_rad", self.max_tilt_rad, "radians in (0, π/2]")
        if self.lambda_du is not None and not (_number(self.lambda_du) and self.lambda_du >= 0.0):
            raise ParamsError("controllers.lambda_du", self.lambda_du, "a number >= 0")
        if not isinstance(self.label, str):
            raise ParamsError("controllers.label", self.label, "a string")
        if not self.label:
            label = self.name if self.backend is None else f"{self.name}-{self.backend}"
            object.__setattr__(self, "label", label)


@dataclass(frozen=True)
class FaultEvent:
    """A motor fault: from ``t_s`` (mission time) on, ``rotor`` keeps ``fraction`` of its Ω_max."""

    t_s: Distribution
    rotor: Distribution
    fraction: Distribution

    def __post_init__(self) -> None:
        self.t_s.check_support(0.0, math.inf, "a mission time >= 0 s")
        self.fraction.check_support(0.0, 1.0, "a remaining share of Ω_max in [0, 1]")
        if self.rotor.kind not in ("fixed", "choice") or not all(
                v == int(v) and 1 <= v <= 4 for v in self.rotor.values):
            raise ParamsError(self.rotor.field, self.rotor.as_spec(),
                              "a rotor 1..4, or { choice = [...] } of rotors 1..4")


@dataclass(frozen=True)
class FaultSchedule:
    """A named list of motor faults (none: a healthy vehicle)."""

    name: str
    events: tuple[FaultEvent, ...] = ()


@dataclass(frozen=True)
class SuccessCriteria:
    """When a run counts as a success: it flew to the end without diverging, its position RMSE
    stayed at most ``rmse_pos_max_m`` and its tilt at most ``max_tilt_rad``."""

    rmse_pos_max_m: float = 0.5
    max_tilt_rad: float = math.pi / 2

    def __post_init__(self) -> None:
        if not (_number(self.rmse_pos_max_m) and self.rmse_pos_max_m > 0.0):
            raise ParamsError("success.rmse_pos_max_m", self.rmse_pos_max_m, "a number > 0 (m)")
        if not (_number(self.max_tilt_rad) and 0.0 < self.max_tilt_rad <= math.pi):
            raise ParamsError("success.max_tilt_rad", self.max_tilt_rad, "radians in (0, π]")


@dataclass(frozen=True)
class LinkSpec:
    """Link faults of a ``sitl`` run (``sitl_stub.linkproxy`` between vehicle and controller);
    all zero: a direct link, no proxy."""

    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0

    def __post_init__(self) -> None:
        for key in ("loss", "duplicate", "reorder"):
            v = getattr(self, key)
            if not (_number(v) and 0.0 <= v <= 1.0):
                raise ParamsError(f"sitl.link.{key}", v, "a probability in [0, 1]")
        for key in ("latency_s", "jitter_s"):
            v = getattr(self, key)
            if not (_number(v) and 0.0 <= v <= 1.0):
                raise ParamsError(f"sitl.link.{key}", v, "seconds in [0, 1]")

    @property
    def faulty(self) -> bool:
        return any(getattr(self, k) > 0.0 for k in ("loss", "latency_s", "jitter_s", "duplicate", "reorder"))


@dataclass(frozen=True)
class SitlSpec:
    """Settings of the ``sitl`` run kind: link faults and the bound on one flight's wall time."""

    link: LinkSpec = field(default_factory=LinkSpec)
    timeout_s: float = 300.0

    def __post_init__(self) -> None:
        if not (_number(self.timeout_s) and 1.0 <= self.timeout_s <= 86_400.0):
            raise ParamsError("sitl.timeout_s", self.timeout_s, "seconds in [1, 86400]")


@dataclass(frozen=True)
class CampaignSpec:
    """A whole campaign (see the module docstring and docs/campaigns.md)."""

    name: str
    missions: tuple[Mission, ...]
    scenarios: tuple[str, ...]
    controllers: tuple[ControllerSpec, ...]
    kind: str = "simulate"
    seed: int = 0
    seeds: int = 1
    duration_s: float | None = None
    ts_s: float = 0.1
    uncertainty: tuple[Distribution, ...] = ()
    faults: tuple[FaultSchedule, ...] = (FaultSchedule("none"),)
    success: SuccessCriteria = field(default_factory=SuccessCriteria)
    sitl: SitlSpec = field(default_factory=SitlSpec)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ParamsError("kind", self.kind, f"one of {', '.join(KINDS)}")
        _check_int("seed", self.seed, 0, 2**63 - 1)
        _check_int("seeds", self.seeds, 1, MAX_SEEDS)
        if self.duration_s is not None and not (_number(self.duration_s) and self.duration_s > 0.0):
            raise ParamsError("duration_s", self.duration_s, "a number of seconds > 0")
        if not (_number(self.ts_s) and 0.0 < self.ts_s <= 1.0):
            raise ParamsError("ts_s", self.ts_s, "seconds in (0, 1]")
        scenarios = SIM_SCENARIOS if self.kind == "simulate" else SITL_SCENARIOS
        for i, name in enumerate(self.scenarios):
            if name not in scenarios:
                raise ParamsError(f"scenarios[{i}]", name, f"with kind {self.kind!r}, one of "
                                  + ", ".join(scenarios))
        for key, items in (("missions", self.missions), ("scenarios", self.scenarios),
                           ("controllers", self.controllers), ("faults", self.faults)):
            if not items:
                raise ParamsError(key, [], "at least one entry")
        _unique("controllers.label", [c.label for c in self.controllers])
        _unique("faults.name", [f.name for f in self.faults])
        _unique("missions", [m.name for m in self.missions])
        _unique("scenarios", list(self.scenarios))
        if self.kind == "sitl":
            for c in self.controllers:
                if c.name != "nmpc":
                    raise ParamsError("controllers.name", c.name, "kind 'sitl' flies the nmpc only "
                                      "(`nmpc-offboard fly`)")

    @property
    def cells(self) -> int:
        return len(self.missions) * len(self.scenarios) * len(self.controllers) * len(self.faults)

    @property
    def runs(self) -> int:
        return self.cells * self.seeds


TOP_KEYS = ("name", "kind", "seed", "seeds", "duration_s", "ts_s", "missions", "scenarios",
            "controllers", "uncertainty", "faults", "success", "sitl")


def load_spec(path: str | Path) -> CampaignSpec:
    """Read and check a campaign spec (TOML); CSV missions are read relative to its folder."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigFileError(str(p), f"cannot read the campaign spec ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ConfigFileError(str(p), "the campaign spec is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigFileError(str(p), f"not valid TOML ({exc})") from None
    try:
        return spec_from_mapping(data, p.parent, default_name=p.stem)
    except ParamsError as exc:
        raise ParamsError(exc.field, exc.value, exc.allowed, str(p)) from None


def spec_from_mapping(data: Mapping[str, Any], base_dir: Path = Path("."),
                      default_name: str = "campaign") -> CampaignSpec:
    """A :class:`CampaignSpec` from the parsed TOML; unknown keys are rejected."""
    _check_keys("", data, TOP_KEYS)
    kind = data.get("kind", "simulate")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ParamsError("name", name, "a non-empty string")
    controllers = tuple(_controller(i, c, kind) for i, c in enumerate(_list("controllers", data, [])))
    schedules = _list("faults", data, None)
    return CampaignSpec(
        name=name, kind=kind, seed=data.get("seed", 0), seeds=data.get("seeds", 1),
        duration_s=data.get("duration_s"), ts_s=data.get("ts_s", 0.1),
        missions=tuple(_mission(i, m, base_dir) for i, m in enumerate(_list("missions", data, ["paper"]))),
        scenarios=tuple(_list("scenarios", data, ["deterministic"])),
        controllers=controllers,
        uncertainty=_uncertainty(_table("uncertainty", data)),
        faults=(FaultSchedule("none"),) if schedules is None else tuple(
            _schedule(i, s) for i, s in enumerate(schedules)),
        success=SuccessCriteria(**_known("success", _table("success", data),
                                         ("rmse_pos_max_m", "max_tilt_rad"))),
        sitl=_sitl(_table("sitl", data), kind),
    )


def _mission(i: int, value: object, base_dir: Path) -> Mission:
    if not isinstance(value, str) or not value:
        raise ParamsError(f"missions[{i}]", value, "a built-in mission name or a CSV file")
    if not value.lower().endswith(".csv"):
        if value not in REFERENCE_NAMES:
            raise ParamsError(f"missions[{i}]", value, f"a built-in mission ({', '.join(REFERENCE_NAMES)}) "
                              "or a CSV file ending in .csv")
        return Mission(value)
    path = Path(value) if Path(value).is_absolute() else base_dir / value
    table = read_reference_table(path)
    return Mission(path.name, tuple(tuple(float(v) for v in row) for row in table))


def _controller(i: int, value: object, kind: object) -> ControllerSpec:
    keys = ("name", "label", "backend", "horizon", "max_tilt_rad", "lambda_du")
    table = _known(f"controllers[{i}]", value, keys)
    if "name" not in table:
        raise ParamsError(f"controllers[{i}].name", None, f"required: one of {', '.join(CONTROLLERS)}")
    try:
        spec = ControllerSpec(**table)
    except ParamsError as exc:
        raise ParamsError(exc.field.replace("controllers.", f"controllers[{i}]."), exc.value,
                          exc.allowed) from None
    if spec.name == "nmpc" and spec.backend is None and kind in DEFAULT_BACKEND:
        spec = ControllerSpec(**{**table, "backend": DEFAULT_BACKEND[str(kind)],
                                 "label": table.get("label", "nmpc")})
    return spec


def _uncertainty(table: Mapping[str, Any]) -> tuple[Distribution, ...]:
    out = []
    for key in sorted(table):  # sorted: the draws do not depend on the order keys are written
        if key not in UNCERTAIN:
            raise ParamsError(f"uncertainty.{key}", table[key],
                              f"unknown key; known keys: {', '.join(UNCERTAIN)}")
        nominal, low, high, allowed = UNCERTAIN[key]
        dist = parse_distribution(f"uncertainty.{key}", table[key])
        dist.check_support(low, high, allowed, nominal)
        out.append(dist)
    both = [k for k in ("ixx_kg_m2", "iyy_kg_m2", "izz_kg_m2") if k in table and "inertia" in table]
    if both:
        raise ParamsError(f"uncertainty.{both[0]}", table[both[0]],
                          "not with uncertainty.inertia, which already scales Ixx, Iyy and Izz")
    return tuple(out)


def _schedule(i: int, value: object) -> FaultSchedule:
    table = _known(f"faults[{i}]", value, ("name", "events"))
    name = table.get("name")
    if not isinstance(name, str) or not name:
        raise ParamsError(f"faults[{i}].name", name, "a non-empty string")
    events = table.get("events", [])
    if not isinstance(events, list):
        raise ParamsError(f"faults[{i}].events", events, "a list of { t_s, rotor, fraction } tables")
    out = []
    for j, ev in enumerate(events):
        where = f"faults[{i}].events[{j}]"
        e = _known(where, ev, ("t_s", "rotor", "fraction"))
        missing = [k for k in ("t_s", "rotor", "fraction") if k not in e]
        if missing:
            raise ParamsError(f"{where}.{missing[0]}", None, "required (a number or a distribution)")
        keys = ("t_s", "rotor", "fraction")
        out.append(FaultEvent(*(parse_distribution(f"{where}.{k}", e[k]) for k in keys)))
    return FaultSchedule(name, tuple(out))


def _sitl(table: Mapping[str, Any], kind: object) -> SitlSpec:
    if table and kind != "sitl":
        raise ParamsError("sitl", dict(table), "only with kind = \"sitl\"")
    t = _known("sitl", table, ("link", "timeout_s"))
    link = LinkSpec(**_known("sitl.link", t.get("link", {}),
                             ("loss", "latency_s", "jitter_s", "duplicate", "reorder")))
    return SitlSpec(link=link, **({"timeout_s": t["timeout_s"]} if "timeout_s" in t else {}))


# ---- small checks ---------------------------------------------------------------------------
def _check_keys(prefix: str, table: Mapping[str, Any], allowed: tuple[str, ...]) -> None:
    for key in table:
        if key not in allowed:
            raise ParamsError(f"{prefix}{key}", table[key], f"unknown key; known keys: {', '.join(allowed)}")


def _known(where: str, value: object, allowed: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ParamsError(where, value, f"a table with keys {', '.join(allowed)}")
    _check_keys(f"{where}.", value, allowed)
    return dict(value)


def _table(key: str, data: Mapping[str, Any]) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ParamsError(key, value, "a table")
    return value


def _list(key: str, data: Mapping[str, Any], default: list | None) -> list | None:
    value = data.get(key, default)
    if value is not None and not isinstance(value, list):
        raise ParamsError(key, value, "a list")
    return value


def _check_int(key: str, value: object, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise ParamsError(key, value, f"an integer {low}..{high}")


def _unique(key: str, names: list[str]) -> None:
    seen = set()
    for name in names:
        if name in seen:
            raise ParamsError(key, name, "names must be unique")
        seen.add(name)


def _number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
