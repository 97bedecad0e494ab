"""The one fake host clock of the tests and benchmarks: time moves only when told to."""

from __future__ import annotations


class FakeClock:
    """A host clock (:class:`nmpc_offboard.offboard.config.Clock`) that a test or a simulated
    link moves by hand (``t_s``, :meth:`advance`); called as a function it returns its time and
    then moves by ``tick_s`` (a Unix-time source for signing timestamps, say).

    Parameters
    ----------
    t_s : the start time (s).
    tick_s : how far each call moves it (s); 0 leaves it where it is.
    """

    def __init__(self, t_s: float = 100.0, tick_s: float = 0.0) -> None:
        self.t_s = float(t_s)
        self.tick_s = float(tick_s)

    def monotonic_s(self) -> float:
        """The current time (s)."""
        return self.t_s

    def wall_ns(self) -> int:
        """The current time as integer nanoseconds (log stamps)."""
        return int(self.t_s * 1e9)

    def advance(self, dt_s: float) -> float:
        """Move by ``dt_s`` seconds; the new time."""
        self.t_s += float(dt_s)
        return self.t_s

    def __call__(self) -> float:
        self.t_s += self.tick_s
        return self.t_s
