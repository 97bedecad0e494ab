"""Against a real ArduPilot Copter SITL (no flight): it is recognised as ArduPilot, its
GUID_OPTIONS and MOT_THST_HOVER are read as the loop reads them, and ``nmpc-offboard`` refuses
its default GUID_OPTIONS (thrust as a climb rate) before the handshake, naming the parameter.

Marked ``ardupilot`` (skipped with the reason when ``$NMPC_OFFBOARD_ARDUPILOT_SITL`` is unset).
Each test boots its own SITL at ``-s 5`` on a free instance; the HEARTBEAT and the parameters
come within a second of the start, before ArduPilot's EKF has a position (so nothing here
needs one).
"""

from __future__ import annotations

import subprocess
import time

import pytest

from nmpc_offboard.errors import VehicleRefusedError
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import COPTER_STABILIZE
from nmpc_offboard.mavlink.parameters import ParamRead, ParamReader, encoding_for
from nmpc_offboard.offboard.autopilot import ARDUPILOT, profile_for
from nmpc_offboard.offboard.setup import RequiredBitsCheck
from tests.support.ardupilot_sitl import ArdupilotSitl, skip_reason
from tests.support.processes import REPO_ROOT, child_env
from tests.support.px4_flight import nmpc_offboard_command

pytestmark = pytest.mark.ardupilot

VEHICLE = "docs/vehicles/ardupilot_sitl_quad.toml"
READ_TIMEOUT_S = 5.0


@pytest.fixture
def sitl():
    reason = skip_reason()
    if reason is not None:
        pytest.skip(reason)
    with ArdupilotSitl(speedup=5.0) as vehicle:
        yield vehicle


def pump(sitl: ArdupilotSitl, readers: list, timeout_s: float = READ_TIMEOUT_S) -> None:
    """Send each reader's requests and feed it the answers until all are done (bounded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not all(r.done for r in readers):
        now = time.monotonic()
        for r in readers:
            if not r.done:
                request = r.poll(now)
                if request is not None:
                    sitl.send(request)
        for msg in sitl.recv(0.05):
            for r in readers:
                if not r.done:
                    r.feed(msg, time.monotonic())


def read(sitl: ArdupilotSitl, name: str) -> ParamRead:
    reader = ParamReader(name, sitl.heartbeat.get_srcSystem(), 1, encoding_for(sitl.heartbeat.autopilot),
                         timeout_s=0.5, requests=6)
    pump(sitl, [reader])
    return reader.result


def test_ardupilot_is_recognised_and_its_parameters_read(sitl):
    hb = sitl.heartbeat
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == mavlink2.MAV_TYPE_QUADROTOR
    assert profile_for(hb.autopilot) is ARDUPILOT
    assert hb.custom_mode == COPTER_STABILIZE and ARDUPILOT.describe_mode(hb.custom_mode) == "STABILIZE"
    assert sitl.boot_s < 10.0
    options = read(sitl, "GUID_OPTIONS")
    assert options.value == 0 and isinstance(options.value, int)  # an integer, cast to float on the wire
    hover = read(sitl, "MOT_THST_HOVER")
    assert hover.value == pytest.approx(0.39, abs=1e-6)


def test_the_default_guid_options_are_refused_and_option_8_accepted(sitl):
    target = (sitl.heartbeat.get_srcSystem(), 1, encoding_for(sitl.heartbeat.autopilot))
    check = RequiredBitsCheck(ARDUPILOT.required_bits, *target)
    with pytest.raises(VehicleRefusedError, match="GUID_OPTIONS = 0 lacks bit value 8"):
        pump(sitl, [check])
    # with the option set (as a user would, from a GCS) the same check passes
    sitl.send(mavlink2.MAVLink_param_set_message(target[0], 1, b"GUID_OPTIONS", 8.0,
                                                 mavlink2.MAV_PARAM_TYPE_INT32))
    sitl.wait_for("PARAM_VALUE", READ_TIMEOUT_S, lambda m: m.param_id == "GUID_OPTIONS")
    check = RequiredBitsCheck(ARDUPILOT.required_bits, *target)
    pump(sitl, [check])
    assert check.done and check.confirmed == ["GUID_OPTIONS = 8"]


def test_nmpc_offboard_refuses_a_vehicle_whose_thrust_is_a_climb_rate(sitl):
    port = sitl.release_link()
    proc = subprocess.run(nmpc_offboard_command(port, ["--arm", "--params", VEHICLE, "--duration", "2"]),
                          cwd=REPO_ROOT, env=child_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "GUID_OPTIONS = 0 lacks bit value 8" in proc.stderr
    assert "set GUID_OPTIONS=8" in proc.stderr
