"""The ``nmpc-offboard`` command line: the only place of the package that reads argv, prints
and exits.

Each subcommand lives in its own module of this package and exposes ``register(subparsers)``
and ``run(args) -> int``; :data:`SUBCOMMANDS` lists them. Without a subcommand the arguments
belong to ``fly`` (the offboard bridge), so ``nmpc-offboard --udp 127.0.0.1:14550`` works as
users expect.

Every deliberate error (:class:`~nmpc_offboard.errors.NmpcError`) and every usage error becomes
one line on stderr and exit code 2 (:func:`nmpc_offboard.arguments.run_command`).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys
from collections.abc import Sequence

from nmpc_offboard import __version__
from nmpc_offboard.arguments import (
    OneLineArgumentParser,
    UsageError,
    add_params_option,
    parse_fault,
    parse_timed_fault,
    run_command,
)

PROG = "nmpc-offboard"

# name -> module (inside this package) implementing register()/run().
SUBCOMMANDS: dict[str, str] = {
    "bounds": "bounds",
    "simulate": "simulate",
    "fly": "fly",
    "demo": "demo",
    "bench": "bench",
    "campaign": "campaign",
}
DEFAULT_SUBCOMMAND = "fly"

EXIT_OK = 0


def build_parser() -> argparse.ArgumentParser:
    """The ``nmpc-offboard`` command line: one subcommand per module of :data:`SUBCOMMANDS`."""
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
    5-10 ms with the default pool instead of 9 µs (measured). Child processes (the
    demo's stub) inherit the setting. No effect when NumPy was imported earlier (in-process use).
    """
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main(argv: Sequence[str] | None = None) -> int:
    """The ``nmpc-offboard`` entry point (``fly`` when no subcommand is named): exit 0, 1 or 2."""
    single_threaded_blas()
    args_list = list(sys.argv[1:] if argv is None else argv)
    if (
        args_list
        and args_list[0] not in SUBCOMMANDS
        and args_list[0] not in ("-h", "--help", "--version")
        and DEFAULT_SUBCOMMAND in SUBCOMMANDS
    ):
        args_list.insert(0, DEFAULT_SUBCOMMAND)

    def body() -> int:
        parser = build_parser()
        args = parser.parse_args(args_list)
        if args.command is None:
            parser.print_help()
            return EXIT_OK
        module = importlib.import_module(f"{__name__}.{SUBCOMMANDS[args.command]}")
        return int(module.run(args) or 0)

    return run_command(PROG, body)


def add_backend_option(parser: argparse.ArgumentParser, default: str | None = None) -> None:
    """``--backend NAME``: the NMPC solver backend (one of ``nmpc_offboard.control.ocp.BACKENDS``);
    ``default`` None means what flying uses (``ocp.FLY_BACKEND``, rti-c)."""
    from nmpc_offboard.control.ocp import BACKENDS, FLY_BACKEND

    default = FLY_BACKEND if default is None else default
    parser.add_argument("--backend", metavar="NAME", choices=BACKENDS, default=default,
                        help=f"NMPC solver backend: {', '.join(BACKENDS)} (default {default}; "
                        "-c backends compile C once and cache it)")


def show_build_log() -> None:
    """Code generation's messages (what it compiles, how long it took) go to stderr, once."""
    import logging

    log = logging.getLogger("nmpc_offboard.control.solvers")
    if log.handlers:
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"{PROG}: %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)


__all__ = ["SUBCOMMANDS", "OneLineArgumentParser", "UsageError", "add_backend_option", "add_params_option",
           "build_parser", "main", "parse_fault", "parse_timed_fault", "show_build_log"]
