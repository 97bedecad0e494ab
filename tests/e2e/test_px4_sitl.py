"""Against a real PX4 SITL (SIH): boot and telemetry, parameters over MAVLink, SIH's ground truth.

Marked ``px4``; skipped with the reason when ``$NMPC_OFFBOARD_PX4_SITL`` is unset or its folder
is missing. One PX4 process serves the module (boot ≈ 2 s) and is always stopped, also when a
test fails. Nothing here arms or flies the vehicle.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from nmpc_offboard.mavlink.parameters import ParamRead, ParamReader, ReadStatus, encoding_for
from nmpc_offboard.model import DPHI, DPSI, DTHETA, DX, DY, DZ, PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.thrust import ThrustModel
from tests.support.px4_sitl import GeodeticOrigin, Px4Sitl, ground_truth, skip_reason

pytestmark = pytest.mark.px4


@pytest.fixture(scope="module")
def px4() -> Iterator[Px4Sitl]:
    reason = skip_reason()
    if reason is not None:
        pytest.skip(reason)
    with Px4Sitl() as sitl:
        yield sitl


def read_params(px4: Px4Sitl, *names: str, timeout_s: float = 8.0) -> dict[str, ParamRead]:
    """Read parameters side by side with the tick-driven reader (bounded by ``timeout_s``)."""
    encoding = encoding_for(px4.heartbeat.autopilot)
    readers = [ParamReader(n, target_system=px4.sysid, target_component=1, encoding=encoding,
                           timeout_s=0.5, requests=4) for n in names]
    deadline = time.monotonic() + timeout_s
    while not all(r.done for r in readers) and time.monotonic() < deadline:
        for r in readers:
            request = r.poll(time.monotonic())
            if request is not None:
                px4.send(request)
        for m in px4.recv(0.05):
            for r in readers:
                r.feed(m, time.monotonic())
    return {r.name: r.result for r in readers}


def test_boots_as_px4_and_streams_attitude_and_local_position(px4: Px4Sitl):
    hb = px4.heartbeat
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4  # 12
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
    assert px4.sysid == px4.ports.instance + 1  # PX4 SITL: MAV_SYS_ID = instance + 1
    assert px4.boot_s < 20.0
    counts: collections.Counter[str] = collections.Counter()
    window_s = 2.0
    deadline = time.monotonic() + window_s
    while time.monotonic() < deadline:
        counts.update(m.get_type() for m in px4.recv(0.1) if m.get_srcSystem() == px4.sysid)
    # Nominal 50 Hz and 30 Hz (measured 49.5 and 29.7 Hz); half of that leaves room for a
    # loaded machine while still telling a stream from a stray message.
    assert counts["ATTITUDE_QUATERNION"] >= 25 * window_s
    assert counts["LOCAL_POSITION_NED"] >= 15 * window_s


def test_reads_hover_thrust_and_thrust_curve_from_the_vehicle(px4: Px4Sitl):
    got = read_params(px4, "MPC_THR_HOVER", "THR_MDL_FAC", "CA_ROTOR_COUNT")
    assert got["MPC_THR_HOVER"].status is ReadStatus.OK
    assert got["MPC_THR_HOVER"].value == pytest.approx(0.5)
    assert got["THR_MDL_FAC"].status is ReadStatus.OK
    assert got["THR_MDL_FAC"].value == 0.0  # SIH's thrust is linear in the throttle
    assert got["CA_ROTOR_COUNT"].value == 4  # an INT32, bytewise on PX4
    thrust = ThrustModel.from_hover(1.0 * 9.81, got["MPC_THR_HOVER"].value,
                                    got["THR_MDL_FAC"].value, "MPC_THR_HOVER read from PX4")
    assert thrust.full_thrust_n == pytest.approx(19.62)


def test_a_parameter_the_vehicle_does_not_have_ends_as_no_answer(px4: Px4Sitl):
    start = time.monotonic()
    got = read_params(px4, "NO_SUCH_PARAM")["NO_SUCH_PARAM"]
    assert got.status is ReadStatus.NO_ANSWER and got.requests == 4
    assert time.monotonic() - start < 4.0  # 4 requests × 0.5 s, not the 8 s bound


def test_ground_truth_sees_the_vehicle_at_rest_facing_north(px4: Px4Sitl):
    """At SIH's start point (SIH_LOC_LAT0/LON0/H0, read as the float32 PX4 holds), level, still,
    facing north: ψ = +π/2 in ENU (x east), where NED's yaw is 0."""
    origin_params = read_params(px4, "SIH_LOC_LAT0", "SIH_LOC_LON0", "SIH_LOC_H0")
    assert all(r.status is ReadStatus.OK for r in origin_params.values())
    origin = GeodeticOrigin(*(origin_params[k].value for k in
                              ("SIH_LOC_LAT0", "SIH_LOC_LON0", "SIH_LOC_H0")))
    with ground_truth(px4.ports, origin) as truth:
        samples = truth.read(1.5)
    assert len(samples) >= 15  # 25 Hz nominal (measured 24.7 Hz)
    states = np.array([s for _, s in samples])
    # Position: at the origin to the message's resolution (1e-7 deg ≈ 1.1 cm, 1 mm).
    assert np.max(np.abs(states[:, [X, Y, Z]])) < 0.05
    assert np.max(np.abs(states[:, [DX, DY, DZ]])) < 0.05
    assert np.max(np.abs(states[:, [PHI, THETA]])) < 0.02
    assert np.max(np.abs(states[:, [DPHI, DTHETA, DPSI]])) < 0.02
    assert np.max(np.abs(states[:, PSI] - math.pi / 2)) < 0.05
