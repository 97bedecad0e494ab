"""``flight-log replay``: re-run the controller on a recorded flight, or re-send its traffic.

The command line of :mod:`nmpc_offboard.replay` (``flight_logs.cli`` reaches :func:`main`
through one lazy import; :func:`main` parses its own arguments and prints its own one-line
errors, exit code 2), and the rebuilding of a recorded run's parts exactly as ``fly`` builds
them from the options recorded in the log.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from flight_logs import NullRecorder
from nmpc_offboard.arguments import add_foxglove_option, run_command
from nmpc_offboard.cli.assembly import (
    build_controller,
    check_fly_args,
    estimator_factory,
    load_reference,
    offboard_config,
)
from nmpc_offboard.cli.fly import add_fly_arguments
from nmpc_offboard.errors import NmpcError
from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.offboard.autopilot import PX4_STUB, AutopilotProfile
from nmpc_offboard.offboard.loop import OffboardLoop
from nmpc_offboard.offboard.wire import CONTROLLER_COMPONENT_ID, CONTROLLER_SYSTEM_ID, OffboardWire
from nmpc_offboard.params import load_params, params_from_mapping
from nmpc_offboard.reference import load_reference_csv
from nmpc_offboard.replay.rerun import (
    ReplayResult,
    is_setpoint_frame,
    open_udpout,
    rerun_loop,
    resend_frames,
    vehicle_frames,
)
from nmpc_offboard.replay.source import (
    REFERENCE_ATTACHMENT,
    RecordedRun,
    ReplayClock,
    ReplayError,
    ReplayLink,
    load_recorded_run,
    logged_params,
    tick_grid_origin_ns,
)

PROG = "flight-log replay"
EXIT_OK = 0
EXIT_DIFFERENT = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


LEGACY_BACKEND = "ipopt"


def legacy_fly_defaults() -> dict[str, Any]:
    """``fly`` options newer than some logs, with the values those logs were flown with."""
    from nmpc_offboard.control.ocp import NmpcConfig
    from nmpc_offboard.estimation.config import EstimatorConfig

    return {"backend": LEGACY_BACKEND,
            "angular_noise": EstimatorConfig().angular_accel_var_rad2_s4,
            "fault_detection": False,  # such logs flew without rotor-fault detection
            "max_tilt": None,  # the paper's ±π/2 (fly's default is a tilt limit)
            "inner_loop": "rotors",  # the EKF integrated the planned rotor speeds in every mode
            "slew_weight": NmpcConfig().lambda_du}  # the paper's λ_Δu (fly's default is larger)


def fly_options(run: RecordedRun, overrides: dict[str, Any] | None = None
                ) -> tuple[argparse.Namespace, tuple[str, ...]]:
    """``fly``'s options of the recorded run: its parser's defaults, then the recorded values.

    Returns the namespace and the recorded keys this ``fly`` does not know (ignored). The link,
    log and signing options are cleared: the replay has none of them.
    """
    parser = argparse.ArgumentParser(add_help=False)
    add_fly_arguments(parser)
    ns = parser.parse_args([])
    # A log recorded before an option existed flew what the code did then, not the option's
    # default of today: `--backend` (NmpcConfig's IPOPT then; rti-c now), `--angular-noise`
    # (EstimatorConfig's default then; 0.5 now), `--max-tilt` (±π/2 then; 0.5 rad now),
    # `--slew-weight` (the paper's 0.1 then; 1.0 now), `--inner-loop` (rotors then; by the
    # output mode now).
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


def recorded_profile(run: RecordedRun) -> AutopilotProfile | None:
    """The autopilot profile to replay with: chosen from the recorded HEARTBEAT as ``fly`` chose
    it (None), or, for a log recorded before ``fly`` chose profiles (it has no ``frame``
    option), the stub's: the only vehicle that flew every output mode then."""
    return None if "frame" in run.config else PX4_STUB


def build_replay_loop(run: RecordedRun, overrides: dict[str, Any] | None = None
                      ) -> tuple[Any, ReplayLink, tuple[str, ...]]:
    """The offboard loop of the recorded run, on a :class:`ReplayLink`; built like ``fly``."""
    ns, ignored = fly_options(run, overrides)
    check_fly_args(ns)
    params = (params_from_mapping(run.params, source=f"{run.path} (params.json)") if run.params is not None
              else load_params(ns.params))
    reference = load_run_reference(run, ns)
    config = offboard_config(ns, reference)
    clock = ReplayClock()
    origin_ns = None
    if not config.lockstep:  # real time: start the clock on the recorded tick grid (approximate)
        first_ns = run.frames[0].publish_time_ns if run.frames else 0
        ticks_ns = [f.publish_time_ns for f in run.tx() if is_setpoint_frame(f.data)]
        origin_ns = tick_grid_origin_ns(ticks_ns, config.period_s, first_ns)
    link = ReplayLink(run.frames, clock, config.lockstep, origin_ns)
    codec = MavlinkCodec(CONTROLLER_SYSTEM_ID, CONTROLLER_COMPONENT_ID)
    loop = OffboardLoop(config, link, OffboardWire(codec, params), estimator_factory(ns, params),
                        build_controller(ns, params), reference, params, NullRecorder(), clock,
                        address=f"the log {run.path.name}", profile=recorded_profile(run))
    return loop, link, ignored


def load_run_reference(run: RecordedRun, fly_args: Any) -> Any:
    """The reference the run flew: the attached CSV, a built-in trajectory, or the paper's."""
    if fly_args.reference is None:
        return load_reference(fly_args)
    if run.reference_csv is None:
        if Path(fly_args.reference).is_file():
            return load_reference_csv(fly_args.reference)
        raise ReplayError(f"{run.path}: the run flew the reference {fly_args.reference}, which is "
                          f"neither attached ({REFERENCE_ATTACHMENT}) nor readable here")
    with tempfile.TemporaryDirectory(prefix="nmpc-replay-") as tmp:
        csv_path = Path(tmp) / Path(str(fly_args.reference)).name
        csv_path.write_bytes(run.reference_csv)
        return load_reference_csv(csv_path)


def replay_controller(run: RecordedRun, overrides: dict[str, Any] | None = None) -> ReplayResult:
    """Re-run the recorded flight's controller on its telemetry; compare the setpoints.

    ``overrides`` replaces recorded ``fly`` options (e.g. ``{"horizon": 8}``): a what-if run,
    which should then differ.
    """
    try:
        loop, link, ignored = build_replay_loop(run, overrides)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, NmpcError):
            raise
        raise ReplayError(f"{run.path}: the recorded configuration cannot be rebuilt ({exc})") from None
    return rerun_loop(run, loop, link, ignored)


# ---- command line ------------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise ReplayError(message)


def build_parser() -> argparse.ArgumentParser:
    """The ``flight-log replay`` command line."""
    p = _Parser(prog=PROG, description="Re-run the controller on a controller log and compare the "
                "setpoints (exit 0 identical, 1 different), re-send the vehicle-side traffic of a "
                "controller or stub log over UDP, or play a log to Foxglove.")
    p.add_argument("file", metavar="FILE", help="an MCAP log of nmpc-offboard fly/demo --log (or, with "
                   "--mavlink, of sitl-stub --log)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--mavlink", metavar="udpout:HOST:PORT", default=None,
                   help="re-send the recorded vehicle traffic there instead of re-running")
    add_foxglove_option(p, "the log (at its recorded pace times --speed) instead of re-running",
                        wait=True)
    p.add_argument("--speed", metavar="X", type=float, default=None,
                   help="with --mavlink or --foxglove: X times the recorded pace (default 1)")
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


def play_to_foxglove(args: argparse.Namespace) -> int:
    """``--foxglove``: play the log to a live view (with the vehicle's scene) at its pace."""
    from flight_logs.playback import play_log
    from flight_logs.reader import open_log
    from nmpc_offboard.cli.live import close_live_view, open_live_view, wait_for_viewer

    if args.mavlink is not None:
        raise ReplayError("--foxglove and --mavlink are exclusive: play to Foxglove or re-send the traffic")
    speed = 1.0 if args.speed is None else args.speed
    if not (math.isfinite(speed) and speed > 0):
        raise ReplayError(f"--speed {args.speed}: expected a number > 0")
    with open_log(args.file) as log:
        view = open_live_view(args.foxglove, logged_params(log), quiet=False, name=PROG)
        try:
            result = play_log(log, view.sink, speed,
                              ready=lambda: wait_for_viewer(view, args.foxglove_wait, quiet=False, name=PROG))
        finally:
            stats = close_live_view(view)
    summary = {**dataclasses.asdict(result), "foxglove": stats}
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        print(f"{args.file}: played {result.messages} messages ({result.log_duration_s:.2f} s of log) "
              f"to ws://{stats['endpoint']} at {speed:g}x in {result.wall_s:.2f} s; "
              f"{stats['dropped']} dropped{' (interrupted)' if result.interrupted else ''}")
    return EXIT_INTERRUPTED if result.interrupted else EXIT_OK


def run(args: argparse.Namespace) -> int:
    """Re-run the controller on a log (exit 0 identical, 1 different), re-send or play its traffic."""
    if args.foxglove is not None:
        return play_to_foxglove(args)
    if args.mavlink is None:
        if args.speed is not None:
            raise ReplayError("--speed needs --mavlink udpout:HOST:PORT or --foxglove [HOST:]PORT")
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

    args_list = list(sys.argv[1:] if argv is None else argv)
    return run_command("flight-log", lambda: run(build_parser().parse_args(args_list)),
                       (NmpcError, FlightLogError), command="replay")


