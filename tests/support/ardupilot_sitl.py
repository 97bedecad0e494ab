"""A real ArduPilot Copter SITL for tests: start, talk to, always stop.

``$NMPC_OFFBOARD_ARDUPILOT_SITL`` names the folder of ``../shared/ardupilot-sitl`` (its README:
what ArduPilot accepts, the vehicle). :class:`ArdupilotSitl` starts ``run-copter -i I -w <tmp>
-s SPEEDUP`` on an instance I whose ports are free on 127.0.0.1, binds the UDP port ArduPilot
sends its MAVLink to (14550 + 10·I; :meth:`ArdupilotSitl.release_link` hands it to another
process, e.g. the controller under test), waits (bounded) for the autopilot's HEARTBEAT, and on
exit terminates the process group (SIGTERM, then SIGKILL) and removes the work folder (its
``eeprom.bin``, logs and terrain), whatever happened in between.

ArduPilot's SERIAL0 is a UDP client: it sends from a port of its own to 14550 + 10·I and takes
what comes back to that port, so we answer to the address its datagrams come from. TCP
5760 + 10·I .. 5763 + 10·I (SERIAL0..2 as servers) are bound by it too.
"""

from __future__ import annotations

import socket
import tempfile
from pathlib import Path
from typing import Any

from tests.support.autopilot_process import AutopilotProcess, folder_from_env, missing_sitl
from tests.support.px4_sitl import HOST, port_free

ENV_VAR = "NMPC_OFFBOARD_ARDUPILOT_SITL"
MAX_INSTANCE = 9
BOOT_TIMEOUT_S = 20.0  # measured boot to the first HEARTBEAT: 0.25 s on the 2-core VM


def sitl_folder() -> Path | None:
    """The ArduPilot SITL folder from ``${ENV_VAR}``, or None when unset."""
    return folder_from_env(ENV_VAR)


def skip_reason() -> str | None:
    """Why ArduPilot tests cannot run here (None when they can)."""
    return missing_sitl(ENV_VAR, "run-copter", "arducopter", "ardupilot-sitl")


def mavlink_port(instance: int) -> int:
    """Where instance ``instance`` sends its MAVLink (SERIAL0, a UDP client)."""
    return 14550 + 10 * instance


def tcp_port_free(port: int) -> bool:
    """Can a TCP socket bind ``HOST:port`` right now?"""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((HOST, port))
        except OSError:
            return False
    return True


def free_instance() -> int:
    """The first instance 0..9 whose UDP and TCP ports are free (another run may hold others)."""
    for i in range(MAX_INSTANCE + 1):
        if port_free(mavlink_port(i)) and all(tcp_port_free(5760 + 10 * i + k) for k in range(4)):
            return i
    raise RuntimeError("no ArduPilot SITL instance 0..9 has its ports free on 127.0.0.1")


class ArdupilotSitl(AutopilotProcess):
    """One ArduPilot Copter SITL process, as a context manager (see the module docstring).

    After ``__enter__``: ``heartbeat`` (the first autopilot HEARTBEAT), ``boot_s`` (start to that
    HEARTBEAT, wall time), ``instance``, ``port`` and ``link`` (the bound socket).
    """

    def __init__(self, folder: Path | None = None, instance: int | None = None,
                 speedup: float = 5.0, boot_timeout_s: float = BOOT_TIMEOUT_S):
        super().__init__(boot_timeout_s)
        self.folder = folder if folder is not None else sitl_folder()
        if self.folder is None:
            raise RuntimeError(skip_reason() or "no ArduPilot SITL folder")
        self.instance = free_instance() if instance is None else instance
        self.label = f"ArduPilot instance {self.instance}"
        self.port = mavlink_port(self.instance)
        self.speedup = speedup

    def _start(self) -> None:
        assert self.folder is not None
        self.root = Path(tempfile.mkdtemp(prefix=f"ardupilot-sitl-{self.instance}-"))
        self._launch("", [str(self.folder / "run-copter"), "-i", str(self.instance), "-w",
                          str(self.root / "work"), "-s", f"{self.speedup:g}"], self.port)

    def send(self, msg: Any) -> None:
        """To ArduPilot: the address its datagrams come from (after the first one)."""
        assert self.link is not None and self.link.peer is not None
        self.link.send(msg, self.link.peer)
