"""Links that carry MAVLink bytes: the ONLY module of the project that opens sockets.

A link moves whole datagrams (or stream chunks) and knows nothing about MAVLink; the codec
(:mod:`nmpc_offboard.mavlink.codec`) turns them into messages. Two UDP roles, as in PX4 SITL:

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
"udpout:HOST:PORT" | "tcp:HOST:PORT" | "serial:DEV[:BAUD]")`` builds one from a text spec.

Two stream links (``is_stream = True``: ``recv`` returns the next chunk of bytes, which may end
inside a frame, so they are decoded with ``MavlinkCodec.feed`` instead of ``decode``):

* :class:`TcpLink` — the client role of a ground station on PX4's TCP port (5760): connect to
  HOST:PORT within a timeout, or a :class:`LinkError` naming the address;
* :class:`SerialLink` — a serial device (telemetry radio, USB) through pyserial, imported only
  when one is opened so the rest of the project does not need it.
"""

from __future__ import annotations

import contextlib
import errno
import select
import socket
from typing import Protocol, TypeVar

from nmpc_offboard.errors import LinkError

Address = tuple[str, int]
MAX_DATAGRAM = 65535
STREAM_CHUNK = 4096
# Receive buffer asked for (the kernel doubles it and caps it at net.core.rmem_max). Linux's default
# (212 992 B, about 256 small datagrams: 0.3 s of telemetry plus a 500/s flood) overflowed while a
# loaded machine descheduled the controller, dropping the vehicle's newest telemetry; 512 KiB
# holds over a second of that traffic (~1 250 datagrams) -- more would only queue stale data.
RECV_BUFFER_BYTES = 512 * 1024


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


def _readable(sock: socket.socket, timeout_s: float) -> bool:
    """Wait at most ``timeout_s`` (0: poll) for ``sock`` to have data; False if closed or idle."""
    if sock.fileno() < 0:
        return False
    try:
        ready, _, _ = select.select([sock], [], [], max(0.0, float(timeout_s)))
    except (OSError, ValueError):
        return False
    return bool(ready)


_L = TypeVar("_L", bound="_ClosingContext")


class _ClosingContext:
    """``with link: ...`` closes the link at the end (every link has ``close()``)."""

    def close(self) -> None:  # pragma: no cover - every link overrides it
        raise NotImplementedError

    def __enter__(self: _L) -> _L:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class UdpLink(_ClosingContext):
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
        with contextlib.suppress(OSError):  # best effort: the default buffer still works
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER_BYTES)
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

    @property
    def receive_buffer_bytes(self) -> int:
        """The kernel's receive buffer of this socket (bytes, its own accounting)."""
        return int(self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))

    def fileno(self) -> int:
        return self._sock.fileno()

    def recv(self, timeout_s: float = 0.0) -> bytes | None:
        """One whole datagram, waiting at most ``timeout_s`` (0: poll); None if none came."""
        # A poll needs no select: the socket is non-blocking (one system call, not two, for the
        # lockstep loops' many looks between datagrams).
        if timeout_s > 0.0 and not _readable(self._sock, timeout_s):
            return None
        if self._sock.fileno() < 0:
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



class TcpLink(_ClosingContext):
    """A TCP client connected to one peer (a GCS on PX4's TCP port 5760), carrying a byte stream.

    ``recv`` returns whatever bytes arrived (a chunk, not a frame); ``send`` writes all of
    ``data`` or returns False (counted). Once the peer closes or resets the connection the link
    is :attr:`broken`: ``recv`` returns None and ``send`` False, so the loop's telemetry timeout
    reports the loss instead of a traceback.
    """

    is_stream = True

    def __init__(self, peer: Address, connect_timeout_s: float = 5.0):
        self._peer: Address = (str(peer[0]), int(peer[1]))
        self.address = f"tcp {self._peer[0]}:{self._peer[1]}"
        self.sent = 0
        self.received = 0
        self.send_errors = 0
        self.broken = False
        try:
            self._sock = socket.create_connection(self._peer, timeout=max(0.01, float(connect_timeout_s)))
        except (OSError, OverflowError, ValueError) as exc:
            raise LinkError(f"cannot connect to {self.address} within {connect_timeout_s:g} s: "
                            f"{exc}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # setpoints go out now
        self._sock.setblocking(False)

    @property
    def peer(self) -> Address:
        return self._peer

    def fileno(self) -> int:
        return self._sock.fileno()

    def recv(self, timeout_s: float = 0.0) -> bytes | None:
        """The next chunk of bytes, waiting at most ``timeout_s``; None on timeout or if broken."""
        if self.broken or not _readable(self._sock, timeout_s):
            return None
        try:
            data = self._sock.recv(STREAM_CHUNK)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            self.broken = True
            return None
        if not data:  # orderly close by the peer
            self.broken = True
            return None
        self.received += 1
        return data

    def send(self, data: bytes) -> bool:
        """Write all of ``data``; False (counted) when the connection is broken or the write fails."""
        if self.broken or self._sock.fileno() < 0:
            self.send_errors += 1
            return False
        try:
            self._sock.setblocking(True)
            self._sock.settimeout(1.0)  # a stalled peer must not hang the loop
            self._sock.sendall(data)
        except OSError:
            self.send_errors += 1
            self.broken = True
            return False
        finally:
            with contextlib.suppress(OSError):
                self._sock.setblocking(False)
        self.sent += 1
        return True

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()



class SerialLink(_ClosingContext):
    """A serial device (``/dev/ttyUSB0``, a telemetry radio, a pty) through pyserial: a byte stream.

    pyserial is imported here, when a serial link is opened: without it the error says what to
    install instead of the whole CLI failing to import.
    """

    is_stream = True

    def __init__(self, device: str, baud: int = 57600):
        self.address = f"serial {device} at {baud} baud"
        self.sent = 0
        self.received = 0
        self.send_errors = 0
        self.broken = False
        try:
            import serial  # pyserial
        except ImportError:
            raise LinkError(f"cannot open {self.address}: pyserial is not installed "
                            "(pip install 'pyserial>=3.5')") from None
        self._serial_exception = serial.SerialException
        if int(baud) <= 0:
            raise LinkError(f"cannot open {self.address}: the baud rate must be > 0")
        try:
            self._port = serial.Serial(device, int(baud), timeout=0, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"cannot open {self.address}: {exc}") from None

    def fileno(self) -> int:
        return int(self._port.fileno())

    def recv(self, timeout_s: float = 0.0) -> bytes | None:
        """The bytes waiting on the device (at most a chunk), waiting at most ``timeout_s``."""
        if self.broken or not self._port.is_open:
            return None
        try:
            ready, _, _ = select.select([self._port.fileno()], [], [], max(0.0, float(timeout_s)))
            if not ready:
                return None
            data = self._port.read(max(1, min(STREAM_CHUNK, self._port.in_waiting)))
        except (self._serial_exception, OSError, ValueError):
            self.broken = True  # device unplugged (pyserial reports it as "ready but no data")
            return None
        if not data:
            return None
        self.received += 1
        return bytes(data)

    def send(self, data: bytes) -> bool:
        """Write ``data``; False (counted) when the device is gone or the write times out."""
        if self.broken or not self._port.is_open:
            self.send_errors += 1
            return False
        try:
            written = self._port.write(data)
        except (self._serial_exception, OSError, ValueError):
            self.send_errors += 1
            self.broken = True
            return False
        if written != len(data):
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._port.close()



def open_link(spec: str, bind: Address | None = None) -> Link:
    """A link from a text spec: ``udpin:HOST:PORT`` (listen there), ``udpout:HOST:PORT`` (send
    there), ``tcp:HOST:PORT`` (connect there) or ``serial:DEV[:BAUD]`` (default 57600 baud).

    ``bind`` sets the local address of ``udpout`` (default an ephemeral port on 127.0.0.1).
    """
    scheme, sep, rest = spec.partition(":")
    if sep and scheme == "udpin":
        return UdpLink.listen(parse_address(rest))
    if sep and scheme == "udpout":
        return UdpLink.connect(parse_address(rest), bind=bind or ("127.0.0.1", 0))
    if sep and scheme == "tcp":
        return TcpLink(parse_address(rest))
    if sep and scheme == "serial" and rest:
        device, colon, baud_text = rest.rpartition(":")
        if colon and baud_text.isdigit():
            return SerialLink(device, int(baud_text))
        return SerialLink(rest)
    raise LinkError(f"unknown link {spec!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, "
                    "tcp:HOST:PORT or serial:DEV[:BAUD]")
