"""What a faulty link does to each datagram: the fault settings and their seeded schedule.

:class:`FaultSchedule` decides, datagram by datagram and from its own seeded generator, whether
one is lost, duplicated, held back or delayed (latency ± jitter). The loopback proxy
(:mod:`sitl_stub.linkproxy`) applies it to real UDP; the virtual-clock harness of the tests
applies the same schedule in simulated time, so both see the same faults for the same seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

UP, DOWN = 0, 1  # UP: vehicle → controller (listen → target); DOWN: controller → vehicle
DIRECTION_NAMES = ("up", "down")


@dataclass(frozen=True)
class LinkFaults:
    """What the link does to each datagram (probabilities 0..1, times in seconds)."""

    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0  # delay = latency_s + U(−jitter_s, +jitter_s), never below 0
    duplicate: float = 0.0  # probability of a second copy (its own independent delay)
    reorder: float = 0.0  # probability that a datagram is held back by reorder_delay_s
    reorder_delay_s: float = 0.02

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"link fault {name} = {v!r}: expected a probability in [0, 1]")
        for name in ("latency_s", "jitter_s", "reorder_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"link fault {name} = {v!r}: expected seconds in [0, 60]")


@dataclass(frozen=True)
class Fate:
    """The copies of one datagram (their delays in s; none: lost) and whether it was held back."""

    delays_s: tuple[float, ...]
    held_back: bool


class FaultSchedule:
    """The seeded fate of every datagram: ``delays(direction, n)`` → one delay per copy.

    An empty list means dropped. Each direction has its own generator, so the schedule of one
    direction does not depend on how the traffic of the two interleaves.
    """

    def __init__(self, faults: LinkFaults, seed: int = 0):
        self.faults = faults
        self._rngs = [np.random.default_rng([int(seed), d]) for d in (UP, DOWN)]
        self._next = [0, 0]

    def fate(self, direction: int) -> Fate:
        """What happens to the next datagram of ``direction``."""
        self._next[direction] += 1
        f, rng = self.faults, self._rngs[direction]
        # A fixed number of draws per datagram keeps the stream aligned whatever the outcome.
        lost, dup, reord, j1, j2 = rng.random(5)
        if lost < f.loss:
            return Fate((), False)
        held = bool(reord < f.reorder)
        out = [self._delay(j1, held)]
        if dup < f.duplicate:
            out.append(self._delay(j2, False))
        return Fate(tuple(out), held)

    def delays(self, direction: int) -> list[float]:
        """Delays (s) of the copies of the next datagram of ``direction``; empty: dropped."""
        return list(self.fate(direction).delays_s)

    def _delay(self, u: float, held_back: bool) -> float:
        f = self.faults
        d = f.latency_s + (2.0 * u - 1.0) * f.jitter_s
        return max(0.0, d) + (f.reorder_delay_s if held_back else 0.0)
