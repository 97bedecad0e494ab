"""Links that carry MAVLink bytes: the ONLY module of the project that opens sockets.

A link moves whole datagrams (or stream chunks) and knows nothing about MAVLink; the codec
(:mod:`nmpc_offboard.codec`) turns them into messages. Two UDP roles, as in PX4 SITL:

* ``UdpLink.connect(("127.0.0.1", 14550))`` — the vehicle's role: bind an (ephemeral) local
  port and send to a fixed peer, receiving whatever comes back to the local port;
* ``UdpLink.listen(("127.0.0.1", 14550))`` — the ground station's role: bind a known port and
  learn the peer from the first datagram received. It moves to another sender only when the
  caller vouches for that sender (:meth:`UdpLink.confirm_sender`, after its datagram decoded into
  a valid message from the expected system): following the latest sender blindly would let any
  datagram from anywhere — garbage included — redirect every setpoint.

Every link has ``recv(timeout_s) -> bytes | None`` (one whole datagram, ``None`` on timeout),
``send(data) -> bool`` (False when no peer is known yet or the send failed; failures are
counted, not raised), ``close()`` and context-manager use. ``open_link("udpin:HOST:PORT" |
"udpout:HOST:PORT")`` builds one from a text spec. Extension point: a TCP or serial link only
needs the :class:`Link` protocol (a stream link should be decoded with ``MavlinkCodec.feed``
instead of ``decode``); add its scheme to :func:`open_link`.
"""

from __future__ import annotations

import errno
import select
import socket
from typing import Protocol

from nmpc_offboard.errors import LinkError

Address = tuple[str, int]
MAX_DATAGRAM = 65535


class Link(Protocol):
    """What the offboard loop and the stub need from a link."""

    is_stream: bool

    def recv(self, timeout_s: float = 0.0) -> bytes | None: ...

    def send(self, data: bytes) -> bool: ...

    def close(self) -> None: ...

    def __enter__(self) -> Link: ...

    def __exit__(self, *exc: object) -> None: ...


def parse_address(text: str) -> Address:
    """``HOST:PORT`` → (host, port); raises :class:`LinkError` with the offending text."""
    host, sep, port_text = str(text).rpartition(":")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not sep or not host or not 0 <= port <= 65535:
        raise LinkError(f"bad address {text!r}: expected HOST:PORT with PORT 0..65535, "
                        "e.g. 127.0.0.1:14550")
    return host, port


class UdpLink:
    """A UDP endpoint bound to a local address, sending to one peer.

    Parameters
    ----------
    bind : local (host, port); port 0 picks a free one (see :attr:`local_address`).
    peer : where to send; ``None`` to learn it from the first datagram received.
    follow_peer : with ``peer=None``, keep updating the peer to the sender of the latest
        datagram without asking (only for trusted setups such as a test relay); by default a
        learned peer moves only through :meth:`confirm_sender`.
    """

    is_stream = False

    def __init__(self, bind: Address = ("127.0.0.1", 0), peer: Address | None = None,
                 follow_peer: bool = False):
        self._learn = peer is None
        self._follow = follow_peer
        self._peer: Address | None = peer
        self.last_sender: Address | None = None
        self.sent = 0
        self.received = 0
        self.send_errors = 0
        try:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        except OSError as exc:
            raise LinkError(f"cannot create a UDP socket: {exc}") from None
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((bind[0], int(bind[1])))
        except (OSError, OverflowError) as exc:
            self._sock.close()
            raise LinkError(f"cannot bind UDP {bind[0]}:{bind[1]}: {exc}") from None
        self._sock.setblocking(False)

    @classmethod
    def connect(cls, peer: Address, bind: Address = ("127.0.0.1", 0)) -> UdpLink:
        """The vehicle role: send to ``peer`` from ``bind`` (default an ephemeral port)."""
        return cls(bind=bind, peer=peer)

    @classmethod
    def listen(cls, bind: Address) -> UdpLink:
        """The ground-station role: bind ``bind``, learn the peer from the first datagram."""
        return cls(bind=bind, peer=None)

    @property
    def local_address(self) -> Address:
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def peer(self) -> Address | None:
        return self._peer

    def fileno(self) -> int:
        return self._sock.fileno()

    def recv(self, timeout_s: float = 0.0) -> bytes | None:
        """One whole datagram, waiting at most ``timeout_s`` (0: poll); None if none came."""
        if self._sock.fileno() < 0:
            return None
        try:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, float(timeout_s)))
        except (OSError, ValueError):
            return None
        if not ready:
            return None
        try:
            data, addr = self._sock.recvfrom(MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            return None
        except ConnectionRefusedError:  # ICMP port unreachable from an earlier send
            return None
        except OSError as exc:
            if exc.errno in (errno.ECONNRESET, errno.EAGAIN):
                return None
            raise LinkError(f"UDP receive failed: {exc}") from None
        self.received += 1
        self.last_sender = (str(addr[0]), int(addr[1]))
        if self._learn and (self._peer is None or self._follow):
            self._peer = self.last_sender
        return data

    def confirm_sender(self) -> None:
        """Make the sender of the last datagram the peer (a learning link only).

        Call it once that datagram proved to come from the vehicle (a valid, possibly signed
        message from the target system): a vehicle restarting on another port is followed, a
        stranger's datagram is not.
        """
        if self._learn and self.last_sender is not None:
            self._peer = self.last_sender

    def send(self, data: bytes) -> bool:
        """Send one datagram to the peer; False (counted) if there is none or it failed."""
        if self._peer is None or self._sock.fileno() < 0:
            return False
        try:
            self._sock.sendto(data, self._peer)
        except OSError:
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> UdpLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_link(spec: str, bind: Address | None = None) -> Link:
    """A link from ``udpin:HOST:PORT`` (listen there) or ``udpout:HOST:PORT`` (send there).

    ``bind`` sets the local address of ``udpout`` (default an ephemeral port on 127.0.0.1).
    TCP and serial links would be added here.
    """
    scheme, sep, rest = spec.partition(":")
    if sep and scheme == "udpin":
        return UdpLink.listen(parse_address(rest))
    if sep and scheme == "udpout":
        return UdpLink.connect(parse_address(rest), bind=bind or ("127.0.0.1", 0))
    raise LinkError(f"unknown link {spec!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
