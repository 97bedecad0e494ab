"""UDP links on loopback: the vehicle and ground-station roles, timeouts, errors."""

from __future__ import annotations

import time

import pytest

from nmpc_offboard.errors import LinkError
from nmpc_offboard.mavlink.transport import UdpLink, open_link, parse_address
from tests.support.processes import free_udp_port


def test_listen_learns_the_peer_and_replies_reach_the_sender():
    port = free_udp_port()
    with UdpLink.listen(("127.0.0.1", port)) as gcs, UdpLink.connect(("127.0.0.1", port)) as veh:
        assert gcs.send(b"x") is False  # no peer yet
        assert veh.send(b"hello")
        assert gcs.recv(1.0) == b"hello"
        assert gcs.peer == veh.local_address
        assert gcs.send(b"reply")
        assert veh.recv(1.0) == b"reply"


def test_recv_times_out_without_blocking_longer():
    with UdpLink() as link:
        t0 = time.monotonic()
        assert link.recv(0.05) is None
        assert time.monotonic() - t0 < 0.5
        assert link.recv(0.0) is None


def test_send_to_a_closed_port_is_counted_not_raised():
    with UdpLink.connect(("127.0.0.1", free_udp_port())) as link:
        for _ in range(3):
            link.send(b"x")
        assert link.recv(0.05) is None  # ICMP unreachable is swallowed


def test_whole_datagrams_are_kept():
    port = free_udp_port()
    with UdpLink.listen(("127.0.0.1", port)) as a, UdpLink.connect(("127.0.0.1", port)) as b:
        b.send(b"1" * 300)
        b.send(b"2" * 10)
        assert a.recv(1.0) == b"1" * 300
        assert a.recv(1.0) == b"2" * 10


def test_bad_addresses_and_specs_raise_link_error():
    for text in ("nohost", "host:", ":1", "h:99999", "h:x"):
        with pytest.raises(LinkError):
            parse_address(text)
    with pytest.raises(LinkError):
        open_link("carrier-pigeon:127.0.0.1:5")  # no such scheme (tcp: test_tcp_serial.py)
    with pytest.raises(LinkError):
        UdpLink(bind=("256.0.0.1", 0))  # not an address


def test_open_link_roles():
    port = free_udp_port()
    with open_link(f"udpin:127.0.0.1:{port}") as gcs, open_link(f"udpout:127.0.0.1:{port}") as veh:
        veh.send(b"a")
        assert gcs.recv(1.0) == b"a"


def test_a_strangers_datagram_does_not_redirect_the_peer_until_confirmed():
    with UdpLink.listen(("127.0.0.1", 0)) as gcs, \
            UdpLink.connect(gcs.local_address) as vehicle, \
            UdpLink.connect(gcs.local_address) as stranger:
        vehicle.send(b"heartbeat")
        assert gcs.recv(1.0) == b"heartbeat"
        stranger.send(b"\x00garbage")
        assert gcs.recv(1.0) == b"\x00garbage"
        assert gcs.last_sender == stranger.local_address
        assert gcs.send(b"setpoint")
        assert vehicle.recv(1.0) == b"setpoint"  # still the vehicle
        assert stranger.recv(0.05) is None
        gcs.confirm_sender()  # e.g. the vehicle restarted on this port and proved it
        assert gcs.peer == stranger.local_address


def _rmem_max_bytes() -> int:
    try:
        with open("/proc/sys/net/core/rmem_max") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 0


def test_a_descheduled_receiver_keeps_a_second_of_flooded_telemetry():
    # Linux's default buffer holds ~256 small datagrams (0.3 s of telemetry plus a 500/s flood);
    # the link asks for enough to hold 1 000 of them while the controller is not scheduled.
    from nmpc_offboard.mavlink.transport import RECV_BUFFER_BYTES

    if _rmem_max_bytes() < RECV_BUFFER_BYTES:
        pytest.skip("net.core.rmem_max caps the receive buffer below what the link asks for")
    with UdpLink() as rx, UdpLink.connect(rx.local_address) as tx:
        assert rx.receive_buffer_bytes >= RECV_BUFFER_BYTES
        for i in range(1000):
            assert tx.send(i.to_bytes(2, "big") + bytes(58))  # a 60-byte frame, like ATTITUDE
        got = []
        data = rx.recv(1.0)
        while data is not None:
            got.append(int.from_bytes(data[:2], "big"))
            data = rx.recv(0.05)
        assert got == list(range(1000))
