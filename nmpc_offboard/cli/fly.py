"""``nmpc-offboard [fly] --udp|--tcp HOST:PORT | --serial DEV``: the offboard bridge.

Telemetry → EKF → NMPC → setpoints.

The default subcommand. Builds the pieces (link, codec, estimator, NMPC, reference, recorder)
and hands them to :class:`~nmpc_offboard.offboard.loop.OffboardLoop`; SIGINT/SIGTERM ask the loop
to hand back (AUTO.LOITER or AUTO.LAND) and the log is closed. Exit codes: 0 when the flight
ended as planned (mission complete or stopped by a signal, control handed back), 1 when it
ended by a failure (link lost, handshake refused, vehicle took control back, no telemetry), 2 for
usage and connection errors (one line on stderr).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from nmpc_offboard.arguments import add_foxglove_option
from nmpc_offboard.cli import (
    UsageError,
    add_backend_option,
    add_params_option,
)
from nmpc_offboard.cli.assembly import (
    build_controller,
    check_fly_args,
    estimator_factory,
    load_reference,
    offboard_config,
)
from nmpc_offboard.cli.live import close_live_view, live_recorder, open_live_view, wait_for_viewer
from nmpc_offboard.control.output import OUTPUT_MODES
from nmpc_offboard.estimation.config import INNER_LOOPS, EstimatorConfig

ESTIMATORS = ("auto", "ekf", "telemetry")
# The NMPC's model has no friction or wind; the §5 "resistant" drag reaches ~6 m/s² at 1.5 m/s
# and an impulse in ż is a velocity step, so the EKF must allow large unmodelled accelerations or
# it lags (1.0: gated the telemetry out; 25: 1.29x simulate's RMSE on "disturbance"; 100: 1.07x).
EKF_ACCEL_VAR_M2_S4 = 100.0
# The §5 "noisy" angular-acceleration noise is held for a control period, not white: as white
# process noise of the paper's variance (0.05) the EKF lags the attitude; 0.5 measured 1.15x the
# RMSE of `simulate` on that scenario instead of 1.4x, and changes nothing on the others.
EKF_ANGULAR_VAR_RAD2_S4 = 0.5
EXIT_FAILED = 1
# Flying's default limit on |roll| and |pitch| (rad, ≈ 29°). The paper's ±π/2 (1a)-(1b) lets the
# NMPC pitch to 90° on a 1 m step (`simulate`, which reproduces the paper, keeps them): there
# the vertical thrust vanishes, one late or lost setpoint holds a full differential torque for a
# period, and through a lossy, laggy link the vehicle was lost (bench/lossy_seeds.py, README).
# 0.5 rad costs little tracking on the paper mission (RMSE 1.0 mm against 0.9 mm).
FLY_MAX_TILT_RAD = 0.5
# Flying's slew weight λ_Δu of (12)/(14) (the paper's, which `simulate` keeps, is 0.1). With 0.1
# the plan switches rotors between 0 and Ω_max from one period to the next; a command that lands
# 10-30 ms late then holds a full torque too long, and through a lossy, laggy link the vehicle
# reached 1-7 rad of tilt against a 0.5 rad limit. With 1.0 every seed of bench/lossy_seeds.py
# stayed within 0.7 rad, for 3 mm instead of 1 mm RMSE on the clean paper mission.
FLY_SLEW_WEIGHT = 1.0


def parse_max_tilt(text: str) -> float | None:
    """``--max-tilt RAD`` or ``none`` (the paper's ±π/2; None in NmpcConfig)."""
    if text.strip().lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected radians in (0, π/2] or 'none'") from None
    if not (math.isfinite(value) and 0 < value <= math.pi / 2):
        raise argparse.ArgumentTypeError(f"{text!r}: expected radians in (0, π/2] or 'none'")
    return value


def add_slew_weight_option(group: Any) -> None:
    """``--slew-weight W`` (λ_Δu) with flying's default (fly and demo)."""
    group.add_argument("--slew-weight", metavar="W", type=float, default=FLY_SLEW_WEIGHT,
                       help=f"NMPC slew weight λ_Δu of (12)/(14) (default {FLY_SLEW_WEIGHT:g}; the "
                       "paper's 0.1 tracks tighter but switches rotors between 0 and Ω_max)")


def add_max_tilt_option(group: Any) -> None:
    """``--max-tilt RAD|none`` with flying's default (fly and demo)."""
    group.add_argument("--max-tilt", metavar="RAD|none", type=parse_max_tilt, default=FLY_MAX_TILT_RAD,
                       help="NMPC limit on |roll| and |pitch| in rad (default "
                       f"{FLY_MAX_TILT_RAD:g}; 'none' restores the paper's ±π/2, with which the NMPC "
                       "pitches to 90° on a 1 m step)")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``fly`` (the default command) and its options to the subcommands."""
    p = sub.add_parser("fly", help="the offboard bridge: fly a MAVLink vehicle with the NMPC "
                       "(default command)",
                       description="Connect to a MAVLink vehicle (PX4-like, or the bundled "
                       "sitl-stub), run the EKF and the NMPC, and stream setpoints.")
    add_fly_arguments(p)


def add_fly_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``fly`` (the demo reuses them for the controller it runs)."""
    _add_link_options(p)
    _add_mission_options(p)
    _add_control_options(p)
    add_params_option(p)
    _add_output_options(p)


def _add_link_options(p: argparse.ArgumentParser) -> None:
    link = p.add_argument_group("link")
    where = link.add_mutually_exclusive_group()
    where.add_argument("--udp", metavar="HOST:PORT", default=None,
                       help="listen here for the vehicle, like a ground station (PX4 SITL sends to "
                       "127.0.0.1:14550)")
    where.add_argument("--tcp", metavar="HOST:PORT", default=None,
                       help="connect to the vehicle over TCP, like a ground station (PX4: port 5760)")
    where.add_argument("--serial", metavar="DEV", default=None,
                       help="serial device (e.g. /dev/ttyUSB0), with --baud")
    link.add_argument("--baud", metavar="N", type=int, default=57600, help="serial baud rate")
    link.add_argument("--signing-key", metavar="FILE", default=None,
                      help="MAVLink 2 signing key (32 raw bytes or 64 hex digits)")
    link.add_argument("--target-system", metavar="N", type=int, default=None,
                      help="the vehicle's system id; traffic from other systems is ignored "
                      "(default: the first vehicle heard)")
    link.add_argument("--heartbeat-timeout", metavar="S", type=float, default=10.0,
                      help="give up when no vehicle HEARTBEAT arrives within S s (default 10)")
    link.add_argument("--link-timeout", metavar="S", type=float, default=None,
                      help="no telemetry for S s (wall clock) = link lost: stop commanding "
                      "(default 1; 5 with --lockstep, where a busy vehicle may pause)")


def _add_mission_options(p: argparse.ArgumentParser) -> None:
    mission = p.add_argument_group("mission")
    src = mission.add_mutually_exclusive_group()
    src.add_argument("--reference", metavar="FILE.csv", default=None,
                     help="reference CSV with header t,x,y,z,psi (s, m ENU z up, rad)")
    src.add_argument("--trajectory", metavar="NAME", default=None,
                     help="built-in reference (default: paper); see `simulate --help`")
    mission.add_argument("--duration", metavar="S", type=float, default=None,
                         help="fly S s of mission, then hand back (default: the end of the reference)")
    mission.add_argument("--arm", action="store_true",
                         help="switch the vehicle to its offboard mode (PX4: OFFBOARD, ArduPilot: "
                         "GUIDED) and arm it (otherwise wait for a GCS or pilot to do it)")
    mission.add_argument("--arm-timeout", metavar="S", type=float, default=90.0,
                         help="ArduPilot refuses arming while its pre-arm checks fail (~40 s after "
                         "boot): retry every 1.5 s for up to S s, the reason on the status line "
                         "(default 90)")
    mission.add_argument("--handback", choices=("loiter", "land"), default="loiter",
                         help="mode requested when the mission ends or on SIGINT/SIGTERM (PX4: "
                         "AUTO.LOITER or AUTO.LAND; ArduPilot: LOITER or LAND)")


def _add_control_options(p: argparse.ArgumentParser) -> None:
    ctl = p.add_argument_group("control")
    ctl.add_argument("--output", choices=OUTPUT_MODES, default=None,
                     help="setpoints: rotors (HIL_ACTUATOR_CONTROLS), thrust-torque "
                     "(SET_ACTUATOR_CONTROL_TARGET), rates or attitude (SET_ATTITUDE_TARGET: body "
                     "rates + thrust, or attitude + feed-forward rates + thrust); default: the best "
                     "the vehicle obeys (the stub: rotors; PX4: attitude)")
    ctl.add_argument("--frame", choices=("start", "local"), default=None,
                     help="fly the mission in the vehicle's start frame (origin where the flight "
                     "begins, x along its heading, a take-off first if it starts in the air) or "
                     "the autopilot's local ENU frame (default: start on PX4, local on the stub, "
                     "which starts at the origin facing east)")
    ctl.add_argument("--rate", metavar="HZ", type=float, default=None,
                     help="control rate (default 1/Ts)")
    ctl.add_argument("--lockstep", action="store_true",
                     help="the vehicle advances one period per setpoint (sitl-stub --lockstep)")
    ctl.add_argument("--horizon", metavar="N", type=int, default=10, help="H_p (default 10)")
    ctl.add_argument("--ts", metavar="S", type=float, default=0.1, help="Ts in s (default 0.1)")
    add_max_tilt_option(ctl)
    add_slew_weight_option(ctl)
    ctl.add_argument("--motor-fault", metavar="T:ROTOR:FRACTION", action="append", default=[],
                     help="declare that ROTOR (1..4) keeps FRACTION of its Ω_max from mission "
                     "time T s: the NMPC flies with the reduced limits (repeatable)")
    ctl.add_argument("--no-fault-detection", dest="fault_detection", action="store_false",
                     help="do not detect degraded rotors from the vehicle's rotor-speed reports "
                     "(on by default with --output rotors: a rotor that stays flat below its "
                     "command gets its bounds re-contracted, as a declared fault)")
    add_backend_option(ctl)
    ctl.add_argument("--estimator", choices=ESTIMATORS, default="auto",
                     help="ekf, telemetry (the vehicle's own estimate, no filter) or auto (default: "
                     "ekf on the stub, telemetry on PX4, whose EKF2 output our EKF gates)")
    ctl.add_argument("--measurements", choices=("full", "paper20"), default="full",
                     help="EKF measurement set: full telemetry, or the paper's (20)")
    ctl.add_argument("--inner-loop", choices=("auto", *INNER_LOOPS), default="auto",
                     help="EKF process model: what the vehicle applies; auto (default) by --output: "
                     "rotors (the rotor speeds, into (2)) or rates (the commanded thrust and body "
                     "rates through the vehicle's rate loop); hold: thrust only, no rotational input; "
                     "attitude: an attitude target through PX4's attitude and rate loops")
    ctl.add_argument("--rate-time-constant", metavar="S", type=float,
                     default=EstimatorConfig().rate_time_constant_s,
                     help="EKF rates/attitude process model: time constant of the vehicle's body-rate "
                     "response, "
                     f"s (default {EstimatorConfig().rate_time_constant_s:g}, the bundled stub's; "
                     "PX4 SIH: 0.07, docs/px4.md)")
    ctl.add_argument("--angular-noise", metavar="VAR", type=float, default=EKF_ANGULAR_VAR_RAD2_S4,
                     help="EKF process noise: variance of the unmodelled angular acceleration, "
                     f"rad²/s⁴ (default {EKF_ANGULAR_VAR_RAD2_S4:g})")
    ctl.add_argument("--accel-noise", metavar="VAR", type=float, default=EKF_ACCEL_VAR_M2_S4,
                     help="EKF process noise: variance of the unmodelled translational "
                     f"acceleration (friction, wind), m²/s⁴ (default {EKF_ACCEL_VAR_M2_S4:g})")


def _add_output_options(p: argparse.ArgumentParser) -> None:
    out = p.add_argument_group("output")
    out.add_argument("--log", metavar="DIR", default=None, help="record an MCAP flight log into DIR")
    add_foxglove_option(out, "the flight (the log's channels and a 3-D scene)", wait=True)
    out.add_argument("--quiet", action="store_true", help="no live status line")
    out.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    """Fly and print the summary (or one JSON object); exit 0 when it ended as planned, else 1."""
    summary = fly(args)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    elif not args.quiet:
        print_summary(summary, sys.stdout)
    if not summary["ok"]:
        print(f"nmpc-offboard: error: {summary['message']}", file=sys.stderr)
        return EXIT_FAILED
    return 0


class SystemClock:
    """The host's clocks: monotonic for deadlines, wall for log stamps."""
    def monotonic_s(self) -> float:
        return time.monotonic()

    def wall_ns(self) -> int:
        return time.time_ns()


def status_printer(quiet: bool) -> Callable[[str], None] | None:
    """One live line on stderr (rewritten in place on a terminal, a line every 5 s otherwise)."""
    if quiet:
        return None
    tty = sys.stderr.isatty()
    last = {"t": -math.inf, "phase": ""}

    def show(text: str) -> None:
        if tty:
            sys.stderr.write("\r" + text[:160].ljust(100))
            sys.stderr.flush()
            return
        phase = text.split(":", 1)[0]  # the loop's phase leads the line
        if time.monotonic() - last["t"] >= 5.0 or phase != last["phase"]:
            last["t"], last["phase"] = time.monotonic(), phase
            print(text, file=sys.stderr, flush=True)

    return show


@contextmanager
def stop_on_signals(request_stop: Callable[[], None]):
    """SIGINT/SIGTERM → ``request_stop()`` (the loop hands back); restores the handlers after."""
    previous = {}

    def handler(signum: int, frame: Any) -> None:
        request_stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def open_recorder(log_dir: str | None, args: argparse.Namespace, params: Any) -> Any:
    """The MCAP recorder of ``--log DIR`` with the run's metadata, or a NullRecorder without it."""
    from flight_logs import FlightLogWriter, NullRecorder

    if log_dir is None:
        return NullRecorder()
    config = {k: v for k, v in vars(args).items() if isinstance(v, (str, int, float, bool, type(None)))}
    metadata = {"command": "fly", "output": args.output, "lockstep": args.lockstep,
                "omega_max_rad_s": list(params.omega_max_rad_s), "config": config}
    attachments = {"params.json": json.dumps(params.to_dict()).encode()}
    if getattr(args, "reference", None) is not None:  # replay needs the file, not just its path
        with contextlib.suppress(OSError):  # unreadable: load_reference has already said so
            attachments["reference.csv"] = Path(args.reference).read_bytes()
    from flight_logs.errors import FlightLogError

    try:
        return FlightLogWriter.create(log_dir, role="controller", metadata=metadata, attachments=attachments)
    except FlightLogError as exc:  # unwritable directory: said before anything flies
        raise UsageError(f"--log {log_dir}: {exc}") from None


def warn(text: str) -> None:
    """One line on stderr for a problem that does not stop the flight (even with --quiet)."""
    lead = "\n" if sys.stderr.isatty() else ""  # after the live status line
    print(f"{lead}nmpc-offboard: warning: {text}", file=sys.stderr, flush=True)


def close_recorder(recorder: Any) -> str | None:
    """Close the flight log; why it failed (disk full, file deleted, ...) or None. Never raises:
    the flight is over and its summary must still come out."""
    try:
        recorder.close()
    except OSError as exc:  # flight_logs.LogWriteError is one
        return str(exc)
    return None


def fly(args: argparse.Namespace, link: Any = None, address: str | None = None) -> dict:
    """Build everything and fly; the summary dict. ``link`` may be given (the demo binds it)."""
    return fly_loop(args, link, address)[0]


def fly_loop(args: argparse.Namespace, link: Any = None, address: str | None = None,
             on_ready: Callable[[], None] | None = None) -> tuple[dict, Any]:
    """:func:`fly`, also returning the loop (its ``record`` has the per-step data).

    ``on_ready`` is called once the controller is built, just before listening for the vehicle
    (the demo starts the vehicle then, so the NMPC build does not count against its timeouts).
    """
    from nmpc_offboard.mavlink.codec import MavlinkCodec
    from nmpc_offboard.mavlink.signing import load_signing_key
    from nmpc_offboard.mavlink.transport import SerialLink, TcpLink, UdpLink, parse_address
    from nmpc_offboard.offboard.loop import OffboardLoop
    from nmpc_offboard.offboard.wire import CONTROLLER_COMPONENT_ID, CONTROLLER_SYSTEM_ID, OffboardWire
    from nmpc_offboard.params import load_params

    check_fly_args(args)
    tcp_peer = serial_device = bind = None
    if link is None:
        if args.udp is not None:
            bind = parse_address(args.udp)
        elif args.tcp is not None:
            tcp_peer = parse_address(args.tcp)
        elif args.serial:
            serial_device = args.serial
        else:
            raise UsageError("where is the vehicle? give --udp HOST:PORT (e.g. --udp 127.0.0.1:14550), "
                             "--tcp HOST:PORT or --serial DEV --baud N")
    params = load_params(args.params)
    reference = load_reference(args)
    key = load_signing_key(args.signing_key) if args.signing_key else None
    config = offboard_config(args, reference)
    controller = build_controller(args, params)
    estimator = estimator_factory(args, params)
    if bind is not None:
        link = UdpLink.listen(bind)
        address = f"udp {bind[0]}:{bind[1]}"
    elif tcp_peer is not None:  # connect once the NMPC is built: the vehicle is already up
        link = TcpLink(tcp_peer, connect_timeout_s=min(float(args.heartbeat_timeout), 10.0))
        address = link.address
    elif serial_device is not None:
        link = SerialLink(serial_device, int(args.baud))
        address = link.address
    codec = MavlinkCodec(CONTROLLER_SYSTEM_ID, CONTROLLER_COMPONENT_ID, signing_key=key)
    live = open_live_view(getattr(args, "foxglove", None), params, args.quiet)
    try:
        recorder = live_recorder(live, open_recorder(args.log, args, params))
    except BaseException:
        close_live_view(live)
        raise
    try:
        wait_for_viewer(live, getattr(args, "foxglove_wait", 0.0), args.quiet)
        wire = OffboardWire(codec, params, stream=bool(getattr(link, "is_stream", False)))
        loop = OffboardLoop(config, link, wire, estimator, controller, reference,
                            params, recorder, SystemClock(), on_status=status_printer(args.quiet),
                            address=address or "the link", on_warning=warn)
        if on_ready is not None:
            on_ready()
        with stop_on_signals(loop.request_stop):
            summary = loop.run()
        if not args.quiet and sys.stderr.isatty():
            sys.stderr.write("\n")
        summary["codec"] = codec.stats.as_dict()
        counters = getattr(loop.estimator, "counters", None)
        if isinstance(counters, dict):
            summary["estimator"] = {k: int(v) for k, v in counters.items()}
        summary["log"] = str(getattr(recorder, "path", None) or "") or None
        summary["reference"] = getattr(reference, "name", None)
    finally:
        close_error = close_recorder(recorder)
        live_stats = close_live_view(live)
        link.close()
    if live_stats is not None:
        summary["foxglove"] = live_stats
    if close_error is not None and summary.get("log_error") is None:
        summary["log_error"] = close_error  # failed while finishing the file
        warn(f"flight log incomplete: {close_error}")
    return summary, loop


def print_summary(s: dict, stream: Any) -> None:
    """Print a flight's summary as a few lines of text."""
    def f(v: Any, unit: str = "") -> str:
        return "n/a" if v is None else f"{v:.4g}{unit}"

    rmse, ms = s["rmse"], s["solve_ms"]
    print(f"{s['controller']} over MAVLink ({s['output']}, {'lockstep' if s['lockstep'] else 'real time'}): "
          f"{s['exit_reason']}, {s['steps']} steps, {f(s['sim_s'], ' s')} flown in {f(s['wall_s'], ' s')}",
          file=stream)
    print("  RMSE vs estimate " + "  ".join(f"{a}={f(rmse[a])}" for a in ("x", "y", "z", "psi"))
          + f"  pos={f(s['rmse_pos'], ' m')}", file=stream)
    print(f"  overruns {s['overruns']}, fallbacks {s['fallbacks']}, hover steps {s['hover_steps']}, "
          f"rotor-bound violations {s['rotor_bound_violations']}", file=stream)
    print(f"  step time median {f(ms['median'], ' ms')}, p99 {f(ms['p99'], ' ms')}, "
          f"max {f(ms['max'], ' ms')}; frames rx {s['frames_rx']}, tx {s['frames_tx']}", file=stream)
    live = s.get("foxglove")
    if live:
        print(f"  live view ws://{live['endpoint']}: {live['published']} messages published, "
              f"{live['dropped']} dropped (queue full)", file=stream)
    for fault in s.get("motor_faults", []):
        given_up = ", ".join(fault.get("given_up", [])) or "nothing"
        print(f"  motor fault ({fault.get('source', 'declared')}): rotor {fault['rotor']} at "
              f"{fault['fraction']:.0%} of Ω_max from t={fault['t_s']:.2f} s; given up at hover: {given_up}; "
              f"climb authority {f(fault.get('thrust_to_weight'))} × weight holding yaw, "
              f"{f(fault.get('thrust_to_weight_yaw_free'))} × giving yaw up", file=stream)
