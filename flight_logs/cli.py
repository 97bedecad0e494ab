"""The ``flight-log`` command line: the only module of the package that reads argv and prints.

Every :class:`~flight_logs.errors.FlightLogError` (bad file, bad argument) becomes one line on
stderr and exit code 2, never a traceback.

``flight-log replay ...`` needs the controller, which this package must not import: its
arguments go unchanged to ``nmpc_offboard.cli.replay.main(argv) -> int`` through one lazy import.
That function parses its own arguments and prints its own one-line errors; it may raise
``FlightLogError`` (from the reader), which is printed here.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from flight_logs import __version__
from flight_logs.errors import FlightLogError, LogWriteError, UsageError

PROG = "flight-log"
EXIT_OK = 0
EXIT_USAGE = 2
REPLAY_MODULE = "nmpc_offboard.cli.replay"


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2 (no usage dump)."""

    def error(self, message: str) -> NoReturn:
        command = self.prog.removeprefix(PROG).strip()
        raise UsageError(f"{command}: {message}" if command else message)


def build_parser() -> argparse.ArgumentParser:
    """The ``flight-log`` command line, one subcommand per job (``replay`` parses its own)."""
    parser = OneLineArgumentParser(prog=PROG, description="Inspect, plot, export, recover and "
                                   "replay MCAP flight logs of nmpc-offboard and sitl-stub.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineArgumentParser)

    p = sub.add_parser("info", help="duration, channels with counts and rates, metadata")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("plot", help="figures of the paper from a controller and/or stub log")
    p.add_argument("files", metavar="FILE", nargs="+", help="a controller log and optionally the stub's")
    p.add_argument("-o", "--out-dir", metavar="DIR", default=None,
                   help="where to write the PNG files (default: FILE's name + '-plots')")

    p = sub.add_parser("export", help="one topic as CSV (JSON flattened, raw frames as hex)")
    p.add_argument("file", metavar="FILE")
    p.add_argument("--topic", metavar="T", required=True)
    p.add_argument("--csv", metavar="OUT", default=None, help="output file (default: stdout)")

    p = sub.add_parser("recover", help="rewrite a crashed (unfinished) log as a valid, indexed file")
    p.add_argument("file", metavar="IN")
    p.add_argument("-o", "--output", metavar="OUT", default=None,
                   help="default: IN's name + '-recovered.mcap'")
    p.add_argument("--json", action="store_true", help="print the recovery report as JSON")

    sub.add_parser("replay", help=f"re-run the controller on a log (provided by {REPLAY_MODULE})",
                   add_help=False)
    return parser


def run_info(args: argparse.Namespace) -> int:
    """Print what a log holds (channels, counts, times, metadata) as text or one JSON object."""
    from flight_logs.info import describe, format_text
    from flight_logs.reader import open_log

    with open_log(args.file) as log:
        info = describe(log)
    if args.json:
        print(json.dumps(info))
    else:
        print(format_text(info))
    return EXIT_OK


def run_plot(args: argparse.Namespace) -> int:
    """Write the PNG figures of one or more logs."""
    from flight_logs.plot import plot_logs
    from flight_logs.reader import open_log

    if len(args.files) > 2:
        raise UsageError(f"plot: at most two files (controller and stub), got {len(args.files)}")
    first = Path(args.files[0])
    out_dir = Path(args.out_dir) if args.out_dir else first.with_name(f"{first.stem}-plots")
    with contextlib.ExitStack() as stack:
        logs = [stack.enter_context(open_log(f)) for f in args.files]
        for log in logs:
            log.verify()
        for path in plot_logs(logs, out_dir):
            print(path)
    return EXIT_OK


def run_export(args: argparse.Namespace) -> int:
    """Write a topic of a log as CSV (to a file or stdout)."""
    from flight_logs.export import write_csv
    from flight_logs.reader import open_log

    with open_log(args.file) as log:
        if args.csv is None:
            write_csv(log, args.topic, sys.stdout)
            return EXIT_OK
        try:
            with open(args.csv, "w", newline="", encoding="utf-8") as out:
                rows = write_csv(log, args.topic, out)
        except OSError as exc:
            raise LogWriteError(args.csv, exc.strerror or str(exc)) from None
    print(f"{rows} rows of {args.topic} -> {args.csv}")
    return EXIT_OK


def run_recover(args: argparse.Namespace) -> int:
    """Rewrite a log cut short (a killed process) into a readable file with every complete chunk."""
    from flight_logs.recover import recover

    report = recover(args.file, args.output)
    if args.json:
        fields = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(report).items()}
        print(json.dumps(fields))
        return EXIT_OK
    last_s = "-" if report.last_log_time_ns is None else f"{report.last_log_time_ns / 1e9:.3f} s"
    lost = f", {report.bad_chunks} damaged chunks skipped" if report.bad_chunks else ""
    print(f"{report.output}: {report.messages} messages on {report.channels} channels, "
          f"{report.metadata} metadata, {report.attachments} attachments, last log time {last_s}{lost}")
    return EXIT_OK


def run_replay(argv: Sequence[str]) -> int:
    """Forward to the controller's replay (the one place this package reaches the controller)."""
    try:
        module = importlib.import_module(REPLAY_MODULE)
    except ModuleNotFoundError as exc:
        if exc.name not in (REPLAY_MODULE, REPLAY_MODULE.split(".")[0]):
            raise
        raise UsageError(f"replay needs {REPLAY_MODULE}, which is not available in this "
                         "installation yet") from None
    return int(module.main(list(argv)) or 0)


COMMANDS = {"info": run_info, "plot": run_plot, "export": run_export, "recover": run_recover}


def main(argv: Sequence[str] | None = None) -> int:
    """The ``flight-log`` entry point: exit 0, or 2 with one line on stderr for bad input, 130 on Ctrl-C."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    try:
        if args_list and args_list[0] == "replay":
            return run_replay(args_list[1:])
        parser = build_parser()
        args = parser.parse_args(args_list)
        if args.command is None:
            parser.print_help()
            return EXIT_OK
        return COMMANDS[args.command](args)
    except FlightLogError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `flight-log export ... | head`: the reader went away
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - silence the flush at exit
        return 1
