"""Re-running a recorded flight's controller, or re-sending its traffic (``flight-log replay``).

Two uses of a controller log (``nmpc-offboard fly/demo --log``):

* ``flight-log replay FILE [--json]`` builds the estimator, NMPC, reference and offboard loop
  exactly as ``fly`` does from the options recorded in the log (:func:`replay_controller`),
  feeds the loop the recorded ``/mavlink/rx`` datagrams through a :class:`ReplayLink` and a
  :class:`ReplayClock`, and compares the setpoint frames it sends with the recorded ones
  (:func:`compare_setpoints`). In lockstep the ticks are driven by the vehicle's clock and every
  tick falls between the same two datagrams, so deterministic code reproduces its log bit for
  bit. Exit code 0 when identical, 1 when the setpoints differ.
* ``flight-log replay FILE --mavlink udpout:HOST:PORT [--speed X]`` re-sends the vehicle side of
  the flight (a controller log's ``/mavlink/rx`` or a stub log's ``/mavlink/tx``) with its
  recorded timing (log time, divided by X) through :mod:`nmpc_offboard.mavlink.transport`
  (:func:`resend_frames`), so a ground station can be pointed at a recorded flight. In lockstep
  a controller log stamps what it received with the control tick's time, so its frames go out in
  one burst per tick; a stub log stamps each frame with the vehicle's own instant.

The command line (``flight-log replay``, reached from ``flight_logs.cli`` through one lazy import)
and the rebuilding of a run's parts from its recorded ``fly`` options are in
:mod:`nmpc_offboard.cli.replay`; this module runs a loop it is given.
"""

from __future__ import annotations

import ipaddress
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flight_logs.topics import SETPOINT_MESSAGES
from nmpc_offboard.replay.source import (
    MAVLINK_RX,
    MAVLINK_TX,
    RUN_METADATA,
    Frame,
    RecordedRun,
    ReplayError,
    ReplayLink,
    read_frames,
    run_role,
)

# Fields of a setpoint message that are not the command (compared as bytes, not as values).
_NON_COMMAND_FIELDS = ("time_usec", "time_boot_ms", "target_system", "target_component")


# ---- re-running the controller ---------------------------------------------------------------------
@dataclass(frozen=True)
class SetpointComparison:
    """Recorded vs replayed setpoint frames, in order.

    ``identical``: the same number of frames, each byte for byte the same (sequence number, ids,
    payload; a signature aside). ``max_abs_diff``: the
    largest difference of a command field (normalised controls, rates, thrust, quaternion) over
    the frames both have; None when there is none to compare.
    """

    steps: int
    replayed_steps: int
    max_abs_diff: float | None
    identical: bool
    first_diff_step: int | None
    setpoint_message: str | None


@dataclass(frozen=True)
class ReplayResult:
    """What a re-run of the controller gave: the setpoint comparison and how the replayed run went."""
    comparison: SetpointComparison
    lockstep: bool
    exit_reason: str | None
    log_complete: bool
    rx_frames: int
    rx_frames_used: int
    ignored_config_keys: tuple[str, ...]
    wall_s: float

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self.comparison)
        out.update({k: v for k, v in asdict(self).items() if k != "comparison"})
        out["ignored_config_keys"] = list(self.ignored_config_keys)
        return out


def rerun_loop(run: RecordedRun, loop: Any, link: ReplayLink, ignored: tuple[str, ...] = ()
               ) -> ReplayResult:
    """Run ``loop`` (an offboard loop built as the recorded run was, on ``link``) over the
    recorded telemetry; compare the setpoints it sent with the recorded ones."""
    from nmpc_offboard.errors import LinkError

    t0 = time.perf_counter()
    try:
        summary = loop.run()
    except LinkError as exc:
        raise ReplayError(f"{run.path}: the replayed controller never heard the vehicle ({exc})") from None
    recorded = [f.data for f in run.tx()]
    replayed = link.sent
    if not run.complete:  # the log stops before the flight did: compare what it holds
        replayed = _setpoint_prefix(replayed, len(_decode_setpoints(recorded)))
    comparison = compare_setpoints(recorded, replayed)
    return ReplayResult(comparison, loop.config.lockstep, summary.get("exit_reason"), run.complete,
                        len(run.rx()), link.delivered, ignored, time.perf_counter() - t0)


def _setpoint_prefix(frames: Sequence[bytes], setpoints: int) -> list[bytes]:
    """The frames up to (and including) the ``setpoints``-th setpoint frame."""
    out: list[bytes] = []
    count = 0
    for frame in frames:
        if count >= setpoints:
            break
        out.append(frame)
        count += is_setpoint_frame(frame)
    return out


def _decode_setpoints(frames: Sequence[bytes]) -> list[tuple[bytes, Any]]:
    """(frame, message) of the setpoint frames among ``frames``, in order."""
    from nmpc_offboard.mavlink.codec import MavlinkCodec

    codec = MavlinkCodec(0, 0)
    out = []
    for frame in frames:
        for dm in codec.decode(frame):
            if dm.name in SETPOINT_MESSAGES:
                out.append((bytes(dm.frame), dm.msg))
    return out


def is_setpoint_frame(frame: bytes) -> bool:
    return bool(_decode_setpoints([frame]))


def _frame_key(frame: bytes) -> bytes:
    """A frame without what signing adds (flag, CRC over it, signature): seq, ids, msg id, payload.

    The replay does not sign (the key is not in the log), so a signed flight compares on this.
    """
    if frame[:1] != b"\xfd" or len(frame) < 12:
        return bytes(frame)
    return bytes(frame[1:2]) + bytes(frame[4:10 + frame[1]])


def setpoint_values(msg: Any) -> np.ndarray:
    """The command carried by a setpoint message, as one flat float vector."""
    values: list[float] = []
    for name in msg.get_fieldnames():
        if name in _NON_COMMAND_FIELDS:
            continue
        v = getattr(msg, name)
        values.extend(float(x) for x in (v if isinstance(v, (list, tuple)) else [v]))
    return np.asarray(values, dtype=float)


def compare_setpoints(recorded_frames: Sequence[bytes],
                      replayed_frames: Sequence[bytes]) -> SetpointComparison:
    """Compare the setpoint frames among two frame sequences, pairwise in order."""
    rec = _decode_setpoints(recorded_frames)
    rep = _decode_setpoints(replayed_frames)
    n = min(len(rec), len(rep))
    max_diff: float | None = None
    first: int | None = None
    for k in range(n):
        (fa, ma), (fb, mb) = rec[k], rep[k]
        va, vb = setpoint_values(ma), setpoint_values(mb)
        d = float(np.max(np.abs(va - vb))) if va.shape == vb.shape and va.size else math.inf
        max_diff = d if max_diff is None else max(max_diff, d)
        if first is None and (_frame_key(fa) != _frame_key(fb) or ma.get_type() != mb.get_type()):
            first = k
    if first is None and len(rec) != len(rep):
        first = n
    name = rec[0][1].get_type() if rec else (rep[0][1].get_type() if rep else None)
    if max_diff is not None and not math.isfinite(max_diff):
        max_diff = None  # different message types: no meaningful number
    return SetpointComparison(len(rec), len(rep), max_diff, first is None and bool(rec), first, name)


# ---- re-sending the vehicle's traffic ----------------------------------------------------------------
@dataclass(frozen=True)
class ResendResult:
    """What a re-send of a log's vehicle traffic did: frames and bytes sent, time, interruption."""
    source_topic: str
    frames: int
    frames_sent: int
    bytes_sent: int
    send_errors: int
    log_duration_s: float
    speed: float
    wall_s: float
    interrupted: bool

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def vehicle_frames(path: str | Path) -> tuple[str, list[Frame]]:
    """The vehicle-side traffic of a log: a controller's ``/mavlink/rx``, a stub's ``/mavlink/tx``."""
    from flight_logs.reader import open_log

    p = Path(path)
    with open_log(p) as log:
        role = run_role(p, log.metadata())
        topic = {"controller": MAVLINK_RX, "stub": MAVLINK_TX}.get(role)
        if topic is None:
            raise ReplayError(f"{p}: a {role!r} log; re-sending needs a controller or stub log")
        frames = read_frames(log, (topic,))
    if not frames:
        raise ReplayError(f"{p}: no {topic} frames to send")
    return topic, frames


def resend_frames(frames: Sequence[Frame], link: Any, speed: float, source_topic: str = "",
                  destination: str = "", sleep: Callable[[float], None] = time.sleep,
                  monotonic: Callable[[], float] = time.monotonic) -> ResendResult:
    """Send each frame at its recorded log time (relative to the first, divided by ``speed``).

    Bounded by the log's duration / speed; Ctrl-C stops it (``interrupted``). The first frame
    failing to go out (no such host) is a :class:`ReplayError`; later failures are counted.
    """
    if not (math.isfinite(speed) and speed > 0):
        raise ReplayError(f"--speed {speed}: expected a number > 0")
    t0_ns = frames[0].log_time_ns if frames else 0
    start = monotonic()
    sent = nbytes = errors = 0
    last_ns = t0_ns
    interrupted = False
    try:
        for f in frames:
            last_ns = max(last_ns, f.log_time_ns)  # file order; never go back in time
            wait_s = start + (last_ns - t0_ns) / 1e9 / speed - monotonic()
            if wait_s > 0:
                sleep(wait_s)
            if link.send(f.data) is False:
                if sent == 0:  # e.g. a host name that does not resolve: say so, do not try 1000 times
                    raise ReplayError(f"cannot send to {destination or 'the link'} (unknown host or "
                                      "unreachable network?)")
                errors += 1
                continue
            sent += 1
            nbytes += len(f.data)
    except KeyboardInterrupt:
        interrupted = True
    return ResendResult(source_topic, len(frames), sent, nbytes, errors, (last_ns - t0_ns) / 1e9, speed,
                        monotonic() - start, interrupted)


def open_udpout(spec: str) -> Any:
    """A sending link from ``udpout:HOST:PORT`` (bound on loopback for a loopback peer)."""
    from nmpc_offboard.mavlink.transport import open_link, parse_address

    scheme, sep, rest = spec.partition(":")
    if scheme != "udpout" or not sep:
        raise ReplayError(f"--mavlink {spec!r}: expected udpout:HOST:PORT, e.g. udpout:127.0.0.1:14550")
    host, _ = parse_address(rest)
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    return open_link(spec, bind=("127.0.0.1", 0) if loopback else ("0.0.0.0", 0))


__all__ = ["RUN_METADATA", "ReplayResult", "ResendResult", "SetpointComparison", "compare_setpoints",
           "rerun_loop", "resend_frames", "vehicle_frames"]
