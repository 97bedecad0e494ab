"""Reference trajectories [x, y, z, ψ] (ENU, z up; heading continuous): the path planner of §4.1.

A :class:`Reference` is a function of time with a duration; the NMPC reads it through
:meth:`Reference.window` (H_p + 1 rows at t, t + Ts, ..., t + H_p·Ts). Past the end every
reference holds its last value, so a controller can keep flying after the mission.

Sources: the paper's mission (:func:`paper_mission`, the default), CSV files
(:func:`load_reference_csv`) and generators (hover, step, circle, figure-eight, and a fast
figure-eight with a heading sweep for controller comparisons). Headings are continuous and may
go beyond ±π (erratum 9); they are never wrapped here.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nmpc_offboard.errors import ConfigFileError, ParamsError

NREF = 4
CSV_HEADER = ("t", "x", "y", "z", "psi")
Sampler = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Reference:
    """A reference trajectory: ``sample(times) -> (N, 4)`` of [x_m, y_m, z_m, ψ_rad]."""

    name: str
    duration_s: float
    sampler: Sampler

    def sample(self, times_s: Sequence[float] | np.ndarray) -> np.ndarray:
        """Reference rows at the given times (s); times past the end hold the last value."""
        t = np.clip(np.atleast_1d(np.asarray(times_s, dtype=float)), 0.0, self.duration_s)
        out = np.asarray(self.sampler(t), dtype=float)
        return out.reshape(t.size, NREF)

    def window(self, t_s: float, ts_s: float, horizon: int) -> np.ndarray:
        """The (H_p + 1, 4) window a controller needs at time ``t_s`` (row 0 is the present)."""
        return self.sample(t_s + ts_s * np.arange(horizon + 1))

    @classmethod
    def from_table(cls, name: str, times_s: np.ndarray, values: np.ndarray) -> Reference:
        """Linear interpolation between rows (held before the first and after the last)."""
        t = np.asarray(times_s, dtype=float).copy()
        v = np.asarray(values, dtype=float).copy()
        if t.ndim != 1 or v.shape != (t.size, NREF) or t.size == 0:
            raise ValueError(f"table needs N times and (N, 4) values, got {t.shape}, {v.shape}")

        def sampler(tq: np.ndarray) -> np.ndarray:
            return np.column_stack([np.interp(tq, t, v[:, j]) for j in range(NREF)])

        return cls(name=name, duration_s=float(t[-1]), sampler=sampler)


# ---- steps ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StepEvent:
    """At ``t_s`` the component ``axis`` (0..3 = x, y, z, ψ) moves to ``value``."""

    t_s: float
    axis: int
    value: float


def minimum_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 0 → 1 on s in [0, 1] (zero velocity and acceleration at both ends)."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def step_sequence(name: str, start: Sequence[float], events: Sequence[StepEvent],
                  duration_s: float, blend_s: float = 0.0) -> Reference:
    """Piecewise-constant set points; each change blended over ``blend_s`` (0: a true step)."""
    start_arr = np.asarray(start, dtype=float).reshape(NREF)
    events = sorted(events, key=lambda e: e.t_s)

    def sampler(t: np.ndarray) -> np.ndarray:
        out = np.tile(start_arr, (t.size, 1))
        current = start_arr.copy()
        t_first, t_last = (float(t.min()), float(t.max())) if t.size else (0.0, -1.0)
        for ev in events:
            before = current[ev.axis]
            current[ev.axis] = ev.value
            # The control loop asks a short window every step: most events lie wholly before it
            # (blend done: the full change) or after it (none), which need no blend per sample.
            if t_last < ev.t_s:
                continue
            if t_first >= ev.t_s + blend_s and (blend_s > 0.0 or t_first >= ev.t_s):
                out[:, ev.axis] += ev.value - before
                continue
            lag = t - ev.t_s
            frac = minimum_jerk(lag / blend_s) if blend_s > 0.0 else (lag >= 0.0).astype(float)
            out[:, ev.axis] += (ev.value - before) * frac
        return out

    return Reference(name=name, duration_s=float(duration_s), sampler=sampler)


def paper_mission(blend_s: float = 1.0) -> Reference:
    """The mission of Figures 2-4: take-off, moves along x, y and z, and a heading turn.

    20 s long so that the disturbances of Figure 5 (k = 80 and k = 120 at Ts = 0.1 s, i.e. 8 s
    and 12 s) hit the vehicle while it holds position between the z move and the heading turn.
    Each set-point change is a minimum-jerk blend over ``blend_s`` (the path planner's job); 1 m
    moves keep the NMPC's tilt well inside ±π/2.
    """
    events = [
        StepEvent(0.0, 2, 1.0),  # take-off to 1 m
        StepEvent(2.0, 0, 1.0),  # move along x
        StepEvent(4.0, 1, 1.0),  # move along y
        StepEvent(6.0, 2, 2.0),  # climb along z
        StepEvent(14.0, 3, math.pi / 2),  # heading turn
    ]
    return step_sequence("paper", (0.0, 0.0, 0.0, 0.0), events, 20.0, blend_s)


# ---- generators -------------------------------------------------------------------------------
def hover_reference(position_m: Sequence[float] = (0.0, 0.0, 1.0), yaw_rad: float = 0.0,
                    duration_s: float = 10.0) -> Reference:
    """Hold one position and heading."""
    row = np.array([*position_m, yaw_rad], dtype=float)
    return Reference("hover", float(duration_s), lambda t: np.tile(row, (t.size, 1)))


def step_reference(axis: str = "x", amplitude: float = 1.0, t_step_s: float = 1.0,
                   duration_s: float = 6.0, altitude_m: float = 1.0) -> Reference:
    """A single true step of one component from hover at (0, 0, altitude)."""
    names = ("x", "y", "z", "psi")
    if axis not in names:
        raise ParamsError("axis", axis, f"one of {names}")
    start = (0.0, 0.0, altitude_m, 0.0)
    i = names.index(axis)
    return step_sequence(f"step-{axis}", start, [StepEvent(t_step_s, i, start[i] + amplitude)],
                         duration_s)


def circle_reference(radius_m: float = 1.0, period_s: float = 8.0, altitude_m: float = 1.0,
                     laps: float = 2.0) -> Reference:
    """A horizontal circle starting at the origin (heading fixed)."""
    omega = 2.0 * math.pi / period_s

    def sampler(t: np.ndarray) -> np.ndarray:
        return np.column_stack([radius_m * np.sin(omega * t), radius_m * (1.0 - np.cos(omega * t)),
                                np.full(t.size, altitude_m), np.zeros(t.size)])

    return Reference("circle", laps * period_s, sampler)


def _ramped_time(t: np.ndarray, ramp_s: float, path_s: float) -> np.ndarray:
    """τ(t) ∈ [0, path_s] whose rate τ' rises linearly 0 → 1 over ``ramp_s``, stays 1, and falls
    back to 0 over the last ``ramp_s``: a path started and ended at rest. It lasts
    path_s + ramp_s."""
    if ramp_s <= 0.0:
        return t
    end = path_s + ramp_s
    up = 0.5 * t**2 / ramp_s
    cruise = t - 0.5 * ramp_s
    down = path_s - 0.5 * (end - t) ** 2 / ramp_s
    return np.where(t < ramp_s, up, np.where(t > end - ramp_s, down, cruise))


def figure_eight_reference(size_m: float = 1.0, period_s: float = 10.0, altitude_m: float = 1.0,
                           laps: float = 2.0, heading_sweep_rad: float = 0.0, ramp_s: float = 0.0,
                           name: str = "figure8") -> Reference:
    """A lemniscate x = a sin ωτ, y = (a/2) sin 2ωτ; optional heading ψ = A sin ωτ.

    With ``ramp_s`` > 0 the path speeds up from rest over that time and slows down to rest over
    the last ``ramp_s`` (τ(t) of :func:`_ramped_time`): no jump to full speed at t = 0, no
    sudden stop at the end.
    """
    omega = 2.0 * math.pi / period_s
    path_s = laps * period_s
    if ramp_s > 0.5 * path_s:
        raise ParamsError("ramp_s", ramp_s, f"at most half the path time {0.5 * path_s} s")

    def sampler(t: np.ndarray) -> np.ndarray:
        phase = omega * _ramped_time(t, ramp_s, path_s)
        return np.column_stack([size_m * np.sin(phase), 0.5 * size_m * np.sin(2.0 * phase),
                                np.full(t.size, altitude_m), heading_sweep_rad * np.sin(phase)])

    return Reference(name, path_s + max(ramp_s, 0.0), sampler)


def fast_figure_eight_reference() -> Reference:
    """The aggressive comparison mission: 2 m figure-eight in 6 s (≈ 2.5 m/s, up to ≈ 5 m/s²)
    with a ±π/2 heading sweep, two laps, 2 s run-up from rest and 2 s run-out to rest (14 s)."""
    return figure_eight_reference(size_m=2.0, period_s=6.0, laps=2.0,
                                  heading_sweep_rad=math.pi / 2, ramp_s=2.0, name="figure8-fast")


_FACTORIES: dict[str, Callable[[], Reference]] = {
    "paper": paper_mission,
    "hover": hover_reference,
    "step": step_reference,
    "circle": circle_reference,
    "figure8": figure_eight_reference,
    "figure8-fast": fast_figure_eight_reference,
}
REFERENCE_NAMES: tuple[str, ...] = tuple(_FACTORIES)


def reference_from_name(name: str) -> Reference:
    """A named built-in reference (see :data:`REFERENCE_NAMES`); "paper" is the default."""
    if name not in _FACTORIES:
        raise ParamsError("trajectory", name, f"one of {', '.join(REFERENCE_NAMES)}")
    return _FACTORIES[name]()


# ---- CSV ----------------------------------------------------------------------------------------
def load_reference_csv(path: str | Path) -> Reference:
    """A reference from a CSV file with header ``t,x,y,z,psi`` (s, m ENU z up, rad).

    Times must be finite, ≥ 0 and strictly increasing; blank lines and lines starting with '#'
    are skipped. Values are interpolated linearly and held after the last row. Any malformed
    row raises :class:`ConfigFileError` naming its line.
    """
    p = Path(path)
    table = read_reference_table(p)
    return Reference.from_table(p.name, table[:, 0], table[:, 1:])


def read_reference_table(path: str | Path) -> np.ndarray:
    """The (N, 5) rows t, x, y, z, ψ of a reference CSV file, checked as
    :func:`load_reference_csv` describes (a campaign carries the rows to its workers)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigFileError(str(p), f"cannot read reference file ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ConfigFileError(str(p), "reference file is not UTF-8 text") from None
    rows: list[list[float]] = []
    header_seen = False
    for line_no, fields in enumerate(csv.reader(text.splitlines()), start=1):
        if not fields or not "".join(fields).strip() or fields[0].lstrip().startswith("#"):
            continue
        cells = [f.strip() for f in fields]
        if not header_seen:
            if tuple(c.lower() for c in cells) != CSV_HEADER:
                raise ConfigFileError(str(p), f"expected header {','.join(CSV_HEADER)}, got "
                                      f"{','.join(cells)!r}", line_no)
            header_seen = True
            continue
        rows.append(_parse_row(str(p), line_no, cells, rows[-1][0] if rows else None))
    if not header_seen:
        raise ConfigFileError(str(p), f"empty reference file (expected header {','.join(CSV_HEADER)})")
    if not rows:
        raise ConfigFileError(str(p), "no data rows after the header")
    return np.asarray(rows)


def _parse_row(path: str, line_no: int, cells: list[str], t_before: float | None) -> list[float]:
    if len(cells) != len(CSV_HEADER):
        raise ConfigFileError(path, f"expected {len(CSV_HEADER)} values (t,x,y,z,psi), got "
                              f"{len(cells)}", line_no)
    values = []
    for name, cell in zip(CSV_HEADER, cells, strict=True):
        try:
            v = float(cell)
        except ValueError:
            raise ConfigFileError(path, f"{name} = {cell!r} is not a number", line_no) from None
        if not math.isfinite(v):
            raise ConfigFileError(path, f"{name} = {cell!r} is not finite", line_no)
        values.append(v)
    if values[0] < 0.0:
        raise ConfigFileError(path, f"t = {values[0]} must be >= 0", line_no)
    if t_before is not None and values[0] <= t_before:
        raise ConfigFileError(path, f"t = {values[0]} must increase (previous row t = {t_before})",
                              line_no)
    return values
