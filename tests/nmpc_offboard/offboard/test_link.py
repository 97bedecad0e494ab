"""LinkPort: the frame source (the vehicle's messages, counted and logged) and the sender."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from nmpc_offboard.control.output import OutputMode, idle_command
from nmpc_offboard.mavlink.commands import Command
from nmpc_offboard.mavlink.streams import MSG_ID, UNUSED_STREAMS
from nmpc_offboard.offboard.flightrecord import FlightRecord, TickRecorder
from nmpc_offboard.offboard.link import LinkPort
from nmpc_offboard.params import VehicleParams
from tests.support.fake_vehicle import Decoded, FakeClock, FakeMsg, FakeWire, ListRecorder

P = VehicleParams()


def heartbeat(sysid: int) -> FakeMsg:
    return FakeMsg("HEARTBEAT", sysid, 1, type=2, autopilot=12, base_mode=1, custom_mode=0)


class ListLink:
    """Datagrams from a list; every send kept (or refused by ``send_result``)."""

    def __init__(self, datagrams: list, send_result: object = True):
        self.datagrams = list(datagrams)
        self.sent: list = []
        self.send_result = send_result
        self.confirmed = 0

    def recv(self, timeout_s: float):
        return self.datagrams.pop(0) if self.datagrams else None

    def send(self, data):
        if isinstance(self.send_result, Exception):
            raise self.send_result
        self.sent.append(data)
        return self.send_result

    def confirm_sender(self) -> None:
        self.confirmed += 1


class PackedWire(FakeWire):
    """A stream wire: a list of messages is one chunk holding several frames."""

    stream = True

    def decode(self, data):
        return [StreamFrame(m.get_type(), m, m.get_srcSystem(), 1, m) for m in data]


@dataclass
class StreamFrame(Decoded):
    frame: object = None


def port_on(link, wire=None, target_system=None):
    recorder = ListRecorder()
    record = FlightRecord(P)
    port = LinkPort(link, wire or FakeWire(), FakeClock(), record, TickRecorder(recorder), lambda: 7,
                    target_system, 1, heard_host_s=0.0)
    return port, record, recorder


def test_nothing_in_time_is_none_and_a_datagram_is_counted_and_logged():
    port, record, recorder = port_on(ListLink([heartbeat(1)]))
    inbound = port.receive(0.1)
    assert [m.name for m in inbound.messages] == ["HEARTBEAT"] and inbound.host_s == 100.0
    assert record.frames_rx == 1 and recorder.mavlink[0][0] == "rx" and recorder.mavlink[0][2] == 7
    assert port.heard_host_s == 100.0
    assert port.receive(0.1) is None


def test_the_first_vehicle_heartbeat_names_the_vehicle_and_strangers_are_dropped_after():
    gcs = FakeMsg("HEARTBEAT", 9, 1, type=6, autopilot=8, base_mode=0, custom_mode=0)
    link = ListLink([gcs, heartbeat(3), heartbeat(7), b"garbage"])
    port, record, _ = port_on(link)
    assert [m.sysid for m in port.receive(0.1).messages] == [9]  # no vehicle named yet
    assert port.target_system is None and link.confirmed == 0
    port.receive(0.1)
    assert port.target_system == 3 and link.confirmed == 1
    assert port.receive(0.1).messages == [] and record.ignored_messages == 1
    assert port.receive(0.1).messages == [] and record.frames_rx == 4  # garbage: counted, empty
    assert link.confirmed == 1


def test_a_stream_chunk_is_handed_over_one_frame_per_receive():
    chunk = [heartbeat(1), FakeMsg("SYSTEM_TIME", 1, 1, time_boot_ms=100)]
    port, record, recorder = port_on(ListLink([chunk]), PackedWire(), target_system=1)
    assert [m.name for m in port.receive(0.1).messages] == ["HEARTBEAT"]
    assert [m.name for m in port.receive(0.1).messages] == ["SYSTEM_TIME"]
    assert record.frames_rx == 2 and len(recorder.mavlink) == 2
    assert port.receive(0.1) is None


@pytest.mark.parametrize("refusal", [False, OSError("connection refused")])
def test_a_refused_send_is_counted_not_raised(refusal):
    port, record, recorder = port_on(ListLink([], send_result=refusal))
    port.send_heartbeat()
    assert record.send_errors == 1 and record.frames_tx == 0 and recorder.mavlink == []
    assert record.last_send_error == ("" if refusal is False else "connection refused")


def test_setpoints_commands_and_telemetry_requests_go_to_the_vehicle():
    link = ListLink([])
    port, record, recorder = port_on(link, target_system=4)
    port.send_setpoint(idle_command(OutputMode.ROTORS, P), 120)
    port.send_setpoint(idle_command(OutputMode.ROTORS, P), 120, copy=True)
    assert record.frames_tx == 2 and record.setpoint_resends == 1
    cmd = Command("arm", 400, (1.0,) + (0.0,) * 6, attempts=2)
    port.send_command(cmd)
    assert (link.sent[-1].command, link.sent[-1].target_system, link.sent[-1].confirmation) == (400, 4, 1)
    link.sent.clear()
    port.request_telemetry(50.0, stop_unused=True)
    asked = {int(m.params[0]): m.params[1] for m in link.sent}
    assert asked[MSG_ID["ATTITUDE_QUATERNION"]] == pytest.approx(2e4)
    assert asked[MSG_ID["EXTENDED_SYS_STATE"]] == pytest.approx(1e6)
    assert all(asked[MSG_ID[name]] == -1.0 for name in UNUSED_STREAMS)
    link.sent.clear()
    port.request_telemetry(50.0, stop_unused=False)
    assert len(link.sent) == 4
