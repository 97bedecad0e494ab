"""Playing a finished log into a live view at its recorded pace (``flight-log replay --foxglove``).

Each message goes to the view's sink at its log time relative to the first message, divided by
``speed`` (1: real time), with the channel and schema it has in the file: a layout made on the
log works on its playback, and the controller's scene is rebuilt from the records as it is in
flight.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from flight_logs.encoder import Mirror
from flight_logs.encoding import encode_json
from flight_logs.errors import UsageError
from flight_logs.reader import FlightLog

_MIN_SLEEP_S = 0.002  # closer messages go out together: a sleep per message would cost more


@dataclass(frozen=True)
class PlaybackResult:
    """How a playback went: messages handed to the view, the log's span, the pace, the wall time."""

    messages: int
    log_duration_s: float
    speed: float
    wall_s: float
    interrupted: bool


def play_log(log: FlightLog, sink: Mirror, speed: float = 1.0, ready: Callable[[], None] | None = None,
             should_stop: Callable[[], bool] = lambda: False, sleep: Callable[[float], None] = time.sleep,
             monotonic: Callable[[], float] = time.monotonic) -> PlaybackResult:
    """Hand every message of ``log`` to ``sink`` at its recorded pace times ``speed``.

    Every channel is declared first, then ``ready()`` is called (e.g. to wait for a viewer to
    subscribe) before the clock starts. Bounded by the log's duration / speed;
    ``should_stop()`` (checked between messages) or Ctrl-C ends it early (``interrupted``).
    """
    if not (math.isfinite(speed) and speed > 0):
        raise UsageError(f"--speed {speed}: expected a number > 0")
    for c in log.channels():  # advertised before the first message: a viewer can subscribe to all
        sink.declare(c.topic, c.message_encoding, c.schema_name,
                     None if c.schema is None else encode_json(c.schema), {})
    if ready is not None:
        ready()
    start = monotonic()
    first_ns = last_ns = None
    count = 0
    interrupted = False
    try:
        for m in log.messages():
            if should_stop():
                interrupted = True
                break
            if first_ns is None:
                first_ns = m.log_time_ns
            last_ns = max(last_ns or m.log_time_ns, m.log_time_ns)  # never go back in time
            wait_s = start + (last_ns - first_ns) / 1e9 / speed - monotonic()
            if wait_s >= _MIN_SLEEP_S:
                sleep(wait_s)
            sink.put(m.topic, m.log_time_ns, time.time_ns(), m.data)
            count += 1
    except KeyboardInterrupt:
        interrupted = True
    span_s = 0.0 if first_ns is None or last_ns is None else (last_ns - first_ns) / 1e9
    return PlaybackResult(count, span_s, speed, monotonic() - start, interrupted)
