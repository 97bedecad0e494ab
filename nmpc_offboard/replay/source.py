"""What a replay needs from a flight log, and the fake link and clock that play it back.

:func:`load_recorded_run` reads a controller log (``nmpc-offboard fly/demo --log``) into a
:class:`RecordedRun`: the recorded ``fly`` options (the ``run`` metadata's ``config``), the vehicle
parameters (attachment ``params.json``), the reference CSV when one was flown (attachment
``reference.csv``) and every raw frame of ``/mavlink/rx`` and ``/mavlink/tx`` in the order the
loop wrote them (file order: one writer thread, fed in call order, so rx and tx interleave
exactly as the loop saw and sent them).

:class:`ReplayLink` gives the offboard loop the recorded inbound datagrams. In lockstep it holds
each datagram back until the loop has sent as many frames as the recorded loop had sent before
receiving it, so every tick falls between the same two datagrams as in the flight; a withheld
datagram looks like a receive timeout, which advances the :class:`ReplayClock` (the only host
time the replayed loop sees). In real time it releases each datagram at its recorded wall-clock
time instead (approximate: the tick instants then depend on the host clock of the flight).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nmpc_offboard.errors import NmpcError

MAVLINK_RX = "/mavlink/rx"  # flight_logs.topics
MAVLINK_TX = "/mavlink/tx"
LOG_TOPIC = "/log"
RUN_METADATA = "run"
RUN_ENDED_LINE = "offboard run ended"  # the loop's last /log line (OffboardLoop.run)
ROLE_CONTROLLER = "controller"
PARAMS_ATTACHMENT = "params.json"
STUB_CONFIG_ATTACHMENT = "stub_config.json"
REFERENCE_ATTACHMENT = "reference.csv"
_MIN_TIMEOUT_S = 1e-3


class ReplayError(NmpcError, ValueError):
    """A log cannot be replayed (wrong role, missing configuration, no frames)."""


@dataclass(frozen=True)
class Frame:
    """One raw datagram of the log: ``direction`` "rx" (received by the logger) or "tx"."""

    direction: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


@dataclass(frozen=True)
class RecordedRun:
    """A controller log reduced to what the replay needs.

    ``config`` is the recorded ``fly`` options (argparse destinations → values); ``params`` the
    :meth:`VehicleParams.to_dict` form; ``reference_csv`` the bytes of the flown reference file
    (None for a built-in trajectory); ``frames`` rx and tx in the loop's order. ``complete`` is
    False when the log lacks the loop's final "offboard run ended" line (a killed run,
    recovered): its end is then not the flight's.
    """

    path: Path
    role: str
    config: dict[str, Any]
    params: dict[str, Any] | None
    reference_csv: bytes | None
    frames: tuple[Frame, ...] = field(repr=False)
    complete: bool = True

    @property
    def lockstep(self) -> bool:
        return bool(self.config.get("lockstep"))

    def rx(self) -> list[Frame]:
        return [f for f in self.frames if f.direction == "rx"]

    def tx(self) -> list[Frame]:
        return [f for f in self.frames if f.direction == "tx"]


def read_frames(log: Any, topics: Sequence[str]) -> list[Frame]:
    """Raw frames of ``topics`` in file order (the writer's order)."""
    present = [t for t in topics if t in log.topics()]
    if not present:
        return []
    return [Frame("rx" if m.topic == MAVLINK_RX else "tx", m.log_time_ns, m.publish_time_ns, m.data)
            for m in log.messages(present, log_time_order=False)]


def run_role(path: Path, metadata: dict[str, dict[str, str]]) -> str:
    """The role in a log's run metadata (``controller`` or ``stub``); :class:`ReplayError` without."""
    run = metadata.get(RUN_METADATA)
    if run is None or "role" not in run:
        raise ReplayError(f"{path}: no '{RUN_METADATA}' metadata with a role: not a flight log "
                          "written by nmpc-offboard or sitl-stub")
    return run["role"]


def load_recorded_run(path: str | os.PathLike[str]) -> RecordedRun:
    """Read a controller log; :class:`ReplayError` if it is not one, LogReadError if unreadable."""
    from flight_logs.reader import open_log

    p = Path(path)
    with open_log(p) as log:
        metadata = log.metadata()
        role = run_role(p, metadata)
        if role != ROLE_CONTROLLER:
            raise ReplayError(f"{p} is a {role} log; replay re-runs the controller, so it needs the "
                              "controller's log (nmpc-offboard fly/demo --log); to re-send a "
                              f"{role} log's traffic use --mavlink udpout:HOST:PORT")
        config = _recorded_config(p, metadata[RUN_METADATA])
        attachments = {a.name: a.data for a in log.attachments()}
        frames = tuple(read_frames(log, (MAVLINK_RX, MAVLINK_TX)))
        complete = any(str(payload.get("message", "")).startswith(RUN_ENDED_LINE)
                       for _, payload in log.payloads(LOG_TOPIC) if isinstance(payload, dict))
    params = _json_attachment(p, attachments, PARAMS_ATTACHMENT)
    if not any(f.direction == "rx" for f in frames):
        raise ReplayError(f"{p}: no {MAVLINK_RX} frames: nothing to replay")
    return RecordedRun(p, role, config, params, attachments.get(REFERENCE_ATTACHMENT), frames, complete)


def _recorded_config(path: Path, run: dict[str, str]) -> dict[str, Any]:
    text = run.get("config")
    if text is None:
        raise ReplayError(f"{path}: the '{RUN_METADATA}' metadata has no 'config' (the options the "
                          "controller ran with): this log cannot be replayed")
    try:
        config = json.loads(text)
    except ValueError:
        config = None
    if not isinstance(config, dict):
        raise ReplayError(f"{path}: the recorded 'config' is not a JSON object")
    return config


def _json_attachment(path: Path, attachments: dict[str, bytes], name: str) -> dict[str, Any] | None:
    if name not in attachments:
        return None
    try:
        value = json.loads(attachments[name])
    except ValueError:
        value = None
    if not isinstance(value, dict):
        raise ReplayError(f"{path}: attachment {name} is not a JSON object")
    return value


def logged_params(log: Any) -> Any:
    """The vehicle parameters a log records: the controller's ``params.json``, the
    stub's ``stub_config.json`` (its ``params``), else the defaults with the run's Ω_max
    (what the 3-D scene of a playback needs: the rotor geometry and limits)."""
    from nmpc_offboard.params import VehicleParams, params_from_mapping

    attachments = {a.name: a.data for a in log.attachments()}
    for name, key in ((PARAMS_ATTACHMENT, None), (STUB_CONFIG_ATTACHMENT, "params")):
        data = _json_attachment(log.path, attachments, name)
        if data is not None and (key is None or isinstance(data.get(key), dict)):
            return params_from_mapping(data if key is None else data[key], source=f"{log.path} ({name})")
    omega_max = log.metadata().get(RUN_METADATA, {}).get("omega_max_rad_s")
    if omega_max is None:
        return VehicleParams()
    try:
        return params_from_mapping({"omega_max_rad_s": json.loads(omega_max)})
    except (TypeError, ValueError, NmpcError):
        return VehicleParams()


def tick_grid_origin_ns(tick_publish_ns: Sequence[int], period_s: float, before_ns: int) -> int:
    """Wall time of a point of the recorded loop's tick grid, at or before ``before_ns``.

    A real-time loop ticks at ``start + k·period`` of its host clock and sends the setpoint a
    little later (the step's latency): the setpoint whose latency is least, modulo the period,
    marks the grid best. A replayed loop whose clock starts there ticks at the same instants.
    """
    if not tick_publish_ns:
        return before_ns
    period_ns = max(1, round(period_s * 1e9))
    t0 = tick_publish_ns[0]
    residuals = [((t - t0 + period_ns // 2) % period_ns) - period_ns // 2 for t in tick_publish_ns]
    grid = t0 + min(residuals)
    if grid > before_ns:
        grid -= -(-(grid - before_ns) // period_ns) * period_ns
    return grid


class ReplayClock:
    """Host time of a replayed loop: it only moves when the link says time has passed."""

    def __init__(self, start_s: float = 0.0, wall_start_ns: int = 0):
        self.now_s = float(start_s)
        self._wall_start_ns = int(wall_start_ns)

    def advance(self, dt_s: float) -> None:
        self.now_s += max(0.0, float(dt_s))

    def advance_to(self, t_s: float) -> None:
        self.now_s = max(self.now_s, float(t_s))

    def monotonic_s(self) -> float:
        return self.now_s

    def wall_ns(self) -> int:
        return self._wall_start_ns + round(self.now_s * 1e9)


class ReplayLink:
    """The recorded inbound datagrams as a :class:`nmpc_offboard.offboard.loop.Link`; keeps what is sent.

    ``lockstep`` True: datagram k is released once ``len(sent)`` reaches the number of frames the
    recorded loop had sent before it. False: released at its recorded publish (wall) time,
    measured from ``origin_ns`` (default: the first frame's), which is the clock's zero.
    """

    is_stream = False

    def __init__(self, frames: Sequence[Frame], clock: ReplayClock, lockstep: bool,
                 origin_ns: int | None = None):
        self.clock = clock
        self.lockstep = lockstep
        self.sent: list[bytes] = []
        self._rx: list[tuple[int, float, bytes]] = []
        t0 = origin_ns if origin_ns is not None else (frames[0].publish_time_ns if frames else 0)
        tx_before = 0
        for f in frames:
            if f.direction == "tx":
                tx_before += 1
            else:
                self._rx.append((tx_before, (f.publish_time_ns - t0) / 1e9, f.data))
        self._next = 0

    @property
    def delivered(self) -> int:
        return self._next

    @property
    def exhausted(self) -> bool:
        return self._next >= len(self._rx)

    def recv(self, timeout_s: float = 0.0) -> bytes | None:
        wait_s = max(float(timeout_s), _MIN_TIMEOUT_S)
        if self._next < len(self._rx):
            tx_before, at_s, data = self._rx[self._next]
            if self.lockstep and len(self.sent) >= tx_before:
                self._next += 1
                return data
            if not self.lockstep and at_s <= self.clock.now_s + wait_s:
                self.clock.advance_to(at_s)
                self._next += 1
                return data
        self.clock.advance(wait_s)
        return None

    def send(self, data: bytes) -> bool:
        self.sent.append(bytes(data))
        return True

    def close(self) -> None:
        """Nothing to release (no socket)."""

    def __enter__(self) -> ReplayLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
