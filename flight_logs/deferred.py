"""Records written later: a producer notes each write (its log time already taken) and flushes
them, in call order, when it has time (in lockstep, after its output has gone out, so
the encoding overlaps the other process's turn). The controller's loop and the stub use it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

# A lockstep process also writes the file itself while it waits for its peer (a writer's
# ``write_queued``), this many records between two looks at its socket; its writer thread takes
# the records left longer than OWNER_DELAY_S (``owner_delay_s``: a process with no waits).
IDLE_WRITE_BATCH = 4
OWNER_DELAY_S = 0.25
# Batches written in one wait at most (~1 ms) before the process looks after its other duties
# (timeouts, repeats, a stop request): a backlog is written over several waits.
IDLE_WRITE_ROUNDS = 32


def receive_while_writing(receive: Callable[[float], Any], write: Callable[[], int],
                          timeout_s: float) -> Any:
    """Lockstep waiting: ``receive(0.0)`` what has arrived; while nothing has (None or False),
    ``write()`` a batch of queued records and look again; once nothing is left to write, wait
    in ``receive(timeout_s)``. After IDLE_WRITE_ROUNDS batches of a backlog it returns None
    without waiting, so the caller's own checks (timeouts, repeats, a stop request) run."""
    for _ in range(IDLE_WRITE_ROUNDS):
        got = receive(0.0)
        if got is not None and got is not False:
            return got
        if not write():
            return receive(timeout_s)
    return None


def share_writing(recorder: Any, enabled: bool) -> None:
    """Tell ``recorder``'s writer thread (if it has one) whether its producer writes in its
    waits: then the thread leaves it the records younger than OWNER_DELAY_S."""
    if hasattr(recorder, "owner_delay_s"):
        recorder.owner_delay_s = OWNER_DELAY_S if enabled else None


def write_while_idle(recorder: Any, max_items: int = IDLE_WRITE_BATCH) -> int:
    """Write up to ``max_items`` of ``recorder``'s queued records now; how many (0: none queued,
    or a recorder without a queue of its own). Exceptions propagate (callers count them)."""
    write = getattr(recorder, "write_queued", None)
    return 0 if write is None else int(write(max_items))


class DeferredWrites:
    """Noted writes, flushed in order; immediate when not ``enabled``.

    ``max_pending`` bounds what waits (a flood between two flushes writes through).
    ``on_error``: called with each exception a write raises during a flush, the rest are still
    written; None lets it propagate (a producer whose writes never raise).
    """

    def __init__(self, enabled: bool = True, max_pending: int | None = None,
                 on_error: Callable[[Exception], None] | None = None):
        self.enabled = enabled
        self.max_pending = max_pending
        self.on_error = on_error
        self._pending: list[tuple[Callable[..., Any], tuple[Any, ...]]] = []

    def __len__(self) -> int:
        return len(self._pending)

    def note(self, write: Callable[..., Any], *args: Any) -> None:
        """``write(*args)`` now if not enabled, else at the next :meth:`flush`."""
        if not self.enabled:
            write(*args)
            return
        self._pending.append((write, args))
        if self.max_pending is not None and len(self._pending) >= self.max_pending:
            self.flush()

    def flush(self) -> None:
        """Write what waits, in call order."""
        pending = self._pending
        if not pending:
            return
        self._pending = []
        for write, args in pending:
            if self.on_error is None:
                write(*args)
                continue
            try:
                write(*args)
            except Exception as exc:  # the log must never stop the producer
                self.on_error(exc)
