"""The ``nmpc-offboard`` command line: the only place of the package that reads argv, prints
and exits.

Each subcommand lives in its own module of this package and exposes ``register(subparsers)``
and ``run(args) -> int``; :data:`SUBCOMMANDS` lists them. Without a subcommand the arguments
belong to ``fly`` (the offboard bridge), so ``nmpc-offboard --udp 127.0.0.1:14550`` works as
users expect.

Every deliberate error (:class:`~nmpc_offboard.errors.NmpcError`) and every usage error becomes
one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from nmpc_offboard import __version__
from nmpc_offboard.errors import NmpcError

PROG = "nmpc-offboard"

# name -> module (inside this package) implementing register()/run().
SUBCOMMANDS: dict[str, str] = {
    "bounds": "bounds",
    "simulate": "simulate",
    "fly": "fly",
    "demo": "demo",
    "bench": "bench",
}
DEFAULT_SUBCOMMAND = "fly"

EXIT_OK = 0
EXIT_USAGE = 2


class UsageError(NmpcError, ValueError):
    """A command-line argument is wrong."""


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2 (no usage dump)."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Nonlinear MPC with interval constraint satisfaction for quadcopters, "
        "as a MAVLink offboard controller.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineArgumentParser)
    for module in SUBCOMMANDS.values():
        # A subcommand whose module is not on this branch yet is left out, not fatal.
        if importlib.util.find_spec(f"{__name__}.{module}") is not None:
            importlib.import_module(f"{__name__}.{module}").register(sub)
    return parser


def single_threaded_blas() -> None:
    """One OpenBLAS thread, unless the user chose otherwise; before NumPy/SciPy load it.

    The controller's matrices are tiny (≤ 12×12): a BLAS thread pool only adds hand-offs, and on
    a busy 2-core machine SciPy's ``linalg.inv`` of the EKF's 6×6 innovation covariance took
    5-10 ms with the default pool instead of 9 µs (measured, issue 7). Child processes (the
    demo's stub) inherit the setting. No effect when NumPy was imported earlier (in-process use).
    """
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main(argv: Sequence[str] | None = None) -> int:
    single_threaded_blas()
    args_list = list(sys.argv[1:] if argv is None else argv)
    if (
        args_list
        and args_list[0] not in SUBCOMMANDS
        and args_list[0] not in ("-h", "--help", "--version")
        and DEFAULT_SUBCOMMAND in SUBCOMMANDS
    ):
        args_list.insert(0, DEFAULT_SUBCOMMAND)
    try:
        parser = build_parser()
        args = parser.parse_args(args_list)
        if args.command is None:
            parser.print_help()
            return EXIT_OK
        module = importlib.import_module(f"{__name__}.{SUBCOMMANDS[args.command]}")
        return int(module.run(args) or 0)
    except NmpcError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


def add_params_option(parser: argparse.ArgumentParser) -> None:
    """``--params FILE``: the vehicle parameters (TOML), on every command that flies or computes."""
    parser.add_argument("--params", metavar="FILE", default=None,
                        help="vehicle parameters as TOML (keys as VehicleParams fields); "
                        "default: the OS4 quadrotor of DESIGN.md §3")


def add_backend_option(parser: argparse.ArgumentParser, default: str | None = None) -> None:
    """``--backend NAME``: the NMPC solver backend (one of ``nmpc_offboard.ocp.BACKENDS``);
    ``default`` None means what flying uses (``ocp.FLY_BACKEND``, rti-c)."""
    from nmpc_offboard.ocp import BACKENDS, FLY_BACKEND

    default = FLY_BACKEND if default is None else default
    parser.add_argument("--backend", metavar="NAME", choices=BACKENDS, default=default,
                        help=f"NMPC solver backend: {', '.join(BACKENDS)} (default {default}; "
                        "-c backends compile C once and cache it)")


def show_build_log() -> None:
    """Code generation's messages (what it compiles, how long it took) go to stderr, once."""
    import logging

    log = logging.getLogger("nmpc_offboard.backends")
    if log.handlers:
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"{PROG}: %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)


def parse_fault(text: str, option: str = "--fault") -> tuple[int, float]:
    """``ROTOR:FRACTION`` → (rotor 1..4, remaining share 0..1)."""
    from nmpc_offboard.params import check_fault

    parts = text.split(":")
    if len(parts) != 2:
        raise UsageError(f"{option} {text!r}: expected ROTOR:FRACTION, e.g. 3:0.75")
    try:
        rotor, fraction = int(parts[0]), float(parts[1])
    except ValueError:
        raise UsageError(f"{option} {text!r}: ROTOR must be an integer 1..4 and FRACTION a "
                         "number 0..1") from None
    try:
        check_fault(rotor, fraction)
    except NmpcError as exc:
        raise UsageError(f"{option} {text!r}: {exc}") from None
    return rotor, fraction


def parse_timed_fault(text: str, option: str = "--fault") -> tuple[float, int, float]:
    """``T:ROTOR:FRACTION`` → (time s ≥ 0, rotor 1..4, remaining share 0..1)."""
    head, sep, rest = text.partition(":")
    try:
        t = float(head)
    except ValueError:
        t = float("nan")
    if not sep or not (t >= 0.0):
        raise UsageError(f"{option} {text!r}: expected T:ROTOR:FRACTION with T >= 0 s, e.g. 8:3:0.75")
    try:
        rotor, fraction = parse_fault(rest, option)
    except UsageError:
        raise UsageError(f"{option} {text!r}: expected T:ROTOR:FRACTION with ROTOR 1..4 and "
                         "FRACTION 0..1, e.g. 8:3:0.75") from None
    return t, rotor, fraction
