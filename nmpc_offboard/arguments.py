"""Command-line building blocks shared by ``nmpc-offboard``, ``flight-log replay`` and
``sitl-stub``: one-line usage errors, the options they have in common, and the one way a
command turns a deliberate error into a line on stderr and an exit code.

Kept out of :mod:`nmpc_offboard.cli` so that the SITL stub, which may take only the foundations
and the MAVLink layer from this package, shares them (nothing imports the ``cli`` package).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from typing import NoReturn

from nmpc_offboard.errors import NmpcError

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
# The live view's default endpoint: loopback (nothing is served beyond this machine unless a host
# is named) on Foxglove's default port.
FOXGLOVE_HOST = "127.0.0.1"
FOXGLOVE_PORT = 8765


class UsageError(NmpcError, ValueError):
    """A command-line argument is wrong."""


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2 (no usage dump)."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: {message}")


def print_error(prog: str, exc: BaseException, command: str = "") -> int:
    """Say ``PROG: error: [COMMAND: ]MESSAGE`` on one line of stderr; returns :data:`EXIT_USAGE`.

    A message that already starts with ``PROG: `` (argparse's, through
    :class:`OneLineArgumentParser`) is not prefixed twice.
    """
    text = str(exc).removeprefix(f"{prog}: ")
    print(f"{prog}: error: {command + ': ' if command else ''}{text}", file=sys.stderr)
    return EXIT_USAGE


def run_command(prog: str, body: Callable[[], int],
                errors: tuple[type[BaseException], ...] = (NmpcError,), command: str = "") -> int:
    """Run a command's ``body``: a deliberate error (``errors``) is one line and exit code 2,
    Ctrl-C one line and exit code 130 — never a traceback. ``command`` names a subcommand
    whose own messages do not say it (``flight-log: error: replay: ...``)."""
    try:
        return int(body() or 0)
    except errors as exc:
        return print_error(prog, exc, command)
    except KeyboardInterrupt:
        print(f"{prog}: {command + ' ' if command else ''}interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def add_params_option(parser: argparse.ArgumentParser) -> None:
    """``--params FILE``: the vehicle parameters (TOML), on every command that flies or computes."""
    parser.add_argument("--params", metavar="FILE", default=None,
                        help="vehicle parameters as TOML (keys as VehicleParams fields); "
                        "default: the OS4 quadrotor of DESIGN.md §3")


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


def parse_endpoint(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); the host defaults to loopback, an IPv6 host is written in
    brackets (``[::1]:8765``), port 0 asks for any free port."""
    spec = str(text).strip()
    host, sep, port_text = spec.rpartition(":")
    if not sep:
        host = FOXGLOVE_HOST
    elif spec.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        host = ""  # an IPv6 address without brackets: its port cannot be told apart
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not host or not 0 <= port <= 65535:
        raise UsageError(f"--foxglove {text!r}: expected [HOST:]PORT with PORT 0..65535, e.g. 8765 "
                         "or 0.0.0.0:8765 (an IPv6 host in brackets: [::1]:8765)")
    return host, port


def _endpoint_type(text: str) -> tuple[str, int]:
    try:
        return parse_endpoint(text)
    except UsageError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix(f"--foxglove {text!r}: ")) from None


def add_foxglove_option(parser: argparse.ArgumentParser, what: str, wait: bool = False) -> None:
    """``--foxglove [HOST:]PORT`` (the live view; alone: 127.0.0.1:8765) and, with ``wait``,
    ``--foxglove-wait S`` (hold the run until a client subscribes: a lockstep flight is over
    before a person has connected)."""
    parser.add_argument("--foxglove", metavar="[HOST:]PORT", nargs="?", type=_endpoint_type, default=None,
                        const=(FOXGLOVE_HOST, FOXGLOVE_PORT),
                        help=f"serve {what} live to Foxglove (WebSocket) on HOST:PORT (default "
                        f"{FOXGLOVE_HOST}:{FOXGLOVE_PORT}; loopback unless a host is given)")
    if wait:
        parser.add_argument("--foxglove-wait", metavar="S", type=_wait_seconds, default=0.0,
                            help="with --foxglove: before flying, wait up to S seconds for a Foxglove "
                            "client to subscribe (default 0: do not wait)")


def _wait_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number of seconds >= 0")
    return value
