"""A real PX4 SITL (SIH physics) for tests: start, talk to, read ground truth from, always stop.

``$NMPC_OFFBOARD_PX4_SITL`` names the folder of ``../shared/px4-sitl`` (its README: ports, what
PX4 accepts, the vehicle). :class:`Px4Sitl` starts ``run-sih -i I -w <tmp>`` on an instance I
whose ports are free on 127.0.0.1, waits (bounded) for the autopilot's HEARTBEAT on the offboard
link (:meth:`Px4Sitl.release_link` then hands that port to another process, e.g. the controller
under test), and on exit terminates the process group (SIGTERM, then SIGKILL) and removes the work
folder, whatever happened in between. :class:`GroundTruthReader` listens to SIH's display link
for HIL_STATE_QUATERNION and gives the true state in our frames (ENU world, FLU body, the
paper's state (5a)) through :mod:`nmpc_offboard.frames`.

Ports of instance I (``etc/init.d-posix/px4-rc.mavlink``; PX4 binds the "local" ones, sends to
the "remote" ones):

=============== ========= =========== =========================================
link            PX4 binds PX4 sends to what
=============== ========= =========== =========================================
offboard / API  14580+I   14540+I     HEARTBEAT, telemetry, commands (we bind 14540+I)
GCS             18570+I   14550       QGroundControl's link (14550 shared by every instance)
SIH display     19450+I   19410+I     HIL_STATE_QUATERNION 25 Hz (we bind 19410+I)
payload         14280+I   14030+I     an onboard camera link
gimbal          13030+I   13280+I     an onboard gimbal link
=============== ========= =========== =========================================

Instances above 9 share one offboard port (14549), so only 0..9 are used. PX4 sets MAV_SYS_ID to
I + 1: address commands to the HEARTBEAT's system id, not to 1. PX4 also keeps a command socket
``/tmp/px4-sock-I`` (removed on close when the instance's ports are free again).

The shared build's ``bin/px4-*`` command links were flattened into 3-byte text files without an
execute bit, so PX4's start-up script cannot run ``px4-param`` & co. from there (``Permission
denied``; the script then finds no airframe). The harness puts a folder of real symbolic links
(``px4-<command>`` → ``bin/px4``; PX4 picks the command from the name it is called by) on the
PATH: the shell tries PX4's own bin folder first, gets EACCES and goes on to the next PATH entry.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nmpc_offboard.frames import NedTelemetry, state_from_ned
from tests.support.autopilot_process import AutopilotProcess, folder_from_env, missing_sitl
from tests.support.mavlink_socket import HOST, MavlinkSocket

ENV_VAR = "NMPC_OFFBOARD_PX4_SITL"
MAX_INSTANCE = 9
BOOT_TIMEOUT_S = 20.0  # measured boot to the first HEARTBEAT: 1.7 s on the 2-core VM
READY_TIMEOUT_S = 20.0
READY_LINE = "Ready for takeoff!"  # the commander's console line once arming is possible
EARTH_RADIUS_M = 6371000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH (MapProjection)


def sitl_folder() -> Path | None:
    """The PX4 SITL folder from ``${ENV_VAR}``, or None when unset."""
    return folder_from_env(ENV_VAR)


def skip_reason() -> str | None:
    """Why PX4 tests cannot run here (None when they can)."""
    return missing_sitl(ENV_VAR, "run-sih", "px4", "px4-sitl")


@dataclass(frozen=True)
class Px4Ports:
    """The UDP ports of one PX4 SITL instance (module docstring)."""

    instance: int

    @property
    def offboard_listen(self) -> int:  # where PX4 sends the offboard link (we bind it)
        return 14540 + self.instance

    @property
    def offboard_vehicle(self) -> int:  # where PX4 listens for the offboard link
        return 14580 + self.instance

    @property
    def display_listen(self) -> int:  # SIH display link, HIL_STATE_QUATERNION (we bind it)
        return 19410 + self.instance

    @property
    def bound_by_px4(self) -> tuple[int, ...]:
        i = self.instance
        return (14580 + i, 18570 + i, 19450 + i, 14280 + i, 13030 + i)

    @property
    def all(self) -> tuple[int, ...]:
        return (self.offboard_listen, self.display_listen, *self.bound_by_px4)


def port_free(port: int) -> bool:
    """Can a UDP socket bind ``HOST:port`` right now?"""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((HOST, port))
        except OSError:
            return False
    return True


def free_instance() -> int:
    """The first instance 0..9 whose ports are all free (another run may hold the others)."""
    for i in range(MAX_INSTANCE + 1):
        if all(port_free(p) for p in Px4Ports(i).all):
            return i
    raise RuntimeError("no PX4 SITL instance 0..9 has all of its UDP ports free on 127.0.0.1")


class Px4Sitl(AutopilotProcess):
    """One PX4 SITL process with SIH, as a context manager (see the module docstring).

    After ``__enter__``: ``heartbeat`` (the first autopilot HEARTBEAT), ``boot_s`` (start to that
    HEARTBEAT, wall time), ``sysid``, ``vehicle_address`` (where to send), ``link`` (the bound
    offboard socket) and ``ports``.
    """

    def __init__(self, folder: Path | None = None, instance: int | None = None,
                 boot_timeout_s: float = BOOT_TIMEOUT_S, speed_factor: float | None = None):
        super().__init__(boot_timeout_s)
        self.folder = folder if folder is not None else sitl_folder()
        if self.folder is None:
            raise RuntimeError(skip_reason() or "no PX4 SITL folder")
        self.ports = Px4Ports(free_instance() if instance is None else instance)
        self.label = f"PX4 instance {self.ports.instance}"
        self.speed_factor = speed_factor

    # ---- lifetime ----------------------------------------------------------------------------
    def _start(self) -> None:
        assert self.folder is not None
        self.root = Path(tempfile.mkdtemp(prefix=f"px4-sih-{self.ports.instance}-"))
        links = self.root / "bin"
        links.mkdir()
        px4 = (self.folder / "bin" / "px4").resolve()
        for entry in (self.folder / "bin").iterdir():
            if entry.name.startswith("px4-") and not entry.name.endswith(".sh"):
                (links / entry.name).symlink_to(px4)
        env = dict(os.environ, PATH=f"{links}{os.pathsep}{os.environ.get('PATH', '')}")
        if self.speed_factor is not None:
            env["PX4_SIM_SPEED_FACTOR"] = f"{self.speed_factor:g}"
        self._launch("", [str(self.folder / "run-sih"), "-i", str(self.ports.instance), "-w",
                          str(self.root / "work")], self.ports.offboard_listen, env)

    def _after_stop(self, proc: subprocess.Popen | None) -> None:
        # PX4's command socket (its px4-* clients talk to the server through it) outlives the
        # process; remove it when no other PX4 holds this instance's ports.
        sock = Path(tempfile.gettempdir()) / f"px4-sock-{self.ports.instance}"
        if proc is not None and sock.exists() and all(port_free(p) for p in self.ports.bound_by_px4):
            with contextlib.suppress(OSError):
                sock.unlink()

    # ---- talking to it ---------------------------------------------------------------------
    @property
    def sysid(self) -> int:
        return int(self.heartbeat.get_srcSystem())

    @property
    def vehicle_address(self) -> tuple[str, int]:
        return (HOST, self.ports.offboard_vehicle)

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> float:
        """Wait (bounded) for ``Ready for takeoff!`` on PX4's console, the moment its commander
        accepts arming (about 0.5 s after the first HEARTBEAT; before it, an arming command is
        TEMPORARILY_REJECTED); the seconds waited, or an AssertionError quoting the console."""
        start = time.monotonic()
        while time.monotonic() - start < timeout_s:
            if READY_LINE in self.console():
                return time.monotonic() - start
            if self.proc is None or self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{self.label} not ready for take-off within {timeout_s} s; console "
                             f"ends:\n{self.console_tail()}")

    def send(self, msg: Any) -> None:
        assert self.link is not None
        self.link.send(msg, self.vehicle_address)



# ---- ground truth ---------------------------------------------------------------------------

@dataclass(frozen=True)
class GeodeticOrigin:
    """The origin of the local frame: latitude, longitude (deg), altitude (m, AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    @classmethod
    def of(cls, msg: Any) -> GeodeticOrigin:
        """The position of a HIL_STATE_QUATERNION as origin (the vehicle where it stands)."""
        return cls(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)

    def ned_m(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """North, east, down (m) of a point: PX4's azimuthal equidistant MapProjection::project,
        the projection SIH's own local position uses."""
        lat0, lon0 = math.radians(self.lat_deg), math.radians(self.lon_deg)
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        cos_dlon = math.cos(lon - lon0)
        arg = min(max(math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_dlon,
                      -1.0), 1.0)
        c = math.acos(arg)
        k = 1.0 if abs(c) < 1e-12 else c / math.sin(c)
        north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_dlon)
        east = k * math.cos(lat) * math.sin(lon - lon0)
        return np.array([north * EARTH_RADIUS_M, east * EARTH_RADIUS_M, -(alt_m - self.alt_m)])


def truth_state(msg: Any, origin: GeodeticOrigin, yaw_reference_rad: float = 0.0) -> np.ndarray:
    """The paper's state (5a), ENU/FLU, from a HIL_STATE_QUATERNION (NED/FRD; lat/lon 1e-7 deg,
    alt mm, velocities cm/s, body rates rad/s FRD), positions relative to ``origin``."""
    telemetry = NedTelemetry(
        position_ned_m=origin.ned_m(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3),
        velocity_ned_m_s=np.array([msg.vx, msg.vy, msg.vz], dtype=float) * 0.01,
        q_wxyz=np.asarray(msg.attitude_quaternion, dtype=float),
        body_rates_frd_rad_s=np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float),
    )
    return state_from_ned(telemetry, yaw_reference_rad)


class GroundTruthReader:
    """SIH's ground truth: HIL_STATE_QUATERNION on 19410+I, timestamped on arrival (the
    message's ``time_usec`` is 0 on this build)."""

    def __init__(self, ports: Px4Ports, origin: GeodeticOrigin | None = None):
        self.link = MavlinkSocket(ports.display_listen)
        self.origin = origin
        self.samples: list[tuple[float, np.ndarray]] = []  # (host monotonic s, state)

    def read(self, duration_s: float) -> list[tuple[float, np.ndarray]]:
        """Collect samples for ``duration_s``; the first one fixes the origin if none was given."""
        deadline = time.monotonic() + duration_s
        new = []
        while (left := deadline - time.monotonic()) > 0.0:
            for m in self.link.recv(min(left, 0.1)):
                if m.get_type() != "HIL_STATE_QUATERNION":
                    continue
                if self.origin is None:
                    self.origin = GeodeticOrigin.of(m)
                yaw_ref = self.samples[-1][1][4] if self.samples else 0.0
                sample = (time.monotonic(), truth_state(m, self.origin, yaw_ref))
                self.samples.append(sample)
                new.append(sample)
        return new

    def close(self) -> None:
        self.link.close()


@contextlib.contextmanager
def ground_truth(ports: Px4Ports, origin: GeodeticOrigin | None = None) -> Iterator[GroundTruthReader]:
    reader = GroundTruthReader(ports, origin)
    try:
        yield reader
    finally:
        reader.close()
