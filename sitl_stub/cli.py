"""The ``sitl-stub`` command line: the only module of the stub that reads argv, prints and exits.

``sitl-stub --udp 127.0.0.1:14550`` sends telemetry to that address like PX4 SITL sends to a
ground station, and listens for the replies on its own port (``--bind``, default an ephemeral
port on 127.0.0.1). ``--udp-listen HOST:PORT`` takes the reverse role (bind there, answer
whoever talks first). The first line on stdout names the bound address, e.g.
``sitl-stub: listening on 127.0.0.1:40123, telemetry to 127.0.0.1:14550``; ``--ready-file F``
writes ``HOST:PORT`` of the bound address to F once the socket is open.
Errors: one line on stderr, exit code 2. SIGINT/SIGTERM stop cleanly (log closed), exit 0.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flight_logs.recorder import NullRecorder, Recorder
from nmpc_offboard.arguments import (
    OneLineArgumentParser,
    UsageError,
    add_foxglove_option,
    add_params_option,
    parse_timed_fault,
    print_error,
)
from nmpc_offboard.errors import NmpcError
from nmpc_offboard.faults import MotorFault
from nmpc_offboard.mavlink.signing import load_signing_key
from nmpc_offboard.mavlink.transport import UdpLink, parse_address
from nmpc_offboard.model import STATE_NAMES
from nmpc_offboard.params import load_params
from sitl_stub import __version__
from sitl_stub.clock import run_lockstep, run_realtime
from sitl_stub.config import (
    SCENARIOS,
    AutopilotConfig,
    Impulse,
    PhysicsConfig,
    SensorConfig,
    StubConfig,
)
from sitl_stub.recording import close_recorder, open_recorder
from sitl_stub.vehicle import Vehicle

PROG = "sitl-stub"
EXIT_OK, EXIT_USAGE = 0, 2


def build_parser() -> argparse.ArgumentParser:
    """The ``sitl-stub`` command line, by option group."""
    p = OneLineArgumentParser(
        prog=PROG,
        description="A MAVLink SITL quadcopter (PX4-like on the wire) integrating the uncertain "
        "model (19) of the paper. Wind and initial position are ENU (x east, y north, z up).")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    _add_link_options(p)
    _add_world_options(p)
    _add_telemetry_options(p)
    _add_autopilot_options(p)
    _add_timing_options(p)
    return p


def _add_link_options(p: argparse.ArgumentParser) -> None:
    link = p.add_argument_group("link")
    link.add_argument("--udp", metavar="HOST:PORT", default=None,
                      help="send telemetry to this address (the GCS/offboard side), like PX4 SITL; "
                      "default 127.0.0.1:14550")
    link.add_argument("--bind", metavar="HOST:PORT", default="127.0.0.1:0",
                      help="local address of --udp (default: an ephemeral port on 127.0.0.1)")
    link.add_argument("--udp-listen", metavar="HOST:PORT", default=None,
                      help="reverse role: bind here and answer the first peer that talks")
    link.add_argument("--ready-file", metavar="FILE", default=None,
                      help="write HOST:PORT of the bound socket to FILE once it is open")
    link.add_argument("--signing-key", metavar="FILE", default=None,
                      help="MAVLink 2 signing key (32 raw bytes or 64 hex digits); unsigned, wrongly "
                      "signed and replayed frames are then rejected and counted")
    link.add_argument("--sysid", type=int, default=1, help="system id (default 1)")
    link.add_argument("--compid", type=int, default=1, help="component id (default 1)")


def _add_world_options(p: argparse.ArgumentParser) -> None:
    world = p.add_argument_group("physics and scenario")
    add_params_option(world)
    world.add_argument("--scenario", choices=sorted(SCENARIOS), default="deterministic",
                       help="§5 scenario: deterministic, resistant (K_a = 2.91, 2.91, 4.36 1/s) or "
                       "noisy (ω_i ~ N(0, 0.05) variance) (default deterministic)")
    world.add_argument("--friction", metavar="KX,KY,KZ", default=None,
                       help="friction K_a in 1/s, overriding the scenario's")
    world.add_argument("--noise-variance", type=float, metavar="VAR", default=None,
                       help="variance of the angular-acceleration noise ω_i (rad²/s⁴), overriding "
                       "the scenario's")
    world.add_argument("--noise-period", type=float, metavar="S", default=0.1,
                       help="ω_i is resampled every S seconds and held (default 0.1, the paper's T_s)")
    world.add_argument("--disturb", action="append", default=[], metavar="T:STATE:MAGNITUDE",
                       help="impulse added to a state at time T, e.g. 8.0:dz:0.5 adds 0.5 m/s to ż "
                       f"at t = 8 s; STATE one of {','.join(STATE_NAMES)}; repeatable")
    world.add_argument("--wind", metavar="VX,VY,VZ", default="0,0,0",
                       help="constant wind, ENU m/s (it acts through the friction K_a)")
    world.add_argument("--gust", type=float, metavar="SIGMA", default=0.0,
                       help="gust std (m/s per axis), a Gauss-Markov process added to the wind")
    world.add_argument("--gust-time-constant", type=float, metavar="S", default=2.0,
                       help="correlation time of the gust (default 2 s)")
    world.add_argument("--motor-fault", action="append", default=[], metavar="T:ROTOR:FRACTION",
                       help="from time T on, rotor 1..4 keeps FRACTION of its max speed; repeatable")
    world.add_argument("--motor-lag", type=float, metavar="TAU", default=0.0,
                       help="first-order motor time constant in s (default 0: none, as the paper)")
    world.add_argument("--physics-rate", type=float, metavar="HZ", default=500.0,
                       help="RK4 integration rate, >= 500 Hz (default 500)")
    world.add_argument("--initial-position", metavar="X,Y,Z", default="0,0,0",
                       help="start position ENU m (default 0,0,0 on the ground)")
    world.add_argument("--seed", type=int, default=0, help="random seed (default 0); runs are "
                       "deterministic per seed in lockstep")


def _add_telemetry_options(p: argparse.ArgumentParser) -> None:
    sensors = p.add_argument_group("telemetry")
    sensors.add_argument("--rate", type=float, metavar="HZ", default=50.0,
                         help="rate of ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ODOMETRY, "
                         "HIGHRES_IMU, ACTUATOR_OUTPUT_STATUS (default 50 Hz)")
    sensors.add_argument("--pos-noise", type=float, metavar="M", default=0.0, help="position noise σ")
    sensors.add_argument("--vel-noise", type=float, metavar="M_S", default=0.0, help="velocity noise σ")
    sensors.add_argument("--att-noise", type=float, metavar="RAD", default=0.0,
                         help="attitude noise σ (per Euler angle)")
    sensors.add_argument("--rate-noise", type=float, metavar="RAD_S", default=0.0,
                         help="body-rate noise σ")
    sensors.add_argument("--latency", type=float, metavar="S", default=0.0,
                         help="delay of the sensor messages (sim time; stamps stay the sample time)")


def _add_autopilot_options(p: argparse.ArgumentParser) -> None:
    ap = p.add_argument_group("autopilot")
    ap.add_argument("--offboard-timeout", type=float, metavar="S", default=1.0,
                    help="offboard-loss failsafe after S without setpoints (default 1.0, PX4's)")
    ap.add_argument("--failsafe-hold", type=float, metavar="S", default=2.0,
                    help="hold position this long after offboard loss, then land (default 2.0)")
    ap.add_argument("--max-rate", type=float, metavar="RAD_S", default=6.0,
                    help="body-rate setpoints are clamped to ±RAD_S (default 6)")


def _add_timing_options(p: argparse.ArgumentParser) -> None:
    timing = p.add_argument_group("timing and recording")
    timing.add_argument("--lockstep", action="store_true",
                        help="advance one --lockstep-period per received setpoint, then send the "
                        "period's telemetry and a SYSTEM_TIME end-of-step marker")
    timing.add_argument("--lockstep-period", type=float, metavar="S", default=0.1,
                        help="sim time per setpoint in lockstep (default 0.1 s)")
    timing.add_argument("--speed", type=float, metavar="FACTOR", default=1.0,
                        help="real-time mode: sim time runs FACTOR times the wall clock (default 1)")
    timing.add_argument("--duration", type=float, metavar="S", default=None,
                        help="stop after S seconds of sim time (in lockstep sim time only advances "
                        "with setpoints)")
    timing.add_argument("--log", metavar="DIR", default=None,
                        help="write an MCAP flight log (every frame, ground truth) into DIR")
    add_foxglove_option(timing, "the vehicle (its log's channels: ground truth, frames)")


def parse_vector(option: str, text: str) -> tuple[float, float, float]:
    """``A,B,C`` → three finite floats, or a one-line usage error naming the option."""
    parts = text.split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(abs(v) < float("inf") and v == v for v in values):
        raise UsageError(f"{option} {text!r}: expected three finite numbers A,B,C")
    return values  # type: ignore[return-value]


def parse_impulse(text: str) -> Impulse:
    """``--disturb T:STATE:MAGNITUDE`` → an :class:`Impulse`."""
    parts = text.split(":")
    try:
        t, state, mag = float(parts[0]), parts[1], float(parts[2])
        if len(parts) != 3:
            raise ValueError
        return Impulse(t, state, mag)
    except NmpcError as exc:
        raise UsageError(f"--disturb {text!r}: {exc}") from None
    except (ValueError, IndexError):
        raise UsageError(f"--disturb {text!r}: expected T:STATE:MAGNITUDE, e.g. 8.0:dz:0.5") from None


def parse_motor_fault(text: str) -> MotorFault:
    """``--motor-fault T:ROTOR:FRACTION`` → a :class:`~nmpc_offboard.faults.MotorFault`."""
    try:
        t, rotor, fraction = parse_timed_fault(text)
    except UsageError as exc:
        raise UsageError(str(exc).replace("--fault", "--motor-fault")) from None
    return MotorFault(t, rotor, fraction)


def config_from_args(args: argparse.Namespace) -> StubConfig:
    """The stub's configuration from its options (usage errors as one line)."""
    params = load_params(args.params)
    friction = None if args.friction is None else parse_vector("--friction", args.friction)
    if args.speed <= 0 or not args.speed < float("inf"):
        raise UsageError(f"--speed {args.speed!r}: must be a finite number > 0")
    physics = PhysicsConfig(
        params=params, scenario=args.scenario, friction_per_s=friction,
        noise_variance_rad2_s4=args.noise_variance, noise_period_s=args.noise_period,
        wind_enu_m_s=parse_vector("--wind", args.wind), gust_sigma_m_s=args.gust,
        gust_time_constant_s=args.gust_time_constant, motor_time_constant_s=args.motor_lag,
        physics_rate_hz=args.physics_rate, impulses=tuple(parse_impulse(t) for t in args.disturb),
        motor_faults=tuple(parse_motor_fault(t) for t in args.motor_fault),
        initial_position_enu_m=parse_vector("--initial-position", args.initial_position))
    sensors = SensorConfig(telemetry_rate_hz=args.rate, position_noise_m=args.pos_noise,
                           velocity_noise_m_s=args.vel_noise, attitude_noise_rad=args.att_noise,
                           rate_noise_rad_s=args.rate_noise, latency_s=args.latency)
    autopilot = AutopilotConfig(system_id=args.sysid, component_id=args.compid,
                                offboard_timeout_s=args.offboard_timeout,
                                failsafe_hold_s=args.failsafe_hold, max_body_rate_rad_s=args.max_rate)
    key = None if args.signing_key is None else load_signing_key(args.signing_key)
    return StubConfig(physics=physics, sensors=sensors, autopilot=autopilot, seed=args.seed,
                      lockstep_period_s=args.lockstep_period if args.lockstep else None,
                      signing_key=key,
                      unix_epoch_s=StubConfig.unix_epoch_s if args.lockstep else time.time())


def open_link(args: argparse.Namespace) -> UdpLink:
    """The UDP link of ``--udp`` (sending) or ``--udp-listen`` (waiting for a client)."""
    if args.udp is not None and args.udp_listen is not None:
        raise UsageError("--udp and --udp-listen are exclusive: choose one role")
    if args.udp_listen is not None:
        return UdpLink.listen(parse_address(args.udp_listen))
    return UdpLink.connect(parse_address(args.udp or "127.0.0.1:14550"), bind=parse_address(args.bind))


def run_metadata(args: argparse.Namespace, config: StubConfig) -> tuple[dict[str, Any], dict[str, bytes]]:
    """The log's run metadata and attachments: version, command line, configuration, parameters."""
    ph = config.physics
    meta = {
        "version": __version__, "argv": " ".join(sys.argv[1:]),
        "scenario": ph.scenario, "seed": config.seed, "lockstep_period_s": config.lockstep_period_s,
        "friction_per_s": list(ph.friction), "noise_variance": ph.noise_variance,
        "omega_max_rad_s": list(ph.params.omega_max_rad_s),
    }
    config_json = {"params": ph.params.to_dict(), "scenario": ph.scenario,
                   "friction_per_s": list(ph.friction), "noise_variance": ph.noise_variance,
                   "wind_enu_m_s": list(ph.wind_enu_m_s), "gust_sigma_m_s": ph.gust_sigma_m_s,
                   "impulses": [vars(i) for i in ph.impulses],
                   "motor_faults": [{"time_s": f.t_s, "rotor": f.rotor, "fraction": f.fraction}
                                    for f in ph.motor_faults],
                   "sensors": vars(config.sensors), "autopilot": vars(config.autopilot),
                   "seed": config.seed, "lockstep_period_s": config.lockstep_period_s}
    attachments = {"stub_config.json": json.dumps(config_json, indent=2).encode()}
    if args.params:
        attachments["params.toml"] = Path(args.params).read_bytes()
    return meta, attachments


def _write_ready_file(path: str, host: str, port: int) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    Path(tmp).write_text(f"{host}:{port}\n")
    os.replace(tmp, path)


def open_live_view(endpoint: tuple[str, int] | None) -> Any:
    """The live view of ``--foxglove`` (the log's channels; the 3-D scene is the controller's),
    or None; a port that cannot be served is a usage error."""
    if endpoint is None:
        return None
    from flight_logs.live import LiveView, LiveViewError

    try:
        view = LiveView(*endpoint, name=PROG)
    except LiveViewError as exc:
        raise UsageError(f"--foxglove {endpoint[0]}:{endpoint[1]}: {exc.reason}") from None
    print(f"{PROG}: live view on ws://{view.endpoint}", file=sys.stderr, flush=True)
    return view


def main(argv: Sequence[str] | None = None) -> int:
    """The ``sitl-stub`` entry point: run until SIGINT/SIGTERM (or --duration); exit 0, or 2 for bad input."""
    stop = {"flag": False}

    def on_signal(signum: int, frame: object) -> None:
        stop["flag"] = True

    try:
        args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
        config = config_from_args(args)
        link = open_link(args)
    except NmpcError as exc:
        return print_error(PROG, exc)
    recorder: Recorder = NullRecorder()
    log_error: list[str] = []

    def on_log_error(message: str) -> None:  # from the writer thread, once
        log_error.append(message)
        print(f"{PROG}: warning: flight log failed, the vehicle continues without it: {message}",
              file=sys.stderr, flush=True)

    view = None
    try:
        if args.log is not None:
            recorder = open_recorder(args.log, *run_metadata(args, config), on_error=on_log_error)
        view = open_live_view(args.foxglove)
        if view is not None:
            recorder = view.recorder(recorder)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
        ph = config.physics
        if (any(ph.wind_enu_m_s) or ph.gust_sigma_m_s > 0) and not any(ph.friction):
            print(f"{PROG}: warning: wind acts through the friction K_a, which is zero here; use "
                  "--scenario resistant or --friction", file=sys.stderr)
        lockstep = config.lockstep_period_s is not None
        clock_ns = None if lockstep else time.time_ns
        vehicle = Vehicle(config, recorder=recorder, log_clock_ns=clock_ns)
        host, port = link.local_address
        peer = "first peer" if link.peer is None else f"{link.peer[0]}:{link.peer[1]}"
        print(f"{PROG}: listening on {host}:{port}, telemetry to {peer}"
              f"{' (lockstep)' if lockstep else ''}", flush=True)
        if args.ready_file:
            _write_ready_file(args.ready_file, host, port)
        if lockstep:
            run_lockstep(vehicle, link, args.duration, lambda: stop["flag"])
        else:
            run_realtime(vehicle, link, args.speed, args.duration, lambda: stop["flag"])
        closed = close_recorder(recorder)
        stats = {**vehicle.stats(), "log_error": log_error[0] if log_error else closed}
        if view is not None:
            stats["foxglove"] = view.finish()
        print(f"{PROG}: stopped at t = {vehicle.t_s:.3f} s; {json.dumps(stats)}", file=sys.stderr)
        return EXIT_OK
    except NmpcError as exc:
        return print_error(PROG, exc)
    except KeyboardInterrupt:
        return EXIT_OK
    finally:
        close_recorder(recorder)  # again after an error: closing twice is a no-op
        if view is not None:
            view.finish()  # again after an error: closing twice is a no-op
        link.close()
