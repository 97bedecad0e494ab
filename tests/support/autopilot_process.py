"""What a real autopilot SITL under test shares, whichever autopilot it is: one process group
started in a work folder of its own, its console kept in a file, a UDP socket bound where it
sends its MAVLink, a bounded wait for a message, and a stop that always happens (SIGTERM to
the group, SIGKILL after 10 s, the folder removed). :mod:`tests.support.px4_sitl` and
:mod:`tests.support.ardupilot_sitl` say how each one is started and where it listens.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from tests.support.mavlink_socket import MavlinkSocket

STOP_TIMEOUT_S = 10.0


def folder_from_env(env_var: str) -> Path | None:
    """The SITL folder ``$env_var`` names, or None when it is unset."""
    value = os.environ.get(env_var, "")
    return Path(value) if value else None


def missing_sitl(env_var: str, script: str, binary: str, shared: str) -> str | None:
    """Why the SITL of ``$env_var`` cannot run here (None when it can): unset, no ``script``
    in the folder, or ``bin/binary`` not executable. ``shared`` is the folder .ci/run names."""
    folder = folder_from_env(env_var)
    if folder is None:
        return f"${env_var} is not set (.ci/run sets it to ../shared/{shared})"
    if not (folder / script).is_file():
        return f"${env_var}={folder}: no {script} there (missing SITL folder)"
    if not os.access(folder / "bin" / binary, os.X_OK):
        return f"${env_var}={folder}: bin/{binary} is missing or not executable"
    return None


def _end_with_parent() -> None:
    """In the child before exec: SIGTERM it when the test process dies without cleaning up
    (Linux PR_SET_PDEATHSIG; kept across exec). Elsewhere a no-op."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG


class AutopilotProcess:
    """One SITL process as a context manager; a subclass starts it in :meth:`_start` (with
    :meth:`_launch`) and names it (``label``, for failure messages).

    After ``__enter__``: ``heartbeat`` (the first autopilot HEARTBEAT), ``boot_s`` (start to that
    HEARTBEAT, wall time), ``link`` (the bound socket) and ``root`` (the work folder).
    """

    label = "autopilot"

    def __init__(self, boot_timeout_s: float):
        self.boot_timeout_s = boot_timeout_s
        self.proc: subprocess.Popen | None = None
        self.root: Path | None = None
        self.link: MavlinkSocket | None = None
        self.listen_port: int | None = None
        self.heartbeat: Any = None
        self.boot_s = math.nan

    def __enter__(self) -> Any:
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start(self) -> None:
        raise NotImplementedError

    def _launch(self, prefix: str, command: Sequence[str], listen_port: int,
                env: dict[str, str] | None = None) -> None:
        """Bind ``listen_port`` (before the autopilot sends), start ``command`` in its own
        process group with its console in ``root/console.log``, wait for its HEARTBEAT."""
        if self.root is None:
            self.root = Path(tempfile.mkdtemp(prefix=prefix))
        self.listen_port = listen_port
        self.link = MavlinkSocket(listen_port)
        t0 = time.monotonic()
        with open(self.root / "console.log", "wb") as console:
            self.proc = subprocess.Popen(
                [*command], stdin=subprocess.DEVNULL, stdout=console, stderr=subprocess.STDOUT, env=env,
                start_new_session=True,  # its own process group: close() reaches every child
                preexec_fn=_end_with_parent)
        self.heartbeat = self.wait_for("HEARTBEAT", self.boot_timeout_s,
                                       lambda m: m.get_srcComponent() == 1
                                       and m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID)
        self.boot_s = time.monotonic() - t0

    def close(self) -> None:
        """Stop the process group (SIGTERM, SIGKILL after 10 s), close the socket, then
        :meth:`_after_stop` (``proc``: the stopped process, None if none ran), remove the folder."""
        proc, self.proc = self.proc, None
        if proc is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=STOP_TIMEOUT_S)
        if self.link is not None:
            self.link.close()
            self.link = None
        self._after_stop(proc)
        if self.root is not None:
            shutil.rmtree(self.root, ignore_errors=True)
            self.root = None

    def _after_stop(self, proc: subprocess.Popen | None) -> None:
        """What a subclass cleans up once the process is gone (nothing by default)."""

    def console(self) -> str:
        """The autopilot's console output so far (for failure messages)."""
        if self.root is None or not (self.root / "console.log").exists():
            return ""
        return (self.root / "console.log").read_text(errors="replace")

    def console_tail(self, lines: int = 15) -> str:
        return "\n".join(self.console().splitlines()[-lines:])

    def release_link(self) -> int:
        """Close our socket so that another process (the controller under test) can bind the
        port the autopilot sends to; returns that port. The autopilot keeps sending to it
        meanwhile (UDP: what nobody receives is dropped); :meth:`recv` and :meth:`wait_for`
        need the socket and fail after this."""
        if self.link is not None:
            self.link.close()
            self.link = None
        assert self.listen_port is not None
        return self.listen_port

    def recv(self, timeout_s: float) -> list[Any]:
        assert self.link is not None
        return self.link.recv(timeout_s)

    def wait_for(self, name: str, timeout_s: float, predicate: Any = None) -> Any:
        """The first ``name`` message (matching ``predicate``) within ``timeout_s``, or an
        AssertionError that quotes the end of the console."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc is not None and self.proc.poll() is not None:
                break
            for m in self.recv(min(0.1, max(deadline - time.monotonic(), 0.0))):
                if m.get_type() == name and (predicate is None or predicate(m)):
                    return m
        raise AssertionError(f"no {name} from {self.label} within {timeout_s} s; console ends:\n"
                             f"{self.console_tail()}")
