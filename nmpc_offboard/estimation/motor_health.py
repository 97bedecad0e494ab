"""Detecting a degraded rotor from telemetry: a reported speed that sticks below its command.

Why: a rotor that lost part of its maximum speed (a tired ESC, a sagging cell, a damaged motor)
is invisible while it is asked for less than what remains, and takes the vehicle down once the
controller asks for more without knowing (a rotor held at 70 % on a climb pitches the vehicle
over within a few tenths of a second). The vehicle reports the speeds it applies
(ACTUATOR_OUTPUT_STATUS, rad/s); compared with the commands sent, a rotor that stays *flat*
below its command while the command is above that level is saturated at a reduced maximum. The
offboard loop then re-contracts that rotor's bounds as for a declared fault.

The rule, per rotor i and per report at vehicle time τ (thresholds in :class:`MotorHealthConfig`):

* *candidates*: the commands that may be in force at τ — those sent in [τ − lookback, τ) and the
  newest one sent before that window (``lookback`` covers the link latency; 0 in lockstep,
  where a setpoint applies exactly at its step); no evidence before a command older than the
  window exists (until then the vehicle may still apply what was in force before);
* *evidence*: every candidate's Ω_i exceeds the reported Ω_i by more than the margin, and the
  report matches none of the recent commands on all four rotors (a report equal to an older
  command is a lost or late setpoint, not a saturated rotor);
* *detection*: an unbroken run of evidence reports spanning at least ``persist_s`` with at least
  ``min_reports`` reports, no gap above ``max_gap_s``, and the reported Ω_i flat over the run
  (max − min within ``flat``). The new maximum is the highest speed reported in the run (the
  rotor was seen to reach it, so the controller can count on it).

Why this never fires on a healthy rotor: without lag a healthy rotor reports its command
exactly (no deficit at all). With a first-order motor lag τ_m, a deficit above the margin m
makes the reported speed rise at m/τ_m at least, i.e. by m·persist/τ_m over the run; that
exceeds ``flat`` for every τ_m < m·persist/flat (0.36 s with the defaults, five times a slow
motor's; the tests fly lags up to 0.2 s and see it fire from 0.5 s on, as the bound says).
Latency and lost setpoints cannot make one either: the candidates include every command that
may be in force, and a report equal to a command sent is not evidence. Lost
reports only thin the run out (a gap above ``max_gap_s`` restarts it).

Faults are latched: a detected maximum is only ever lowered (a further loss), never raised again
(once the controller respects the new bound it never asks for more, so a recovery cannot be
seen). Numeric only: no I/O, no clock; times are the vehicle's clock in seconds.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.params import NUM_ROTORS

HISTORY_S = 1.0  # commands remembered: the lookback plus the match guard's reach
MAX_HISTORY = 256  # a second of commands at up to 250 Hz


@dataclass(frozen=True)
class MotorHealthConfig:
    """Thresholds of the detection rule (fractions are of the nominal Ω_max of the rotor).

    ``margin_fraction``: a deficit above this share of Ω_max (12 rad/s at 400) counts as
    evidence; a smaller one costs at most 6 % of that rotor's thrust, not worth a bound change.
    ``flat_fraction``: the reported speed stays within this share (2 rad/s) over the run; the
    no-lag-false-positive bound is τ_m < margin·persist/flat = 0.36 s (module docstring).
    ``persist_s`` / ``min_reports``: how long and on how many reports. 60 ms is four reports at
    50 Hz, so a rotor saturating from a setpoint on is found before the next 0.1 s step (a 70 %
    rotor on a climb pitches the vehicle by ~0.1 rad per period it goes unnoticed); with
    ``min_reports`` 3 one of them may be lost.
    ``max_gap_s``: a longer silence between two evidence reports restarts the run.
    ``match_tol_rad_s``: a report within this of a command (all rotors) is that command.
    """

    margin_fraction: float = 0.03
    flat_fraction: float = 0.005
    persist_s: float = 0.06
    min_reports: int = 3
    max_gap_s: float = 0.1
    match_tol_rad_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("margin_fraction", "flat_fraction", "persist_s", "max_gap_s", "match_tol_rad_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ParamsError(name, value, "a finite number > 0")
        if self.flat_fraction >= self.margin_fraction:
            raise ParamsError("flat_fraction", self.flat_fraction,
                              f"< margin_fraction ({self.margin_fraction})")
        if not isinstance(self.min_reports, int) or self.min_reports < 2:
            raise ParamsError("min_reports", self.min_reports, "an integer >= 2")


@dataclass(frozen=True)
class RotorDetection:
    """Rotor ``rotor`` (1..4) reaches only ``ceiling_rad_s`` = ``fraction`` of its nominal Ω_max.

    ``t_s`` is the vehicle time of the report that completed the evidence, ``first_evidence_t_s``
    that of the first report of the run, ``reports`` how many reports it had.
    """

    t_s: float
    rotor: int
    fraction: float
    ceiling_rad_s: float
    first_evidence_t_s: float
    reports: int

    def as_dict(self) -> dict[str, float | int]:
        return {"vehicle_t_s": self.t_s, "rotor": self.rotor, "fraction": self.fraction,
                "ceiling_rad_s": self.ceiling_rad_s, "first_evidence_vehicle_t_s": self.first_evidence_t_s,
                "evidence_reports": self.reports}


@dataclass
class _Run:
    """An unbroken run of evidence reports of one rotor: (t, reported Ω_i) pairs."""

    samples: list[tuple[float, float]] = field(default_factory=list)

    @property
    def span_s(self) -> float:
        return self.samples[-1][0] - self.samples[0][0] if self.samples else 0.0

    def spread(self, omega: float) -> float:
        values = [w for _, w in self.samples] + [omega]
        return max(values) - min(values)


class MotorHealth:
    """Detects rotors saturating below their nominal maximum; see the module docstring.

    ``omega_max_rad_s``: the nominal per-rotor maxima (fractions are reported against them).
    Feed every command sent (:meth:`command`) and every rotor-speed report (:meth:`report`);
    call :meth:`pause` while the reports do not reflect the commands (not flying, the vehicle's
    own loops in charge).
    """

    def __init__(self, omega_max_rad_s: Sequence[float], config: MotorHealthConfig | None = None):
        nominal = np.asarray(omega_max_rad_s, dtype=float)
        if nominal.shape != (NUM_ROTORS,) or not np.all(np.isfinite(nominal)) or np.any(nominal <= 0):
            raise ParamsError("omega_max_rad_s", list(omega_max_rad_s), "four finite speeds > 0")
        self.nominal_rad_s = nominal
        self.config = config or MotorHealthConfig()
        self.limit_rad_s = nominal.copy()  # what the detector believes each rotor can reach
        self.detections: list[RotorDetection] = []
        self.reports = 0
        self.evidence_reports = 0
        self._sent: deque[tuple[float, np.ndarray]] = deque(maxlen=MAX_HISTORY)
        self._runs = [_Run() for _ in range(NUM_ROTORS)]
        self._last_t_s = -math.inf

    @property
    def margin_rad_s(self) -> np.ndarray:
        return self.config.margin_fraction * self.nominal_rad_s

    @property
    def flat_rad_s(self) -> np.ndarray:
        return self.config.flat_fraction * self.nominal_rad_s

    def command(self, t_sent_s: float, omega_rad_s: Sequence[float] | np.ndarray) -> None:
        """A command was sent at vehicle time ``t_sent_s`` (non-finite ones are ignored)."""
        omega = np.array(omega_rad_s, dtype=float).reshape(-1)
        t = float(t_sent_s)
        if omega.shape != (NUM_ROTORS,) or not np.all(np.isfinite(omega)) or not math.isfinite(t):
            return
        if self._sent and t < self._sent[-1][0]:
            return  # the loop's clock never goes back; a command stamped earlier is a mistake
        self._sent.append((t, omega))
        while self._sent and self._sent[0][0] < t - HISTORY_S:
            self._sent.popleft()

    def pause(self) -> None:
        """Forget the runs in progress and the commands (the next reports start afresh)."""
        self._runs = [_Run() for _ in range(NUM_ROTORS)]
        self._sent.clear()

    def report(self, t_s: float, omega_rad_s: Sequence[float] | np.ndarray,
               lookback_s: float = 0.0) -> list[RotorDetection]:
        """The vehicle reported applying ``omega_rad_s`` at ``t_s``: the new detections (usually
        none). Reports not newer than the last, or not finite, are ignored."""
        t = float(t_s)
        w = np.array(omega_rad_s, dtype=float).reshape(-1)
        if w.shape != (NUM_ROTORS,) or not np.all(np.isfinite(w)) or not math.isfinite(t) \
                or t <= self._last_t_s:
            return []
        self._last_t_s = t
        self.reports += 1
        if self._matches_a_command(w):  # the usual case, and the cheaper test: first
            candidates = None
        else:
            lookback = max(0.0, float(lookback_s)) if math.isfinite(lookback_s) else 0.0
            candidates = self._candidates(t, lookback)
        if candidates is None:
            if any(run.samples for run in self._runs):
                self._runs = [_Run() for _ in range(NUM_ROTORS)]
            return []
        lowest = np.min(candidates, axis=0)
        evidence = lowest - w > self.margin_rad_s
        if np.any(evidence):
            self.evidence_reports += 1
        found = []
        for i in range(NUM_ROTORS):
            if not evidence[i]:
                self._runs[i] = _Run()
                continue
            detection = self._extend(i, t, float(w[i]))
            if detection is not None:
                found.append(detection)
        return found

    # ---- internals -------------------------------------------------------------------------
    def _candidates(self, t_s: float, lookback_s: float) -> np.ndarray | None:
        """The commands that may be in force at ``t_s`` (k, 4), or None when that is not known:
        without a command sent before the window, whatever was in force before the first one
        (the idle stream, another controller) may still be."""
        older = [omega for t_sent, omega in self._sent if t_sent < t_s - max(lookback_s, 1e-9)]
        if not older:
            return None
        inside = [omega for t_sent, omega in self._sent if t_s - lookback_s <= t_sent < t_s - 1e-9]
        return np.asarray([*inside, older[-1]])

    def _matches_a_command(self, w: np.ndarray) -> bool:
        """Whether the report equals (within the tolerance) a command sent in the history.

        Newest first: a healthy vehicle reports the command in force, usually the last one, so
        the test ends at its first comparison (it runs for every report, 50 per second)."""
        tol = self.config.match_tol_rad_s
        reported = w.tolist()
        for _, omega in reversed(self._sent):
            if max(abs(a - b) for a, b in zip(omega.tolist(), reported, strict=True)) <= tol:
                return True
        return False

    def _extend(self, i: int, t_s: float, omega: float) -> RotorDetection | None:
        cfg = self.config
        run = self._runs[i]
        if run.samples and (t_s - run.samples[-1][0] > cfg.max_gap_s
                            or run.spread(omega) > self.flat_rad_s[i]):
            run = self._runs[i] = _Run()  # a silence, or the speed still moves: start again here
        run.samples.append((t_s, omega))
        if run.span_s < cfg.persist_s - 1e-9 or len(run.samples) < cfg.min_reports:
            return None
        ceiling = max(w for _, w in run.samples)
        if ceiling >= self.limit_rad_s[i] - self.flat_rad_s[i]:
            return None  # already known (or within the flatness of the known limit)
        fraction = min(1.0, max(0.0, math.floor(ceiling / self.nominal_rad_s[i] * 1e4 + 1e-6) / 1e4))
        self.limit_rad_s[i] = fraction * self.nominal_rad_s[i]
        detection = RotorDetection(t_s, i + 1, fraction, float(self.limit_rad_s[i]), run.samples[0][0],
                                   len(run.samples))
        self.detections.append(detection)
        self._runs[i] = _Run()
        return detection
