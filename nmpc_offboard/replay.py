"""``flight-log replay``: re-run the controller on a recorded flight, or re-send its traffic.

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
  recorded timing (log time, divided by X) through :mod:`nmpc_offboard.transport`
  (:func:`resend_frames`), so a ground station can be pointed at a recorded flight. In lockstep
  a controller log stamps what it received with the control tick's time, so its frames go out in
  one burst per tick; a stub log stamps each frame with the vehicle's own instant.

``flight_logs.cli`` reaches :func:`main` through one lazy import; :func:`main` parses its own
arguments and prints its own one-line errors (exit code 2).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from nmpc_offboard.errors import NmpcError
from nmpc_offboard.replay_source import (
    MAVLINK_RX,
    MAVLINK_TX,
    RUN_METADATA,
    Frame,
    RecordedRun,
    ReplayClock,
    ReplayError,
    ReplayLink,
    load_recorded_run,
    load_run_reference,
    read_frames,
    run_role,
    tick_grid_origin_ns,
)

PROG = "flight-log replay"
EXIT_OK = 0
EXIT_DIFFERENT = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
SETPOINT_MESSAGES = ("HIL_ACTUATOR_CONTROLS", "SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET")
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


LEGACY_BACKEND = "ipopt"


def legacy_fly_defaults() -> dict[str, Any]:
    """``fly`` options newer than some logs, with the values those logs were flown with."""
    from nmpc_offboard.estimator_config import EstimatorConfig
    from nmpc_offboard.ocp import NmpcConfig

    return {"backend": LEGACY_BACKEND,
            "angular_noise": EstimatorConfig().angular_accel_var_rad2_s4,
            "fault_detection": False,  # rotor-fault detection came later
            "max_tilt": None,  # the paper's ±π/2 (fly's default is a tilt limit now)
            "slew_weight": NmpcConfig().lambda_du}  # the paper's λ_Δu (fly's default is larger)


def fly_options(run: RecordedRun, overrides: dict[str, Any] | None = None
                ) -> tuple[argparse.Namespace, tuple[str, ...]]:
    """``fly``'s options of the recorded run: its parser's defaults, then the recorded values.

    Returns the namespace and the recorded keys this ``fly`` does not know (ignored). The link,
    log and signing options are cleared: the replay has none of them.
    """
    from nmpc_offboard.cli.fly import add_fly_arguments

    parser = argparse.ArgumentParser(add_help=False)
    add_fly_arguments(parser)
    ns = parser.parse_args([])
    # A log recorded before an option existed flew what the code did then, not the option's
    # default of today: `--backend` (NmpcConfig's IPOPT then; rti-c now), `--angular-noise`
    # (EstimatorConfig's default then; 0.5 now), `--max-tilt` (±π/2 then; 0.5 rad now),
    # `--slew-weight` (the paper's 0.1 then; 1.0 now).
    for key, value in legacy_fly_defaults().items():
        setattr(ns, key, value)
    known = vars(ns)
    ignored = tuple(sorted(k for k in run.config if k not in known and k != "command"))
    unknown = sorted(set(overrides or {}) - set(known))
    if unknown:
        raise ReplayError(f"unknown fly option(s) to override: {', '.join(unknown)}")
    for key, value in {**run.config, **(overrides or {})}.items():
        if key in known:
            setattr(ns, key, value)
    ns.udp = ns.tcp = ns.serial = ns.signing_key = ns.log = None
    ns.quiet, ns.json = True, False
    return ns, ignored


def build_replay_loop(run: RecordedRun, overrides: dict[str, Any] | None = None
                      ) -> tuple[Any, ReplayLink, tuple[str, ...]]:
    """The offboard loop of the recorded run, on a :class:`ReplayLink`; built like ``fly``."""
    from flight_logs import NullRecorder
    from nmpc_offboard.cli.fly import _check, build_controller, build_estimator, offboard_config
    from nmpc_offboard.codec import MavlinkCodec
    from nmpc_offboard.offboard import OffboardLoop
    from nmpc_offboard.params import load_params, params_from_mapping
    from nmpc_offboard.wire import CONTROLLER_COMPONENT_ID, CONTROLLER_SYSTEM_ID, OffboardWire

    ns, ignored = fly_options(run, overrides)
    _check(ns)
    params = (params_from_mapping(run.params, source=f"{run.path} (params.json)") if run.params is not None
              else load_params(ns.params))
    reference = load_run_reference(run, ns)
    config = offboard_config(ns, reference)
    clock = ReplayClock()
    origin_ns = None
    if not config.lockstep:  # real time: start the clock on the recorded tick grid (approximate)
        first_ns = run.frames[0].publish_time_ns if run.frames else 0
        ticks_ns = [f.publish_time_ns for f in run.tx() if _is_setpoint_frame(f.data)]
        origin_ns = tick_grid_origin_ns(ticks_ns, config.period_s, first_ns)
    link = ReplayLink(run.frames, clock, config.lockstep, origin_ns)
    codec = MavlinkCodec(CONTROLLER_SYSTEM_ID, CONTROLLER_COMPONENT_ID)
    loop = OffboardLoop(config, link, OffboardWire(codec, params), build_estimator(ns, params),
                        build_controller(ns, params), reference, params, NullRecorder(), clock,
                        address=f"the log {run.path.name}")
    return loop, link, ignored


def replay_controller(run: RecordedRun, overrides: dict[str, Any] | None = None) -> ReplayResult:
    """Re-run the recorded flight's controller on its telemetry; compare the setpoints.

    ``overrides`` replaces recorded ``fly`` options (e.g. ``{"horizon": 8}``): a what-if run,
    which should then differ.
    """
    from nmpc_offboard.errors import LinkError

    t0 = time.perf_counter()
    try:
        loop, link, ignored = build_replay_loop(run, overrides)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, NmpcError):
            raise
        raise ReplayError(f"{run.path}: the recorded configuration cannot be rebuilt ({exc})") from None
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
        count += _is_setpoint_frame(frame)
    return out


def _decode_setpoints(frames: Sequence[bytes]) -> list[tuple[bytes, Any]]:
    """(frame, message) of the setpoint frames among ``frames``, in order."""
    from nmpc_offboard.codec import MavlinkCodec

    codec = MavlinkCodec(0, 0)
    out = []
    for frame in frames:
        for dm in codec.decode(frame):
            if dm.name in SETPOINT_MESSAGES:
                out.append((bytes(dm.frame), dm.msg))
    return out


def _is_setpoint_frame(frame: bytes) -> bool:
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
    from nmpc_offboard.transport import open_link, parse_address

    scheme, sep, rest = spec.partition(":")
    if scheme != "udpout" or not sep:
        raise ReplayError(f"--mavlink {spec!r}: expected udpout:HOST:PORT, e.g. udpout:127.0.0.1:14550")
    host, _ = parse_address(rest)
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    return open_link(spec, bind=("127.0.0.1", 0) if loopback else ("0.0.0.0", 0))


# ---- command line ------------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ReplayError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Re-run the controller on a controller log and compare the "
                "setpoints (exit 0 identical, 1 different), or re-send the vehicle-side traffic of a "
                "controller or stub log over UDP.")
    p.add_argument("file", metavar="FILE", help="an MCAP log of nmpc-offboard fly/demo --log (or, with "
                   "--mavlink, of sitl-stub --log)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--mavlink", metavar="udpout:HOST:PORT", default=None,
                   help="re-send the recorded vehicle traffic there instead of re-running")
    p.add_argument("--speed", metavar="X", type=float, default=None,
                   help="with --mavlink: X times the recorded pace (default 1)")
    return p


def _print_replay(path: str, r: ReplayResult, as_json: bool) -> None:
    if as_json:
        print(json.dumps(r.as_dict(), allow_nan=False))
        return
    c = r.comparison
    verdict = ("identical" if c.identical else
               f"DIFFERENT from setpoint {c.first_diff_step} (max |diff| {c.max_abs_diff})")
    print(f"{path}: {c.steps} recorded {c.setpoint_message} setpoints, {c.replayed_steps} replayed: "
          f"{verdict}; replay {r.exit_reason}, {r.rx_frames_used}/{r.rx_frames} rx frames, "
          f"{'lockstep' if r.lockstep else 'real time (approximate)'}, {r.wall_s:.2f} s"
          f"{'' if r.log_complete else '; the log ends before the flight did (compared what it holds)'}")


def run(args: argparse.Namespace) -> int:
    if args.mavlink is None:
        if args.speed is not None:
            raise ReplayError("--speed needs --mavlink udpout:HOST:PORT")
        result = replay_controller(load_recorded_run(args.file))
        _print_replay(args.file, result, args.json)
        return EXIT_OK if result.comparison.identical else EXIT_DIFFERENT
    speed = 1.0 if args.speed is None else args.speed
    if not (math.isfinite(speed) and speed > 0):
        raise ReplayError(f"--speed {args.speed}: expected a number > 0")
    topic, frames = vehicle_frames(args.file)
    with open_udpout(args.mavlink) as link:
        result = resend_frames(frames, link, speed, topic, args.mavlink)
    if args.json:
        print(json.dumps(result.as_dict(), allow_nan=False))
    else:
        print(f"{args.file}: sent {result.frames_sent}/{result.frames} {topic} frames "
              f"({result.bytes_sent} bytes) to {args.mavlink} over {result.wall_s:.2f} s"
              f"{' (interrupted)' if result.interrupted else ''}")
    return EXIT_INTERRUPTED if result.interrupted else EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """``flight-log replay`` entry point: exit 0 ok, 1 setpoints differ, 2 bad input, 130 Ctrl-C."""
    from flight_logs.errors import FlightLogError

    try:
        return run(build_parser().parse_args(list(sys.argv[1:] if argv is None else argv)))
    except (NmpcError, FlightLogError) as exc:
        print(f"flight-log: error: replay: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("flight-log: replay interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


__all__ = ["RUN_METADATA", "ReplayResult", "ResendResult", "SetpointComparison", "compare_setpoints",
           "main", "replay_controller", "resend_frames", "vehicle_frames"]
