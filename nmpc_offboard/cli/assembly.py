"""``fly``'s options → the offboard loop's parts: the checks, the reference, the NMPC, the estimator
and the loop's settings. Shared by ``fly``, ``demo`` (for the controller it runs) and
``flight-log replay`` (which rebuilds a recorded run from its recorded options).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from nmpc_offboard.arguments import UsageError, parse_timed_fault
from nmpc_offboard.cli import show_build_log

# The estimator's process model per output mode (EstimatorConfig.inner_loop): behind the
# vehicle's own rate loop (SET_ATTITUDE_TARGET) the rotor speeds the NMPC planned are not what
# the vehicle applies, the commanded thrust and body rates are (docs/px4.md). Every output mode
# has a line.
INNER_LOOP_OF_OUTPUT: dict[str, str] = {"rotors": "rotors", "thrust-torque": "rotors", "rates": "rates",
                                         "attitude": "attitude"}


def check_fly_args(args: argparse.Namespace) -> None:
    """Usage errors in ``fly``'s numbers, before anything is built (one line each)."""
    def positive(option: str, value: float | None) -> None:
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"{option} {value}: expected a number > 0")

    positive("--duration", args.duration)
    positive("--rate", args.rate)
    positive("--ts", args.ts)
    positive("--heartbeat-timeout", args.heartbeat_timeout)
    positive("--arm-timeout", getattr(args, "arm_timeout", None))
    positive("--link-timeout", args.link_timeout)
    positive("--accel-noise", args.accel_noise)
    positive("--angular-noise", args.angular_noise)
    positive("--rate-time-constant", getattr(args, "rate_time_constant", None))
    if not (math.isfinite(args.slew_weight) and args.slew_weight >= 0):
        raise UsageError(f"--slew-weight {args.slew_weight}: expected a number >= 0")
    if args.horizon < 1:
        raise UsageError(f"--horizon {args.horizon}: expected an integer >= 1")
    if args.target_system is not None and not 1 <= args.target_system <= 255:
        raise UsageError(f"--target-system {args.target_system}: expected 1..255")
    if args.max_tilt is not None and not (math.isfinite(args.max_tilt) and 0 < args.max_tilt <= math.pi / 2):
        raise UsageError(f"--max-tilt {args.max_tilt}: expected radians in (0, π/2]")
    if args.baud is not None and args.baud <= 0:
        raise UsageError(f"--baud {args.baud}: expected a baud rate > 0, e.g. 57600")


def load_reference(args: argparse.Namespace) -> Any:
    """The reference to fly: ``--reference`` CSV, ``--trajectory`` NAME, or the paper's mission."""
    from nmpc_offboard.reference import load_reference_csv, paper_mission, reference_from_name

    if args.reference is not None:
        return load_reference_csv(args.reference)
    if args.trajectory is not None:
        return reference_from_name(args.trajectory)
    return paper_mission()


def build_controller(args: argparse.Namespace, params: Any) -> Any:
    """The NMPC of the options (horizon, period, tilt limit, slew weight, backend)."""
    from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig

    show_build_log()  # a first run that compiles says what and how long, on stderr
    config = NmpcConfig(ts_s=args.ts, horizon=args.horizon, max_tilt_rad=args.max_tilt,
                        lambda_du=float(args.slew_weight), backend=fly_backend(args))
    return Nmpc(config, params)


def fly_backend(args: argparse.Namespace) -> str:
    """The backend asked for, else the fastest (rti-c), with or without a declared motor fault
    (the real-time iteration converges the steps whose linearisation was wrong, so a climb with
    a rotor at 75 % holds; see control/solvers/rti.py)."""
    from nmpc_offboard.control.ocp import FLY_BACKEND

    return FLY_BACKEND if args.backend is None else str(args.backend)


def estimator_factory(args: argparse.Namespace, params: Any) -> Any:
    """``(profile, output) -> estimator``: what the loop builds once it knows the vehicle.

    ``--estimator auto`` (the default) is the profile's choice (the EKF for the stub, PX4's own
    estimate for PX4: docs/px4.md), ``--inner-loop auto`` the process model of the output flown.
    """
    def build(profile: Any, output: Any) -> Any:
        chosen = vars(args).copy()
        if chosen.get("estimator", "auto") == "auto":
            chosen["estimator"] = profile.estimator
        chosen["output"] = output.value
        return build_estimator(argparse.Namespace(**chosen), params)

    return build


def build_estimator(args: argparse.Namespace, params: Any) -> Any:
    """The estimator of the options: the EKF behind its telemetry bridge, or the telemetry itself
    (``--estimator auto`` here is the EKF: the vehicle is not known yet)."""
    from nmpc_offboard.offboard.telemetry import EkfEstimator, TelemetryEstimator

    if args.estimator == "telemetry":
        return TelemetryEstimator()
    from nmpc_offboard.estimation.config import EstimatorConfig
    from nmpc_offboard.estimation.ekf import Estimator

    config = EstimatorConfig(measurements=args.measurements, linear_accel_var_m2_s4=args.accel_noise,
                             angular_accel_var_rad2_s4=args.angular_noise, inner_loop=inner_loop(args),
                             **rate_time_constant(args))
    return EkfEstimator(Estimator(params, config), params)


def rate_time_constant(args: argparse.Namespace) -> dict[str, float]:
    """``--rate-time-constant`` as EstimatorConfig's keyword (none: the config's default)."""
    value = getattr(args, "rate_time_constant", None)
    return {} if value is None else {"rate_time_constant_s": float(value)}


def inner_loop(args: argparse.Namespace) -> str:
    """``--inner-loop``, or by the output mode (``auto``, the default; options without it too)."""
    chosen = str(getattr(args, "inner_loop", "auto"))
    if chosen != "auto":
        return chosen
    return INNER_LOOP_OF_OUTPUT[args.output] if args.output is not None else "rotors"


def offboard_config(args: argparse.Namespace, reference: Any) -> Any:
    """The loop's settings of the options (output, timing, handshake, timeouts, declared faults)."""
    from nmpc_offboard.control.output import OutputMode
    from nmpc_offboard.faults import MotorFault
    from nmpc_offboard.offboard.loop import OffboardConfig

    duration = args.duration if args.duration is not None else float(reference.duration_s)
    output = OutputMode.parse(args.output) if args.output is not None else None
    return OffboardConfig(output=output, frame=getattr(args, "frame", None), ts_s=args.ts,
                          horizon=args.horizon,
                          rate_hz=args.rate, duration_s=duration, arm=args.arm, lockstep=args.lockstep,
                          target_system=args.target_system, heartbeat_timeout_s=args.heartbeat_timeout,
                          telemetry_timeout_s=link_timeout_s(args), handback=args.handback,
                          arm_timeout_s=getattr(args, "arm_timeout", OffboardConfig.arm_timeout_s),
                          motor_faults=tuple(MotorFault(*parse_timed_fault(f, '--motor-fault'))
                                             for f in args.motor_fault),
                          detect_motor_faults=bool(getattr(args, "fault_detection", True)))


def link_timeout_s(args: argparse.Namespace) -> float:
    """``--link-timeout``, else 1 s (5 s in lockstep, where a busy vehicle may pause)."""
    if args.link_timeout is not None:
        return float(args.link_timeout)
    return 5.0 if args.lockstep else 1.0
