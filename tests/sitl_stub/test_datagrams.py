"""Packed datagrams: the stub packs each instant's frames, the controller decodes them all.

The stub side: frames keep their order, datagrams stay within the size, a lockstep step ends
with its SYSTEM_TIME marker, and the raw ``/mavlink/tx`` log holds the datagrams. The
controller side (real codec, wire, loop and UDP link): every frame of a packed datagram is
dispatched even with a hostile frame in the middle, the raw ``/mavlink/rx`` log holds one
record per datagram with the decoded channels unchanged, and only the vehicle's datagrams move
a listening link's peer.
"""

from __future__ import annotations

import struct

import pytest

from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.setpoints import RotorSpeeds, rotors_setpoint_msg
from nmpc_offboard.mavlink.transport import UdpLink
from nmpc_offboard.offboard.loop import OffboardConfig, OffboardLoop
from nmpc_offboard.offboard.telemetry import TelemetryEstimator
from nmpc_offboard.offboard.wire import OffboardWire
from nmpc_offboard.params import VehicleParams
from sitl_stub.config import StubConfig
from sitl_stub.datagrams import MAX_DATAGRAM_BYTES, DatagramPacker
from sitl_stub.vehicle import Vehicle
from tests.support.fake_vehicle import FakeClock, FakeController, HoldReference, ListRecorder

P = VehicleParams()


# ---- the packer ------------------------------------------------------------------------------------
def test_packer_keeps_order_and_size_and_flushes_the_rest():
    out: list[bytes] = []
    packer = DatagramPacker(out.append, max_bytes=10)
    frames = [b"aaaa", b"bbbb", b"cc", b"dddddd", b"e" * 12, b"f"]
    for f in frames:
        packer.add(f)
    assert out == [b"aaaabbbbcc", b"dddddd", b"e" * 12]  # a frame too big for one goes alone
    packer.flush()
    packer.flush()  # nothing pending: nothing sent
    assert out[-1] == b"f" and b"".join(out) == b"".join(frames) and packer.datagrams == 4
    with pytest.raises(ValueError):
        DatagramPacker(out.append, max_bytes=0)


# ---- the stub's side ----------------------------------------------------------------------------
def _lockstep_vehicle(**kw) -> tuple[Vehicle, list[bytes], MavlinkCodec]:
    v = Vehicle(StubConfig(lockstep_period_s=0.1, **kw))
    sent: list[bytes] = []
    v.on_datagram = sent.append
    return v, sent, MavlinkCodec(255, 190)


def _setpoint(codec: MavlinkCodec, v: Vehicle) -> bytes:
    return codec.encode(rotors_setpoint_msg(RotorSpeeds([P.hover_omega_rad_s] * 4), v.scales))


def test_a_lockstep_step_goes_out_in_few_datagrams_ending_with_its_marker():
    v, sent, codec = _lockstep_vehicle()
    v.start()
    for _ in range(3):
        sent.clear()
        frames = v.receive(_setpoint(codec, v))
        assert b"".join(sent) == b"".join(frames)  # the same frames, in the same order
        assert all(len(d) <= MAX_DATAGRAM_BYTES for d in sent)
        assert 2 <= len(sent) <= len(frames) // 5  # ~33 frames in a handful of datagrams
        decoded = [[m.name for m in codec.decode(d)] for d in sent]
        assert sum(map(len, decoded)) == len(frames)
        assert decoded[-1][-1] == "SYSTEM_TIME"
        assert all("SYSTEM_TIME" not in names for names in decoded[:-1])


def test_each_telemetry_instant_goes_out_before_the_next_stretch_is_integrated():
    """A lockstep client fuses the 20 ms sample while the stub integrates the next: each
    instant's frames leave in their own datagram(s), sent while the sim time still is that
    instant's (the vehicle has not integrated further)."""
    v, sent, codec = _lockstep_vehicle()
    sent_at_us: list[int] = []
    v.on_datagram = lambda data: (sent.append(data), sent_at_us.append(v.t_us))
    v.start()
    v.receive(_setpoint(codec, v))
    sent.clear()
    sent_at_us.clear()
    start_us = v.t_us
    v.receive(_setpoint(codec, v))
    stamps = []
    for data, at_us in zip(sent, sent_at_us, strict=True):
        times = {m.msg.time_boot_ms * 1000 for m in codec.decode(data) if hasattr(m.msg, "time_boot_ms")}
        assert len(times) <= 1, "one datagram, one instant"
        stamps += [(t, at_us) for t in times]
    instants = sorted({t for t, _ in stamps})
    assert instants == [start_us + k * 20_000 for k in range(1, 6)]  # 50 Hz over the 0.1 s step
    assert all(at_us == t for t, at_us in stamps)  # sent at its instant, before integrating on


def test_the_stub_log_holds_one_raw_record_per_datagram_and_one_decoded_per_message():
    rec = ListRecorder()
    v = Vehicle(StubConfig(lockstep_period_s=0.1), recorder=rec)
    sent: list[bytes] = []
    v.on_datagram = sent.append
    codec = MavlinkCodec(255, 190)
    frames = v.start() + v.receive(_setpoint(codec, v))
    raw_tx = [r[1] for r in rec.mavlink if r[0] == "tx"]
    assert raw_tx == sent and all(r[3] is None for r in rec.mavlink if r[0] == "tx")
    decoded = [(t, p) for t, p, _ in rec.json if t.startswith("/mavlink/tx/")]
    assert [t for t, _ in decoded] == [f"/mavlink/tx/{m.name}" for f in frames for m in codec.decode(f)]


# ---- the controller's side ----------------------------------------------------------------------
def _hostile_frames(codec: MavlinkCodec, good_frame: bytes) -> list[bytes]:
    """Frames an attacker or a bad link may put between good ones."""
    bad_crc = bytearray(good_frame)
    bad_crc[-1] ^= 0xFF
    too_long = bytes([0xFD, 0xFF, 0, 0, 0, 1, 1, 30, 0, 0]) + b"\x01" * 20  # claims 255 bytes
    unknown = bytes([0xFD, 60, 0, 0, 0, 1, 1]) + struct.pack("<I", 0xFFFFFF)[:3] + b"\x00" * 8
    stranger = MavlinkCodec(7, 1).encode(codec.heartbeat_gcs())  # valid, another system
    return [bytes(bad_crc), too_long, unknown, b"\x00\xfe\xfdgarbage", stranger]


def _loop(link) -> tuple[OffboardLoop, ListRecorder]:
    clock = FakeClock()
    recorder = ListRecorder()
    wire = OffboardWire(MavlinkCodec(255, 191), P)
    loop = OffboardLoop(OffboardConfig(lockstep=True, target_system=1), link, wire,
                        TelemetryEstimator(), FakeController(P, clock), HoldReference(), P,
                        recorder, clock)
    return loop, recorder


def _handed_over(loop: OffboardLoop) -> list[str]:
    """The names of the messages one receive of the loop's frame source hands over (what
    :meth:`OffboardLoop.receive` dispatches)."""
    inbound = loop.port.receive(1.0)
    assert inbound is not None
    return [dm.name for dm in inbound.messages]


def _stub_datagrams() -> tuple[list[bytes], MavlinkCodec]:
    v, sent, codec = _lockstep_vehicle()
    v.start()
    v.receive(_setpoint(codec, v))
    return sent, codec


def test_every_frame_of_a_packed_datagram_is_dispatched_despite_a_hostile_frame_in_the_middle():
    datagrams, codec = _stub_datagrams()
    frames = [m.frame for m in codec.decode(datagrams[0])]
    assert len(frames) >= 5
    mid = len(frames) // 2
    hostile = _hostile_frames(codec, frames[1])
    tampered = b"".join(frames[:mid] + hostile + frames[mid:])
    expected = [m.name for m in codec.decode(b"".join(frames))]
    with UdpLink.listen(("127.0.0.1", 0)) as gcs, UdpLink.connect(gcs.local_address) as vehicle:
        loop, recorder = _loop(gcs)
        vehicle.send(tampered)
        assert _handed_over(loop) == expected  # the stranger's valid HEARTBEAT is ignored, not dispatched
        assert loop.record.ignored_messages == 1
        loop.log.flush()  # lockstep: a tick writes its records once its setpoint is out
        rx = [r for r in recorder.mavlink if r[0] == "rx"]
        assert [r[1] for r in rx] == [tampered]  # one raw record: the exact datagram
        decoded_topics = [t for t, _, _ in recorder.json if t.startswith("/mavlink/rx/")]
        logged = [*expected[:mid], "HEARTBEAT", *expected[mid:]]  # the stranger's, in its place
        assert decoded_topics == [f"/mavlink/rx/{n}" for n in logged]


def test_only_a_packed_datagram_of_the_vehicle_moves_a_listening_links_peer():
    datagrams, codec = _stub_datagrams()
    frames = [m.frame for m in codec.decode(datagrams[0])]
    strangers = MavlinkCodec(7, 1)
    foreign = b"".join(strangers.encode(codec.heartbeat_gcs()) for _ in range(3))
    with UdpLink.listen(("127.0.0.1", 0)) as gcs, UdpLink.connect(gcs.local_address) as vehicle, \
            UdpLink.connect(gcs.local_address) as stranger, \
            UdpLink.connect(gcs.local_address) as restarted:
        loop, _ = _loop(gcs)
        vehicle.send(datagrams[0])
        assert loop.receive(1.0) and gcs.peer == vehicle.local_address
        for data in (foreign + b"\x00garbage", b"".join(_hostile_frames(codec, frames[1]))):
            stranger.send(data)
            assert _handed_over(loop) == []
            assert gcs.peer == vehicle.local_address  # not moved by the stranger
        restarted.send(b"\x00garbage" + frames[0] + b"".join(_hostile_frames(codec, frames[1])))
        assert len(_handed_over(loop)) == 1
        assert gcs.peer == restarted.local_address  # a valid frame of the vehicle vouches for it


def test_multi_frame_messages_land_on_the_same_decoded_channels_as_single_frame_ones(tmp_path):
    from flight_logs import FlightLogWriter
    from flight_logs.reader import open_log
    from nmpc_offboard.offboard.flightrecord import TickRecorder

    datagrams, codec = _stub_datagrams()
    frames = [m.frame for m in codec.decode(datagrams[0])]
    schemas = {}
    for label, chunks in (("single", frames), ("packed", [b"".join(frames)])):
        path = tmp_path / label
        with FlightLogWriter.create(path, role="controller", metadata={}, attachments={}) as log:
            rec = TickRecorder(log)
            for k, data in enumerate(chunks):
                rec.rx(data, codec.decode(data), 1000 + k)
        [file] = list(path.glob("*.mcap"))
        with open_log(file) as log:
            schemas[label] = {c.topic: (c.schema_name, c.schema) for c in log.channels()
                              if c.topic.startswith("/mavlink/rx/")}
            payloads = [m.payload for m in log.messages([t for t in log.topics()
                                                         if t.startswith("/mavlink/rx/")])]
            assert len(payloads) == len(frames)
    assert schemas["single"] == schemas["packed"] and len(schemas["single"]) >= 4
    assert all(name == "mavlink." + topic.rsplit("/", 1)[1]
               for topic, (name, _) in schemas["packed"].items())


def test_the_lockstep_runner_writes_the_stubs_log_while_no_datagram_waits():
    """sitl_stub.clock.run_lockstep: between datagrams the log's queued records are written
    by the runner (owner_delay_s set so the writer thread leaves them), a few at a time."""
    from flight_logs.deferred import OWNER_DELAY_S
    from sitl_stub.clock import run_lockstep

    class SharedWriter(ListRecorder):
        owner_delay_s = None

        def __init__(self) -> None:
            super().__init__()
            self.queued, self.idle_writes = 50, []

        def write_queued(self, n: int) -> int:
            done = min(n, self.queued)
            self.queued -= done
            self.idle_writes.append(done)
            return done

    rec = SharedWriter()
    v = Vehicle(StubConfig(lockstep_period_s=0.1), recorder=rec)
    codec = MavlinkCodec(255, 190)
    inbox = [None, _setpoint(codec, v), None, None]

    class Link:
        def recv(self, timeout_s: float):
            return inbox.pop(0) if inbox else None

        def send(self, data: bytes) -> bool:
            return True

    run_lockstep(v, Link(), should_stop=lambda: not inbox)
    assert rec.owner_delay_s == OWNER_DELAY_S and v.t_us == 100_000
    assert sum(rec.idle_writes) == 50 and max(rec.idle_writes) <= 4
