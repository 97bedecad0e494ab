"""Hostile datagrams against the controller's receive path: the real offboard loop (codec, EKF,
NMPC) flying the stub's vehicle in-process, with hostile traffic slipped between the vehicle's
datagrams (see ``tests/support/bridge_harness.py``).

What is proved: no exception escapes the loop; every datagram that yields no message moves a
codec rejection counter; traffic from other system ids is counted and ignored; non-finite or
implausible telemetry never makes the controller send a non-finite setpoint (the vehicle
rejects none); the mission is still flown (ground truth at the end within 5 cm of the target).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nmpc_offboard.model import X, Y, Z
from sitl_stub.hostile import KINDS_CONTROLLER, HostileTraffic
from sitl_stub.link_faults import UP
from tests.sitl_stub.test_hostile import rejections
from tests.support.bridge_harness import fly_in_process

TARGET = np.array([0.0, 0.0, 1.0])
KINDS_ALL = KINDS_CONTROLLER


class AccountingWire:
    """The loop's wire, checking per datagram: messages out, or a codec rejection counted."""

    def __init__(self, wire: Any):
        self.wire = wire
        self.undecoded = 0

    def decode(self, data: bytes) -> list:
        before = rejections(self.wire.codec)
        out = self.wire.decode(data)
        if data and not out:
            assert rejections(self.wire.codec) > before, data
            self.undecoded += 1
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.wire, name)


def hostile(seed: int, kinds: tuple[str, ...]):
    return lambda v: iter(HostileTraffic(seed, "controller", kinds=kinds, clock_ms=lambda: v.t_us // 1000))


def position(flight) -> np.ndarray:
    return flight.link.vehicle.physics.x[[X, Y, Z]]


def test_controller_flies_its_mission_through_interleaved_hostile_traffic():
    wires: list[AccountingWire] = []
    f = fly_in_process(4.0, hostile=hostile(1, KINDS_ALL), rate=0.45,
                       wire=lambda w: wires.append(AccountingWire(w)) or wires[-1])
    s = f.summary
    assert s["exit_reason"] == "completed", s["message"]
    assert s["steps"] >= 35
    assert np.linalg.norm(position(f) - TARGET) < 0.05
    assert f.link.hostile_sent > 500 and set(f.link.kinds) == set(KINDS_ALL)
    assert wires[0].undecoded > 150
    assert f.loop.record.ignored_messages > 50  # other system ids
    assert f.loop.estimator.counters["rejected"] > 50  # non-finite / implausible telemetry
    vs = f.link.vehicle.stats()
    assert vs["setpoints_rejected"] == 0 and vs["setpoints_accepted"] >= 35  # never a bad setpoint


@settings(max_examples=2, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31), st.floats(0.05, 0.5))
def test_controller_survives_any_seed_and_rate_of_hostile_traffic(seed, rate):
    f = fly_in_process(1.5, hostile=hostile(seed, KINDS_ALL), rate=rate, seed=seed)
    assert f.summary["exit_reason"] == "completed", f.summary["message"]
    assert f.link.vehicle.stats()["setpoints_rejected"] == 0


def test_far_future_vehicle_timestamps_do_not_end_the_flight():
    # One SYSTEM_TIME/telemetry frame with a far-future time_boot_ms from the vehicle's id would
    # move the control clock ~49 days ahead and end the flight at once; the tick source's
    # plausibility check (TickSource.plausible) ignores and counts such frames.
    f = fly_in_process(3.0, hostile=hostile(4, ("time_forwards", "time_backwards")), rate=0.05)
    assert f.summary["exit_reason"] == "completed", f.summary["message"]
    assert np.linalg.norm(position(f) - TARGET) < 0.05
    assert f.link.kinds.get("time_forwards", 0) >= 3
    assert f.loop.record.ignored_messages >= f.link.kinds["time_forwards"]


def test_far_future_vehicle_timestamps_do_not_move_the_real_time_clock():
    from nmpc_offboard.reference import hover_reference
    from tests.support.virtual_link import fly_virtual

    forged = [h.data for h in HostileTraffic(8, "controller", kinds=("time_forwards",)).take(6)]
    sent: list[float] = []

    def monitor(link) -> None:
        if link.t_s >= 3.0 and not sent:
            sent.append(link.t_s)
            link._push(UP, forged)  # as if the vehicle had sent them

    f = fly_virtual(hover_reference(duration_s=4.0), 4.0, monitor=monitor)
    assert sent and f.summary["exit_reason"] == "completed", f.summary["message"]
    assert f.loop.record.ignored_messages >= 6
    assert abs(f.link.samples[-1].x[Z] - 1.0) < 0.1


def test_real_time_loop_keeps_flying_under_a_500_per_second_hostile_flood():
    """Every kind, 500 datagrams/s of virtual time from the vehicle's address, for 6 s."""
    from nmpc_offboard.reference import hover_reference
    from tests.support.virtual_link import fly_virtual

    gens: list[HostileTraffic] = []

    def monitor(link) -> None:
        if not gens:
            gens.append(HostileTraffic(1, "controller", clock_ms=lambda: int(link.t_s * 1000)))
        if link.t_s > 2.0:
            link._push(UP, [h.data for h in gens[0].take(10)])  # every 20 ms

    f = fly_virtual(hover_reference(duration_s=6.0), 6.0, monitor=monitor)
    assert f.summary["exit_reason"] == "completed", f.summary["message"]
    assert np.linalg.norm(f.link.samples[-1].x[[X, Y, Z]] - TARGET) < 0.05
    assert f.summary["hover_steps"] <= 5
    assert f.loop.record.ignored_messages > 500
    assert f.link.vehicle.stats()["setpoints_rejected"] == 0
