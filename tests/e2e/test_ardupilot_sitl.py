"""Against a real ArduPilot Copter SITL (no flight): it is recognised as ArduPilot, its
GUID_OPTIONS and MOT_THST_HOVER are read as the loop reads them, ``nmpc-offboard`` refuses its
default GUID_OPTIONS (thrust as a climb rate) before the handshake, naming the parameter, and
with the option set and no ``--arm`` it gets its estimate and waits for a pilot without a single
setpoint on the wire (its own flight log counts them).

Marked ``ardupilot`` (skipped with the reason when ``$NMPC_OFFBOARD_ARDUPILOT_SITL`` is unset).
Each test boots its own SITL at ``-s 5`` on a free instance; the HEARTBEAT and the parameters
come within a second of the start, before ArduPilot's EKF has a position (so nothing here
needs one).
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from flight_logs.reader import open_log
from nmpc_offboard.errors import VehicleRefusedError
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import COPTER_STABILIZE
from nmpc_offboard.mavlink.parameters import ParamRead, ParamReader, ReadStatus, encoding_for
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
        # On a loaded machine the first answers of a just-booted SITL can take seconds: wait
        # (bounded) until it answers a parameter read before the tests time theirs.
        ready = read(vehicle, "FRAME_CLASS", requests=20)
        assert ready.status is ReadStatus.OK, f"no PARAM_VALUE in 10 s; console:\n{vehicle.console()[-1500:]}"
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


def read(sitl: ArdupilotSitl, name: str, requests: int = 6) -> ParamRead:
    reader = ParamReader(name, sitl.heartbeat.get_srcSystem(), 1, encoding_for(sitl.heartbeat.autopilot),
                         timeout_s=0.5, requests=requests)
    pump(sitl, [reader], timeout_s=0.5 * requests + 1.0)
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


def set_guid_options(sitl: ArdupilotSitl, value: int) -> None:
    sitl.send(mavlink2.MAVLink_param_set_message(sitl.heartbeat.get_srcSystem(), 1, b"GUID_OPTIONS",
                                                 float(value), mavlink2.MAV_PARAM_TYPE_INT32))
    answer = sitl.wait_for("PARAM_VALUE", READ_TIMEOUT_S, lambda m: m.param_id == "GUID_OPTIONS")
    assert answer.param_value == float(value)


@pytest.mark.slow
def test_without_arm_it_waits_for_a_pilot_and_sends_no_setpoint(sitl, tmp_path: Path):
    set_guid_options(sitl, 8)
    # LOCAL_POSITION_NED starts once ArduPilot's EKF has an origin (~40 s of vehicle time, ~8 s
    # at -s 5): wait for it here, the controller's preflight allows 10 s of vehicle time only.
    sitl.send(mavlink2.MAVLink_command_long_message(sitl.heartbeat.get_srcSystem(), 1,
                                                    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                                    100000, 0, 0, 0, 0, 0))
    sitl.wait_for("LOCAL_POSITION_NED", 20.0)
    port = sitl.release_link()
    args = ["--params", VEHICLE, "--duration", "2", "--log", str(tmp_path)]
    proc = subprocess.Popen(nmpc_offboard_command(port, args), cwd=REPO_ROOT, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(8.0)  # vehicle time runs 5x: about 40 s of it waiting for GUIDED+armed
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["exit_reason"] == "interrupted" and summary["vehicle_mode"] == "STABILIZE"
    assert summary["thrust_scale"]["source"].startswith("MOT_THST_HOVER 0.39")
    flight_log = open_log(next(tmp_path.glob("*.mcap")))
    said = [str(p.get("message", "")) for _, p in flight_log.payloads("/log")]
    assert "phase: waiting for GUIDED+armed" in said, said[-10:]  # it had an estimate
    assert "vehicle options as required: GUID_OPTIONS = 8" in said
    sent = {t for t in flight_log.topics() if t.startswith("/mavlink/tx/")}
    assert "/mavlink/tx/HEARTBEAT" in sent and "/mavlink/tx/PARAM_REQUEST_READ" in sent
    assert "/mavlink/tx/SET_ATTITUDE_TARGET" not in sent, sent  # zero setpoints on the wire
