"""A Foxglove WebSocket client for the tests and the live-view benchmark (``websockets``).

It speaks what the Foxglove app speaks to a live view: it offers the protocol's subprotocol
under both its names (``foxglove.websocket.v1``, and ``foxglove.sdk.v1``, the name foxglove-sdk
servers accept since they renamed it), subscribes to the advertised channels it wants, and
splits Message Data frames (opcode 1: subscription id u32, log time u64, payload; little
endian) into ``(topic, log_time_ns, payload bytes)``. A client that stops reading is one that
stops calling :meth:`FoxgloveClient.pump`, connected with a small receive buffer and read-ahead
(:func:`connect_when_up`), so the server's sends back up within a few frames.
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")
_CONNECT_RETRY_S = 0.05


@dataclass
class Advertised:
    """One advertised channel."""

    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str


@dataclass
class FoxgloveClient:
    """A connection to a live view's server. Create it with :func:`connect_when_up`."""

    ws: ClientConnection
    wanted: Collection[str] | None = None  # topics to subscribe to; None: every channel
    channels: dict[int, Advertised] = field(default_factory=dict)
    subscriptions: dict[int, int] = field(default_factory=dict)  # subscription id → channel id
    messages: list[tuple[str, int, bytes]] = field(default_factory=list)
    server_info: dict = field(default_factory=dict)
    closed: bool = False

    def pump(self, until: Callable[[FoxgloveClient], bool] | None = None, timeout_s: float = 30.0) -> bool:
        """Read until ``until(self)`` holds, the server closes the connection or ``timeout_s``
        passes; whether ``until`` held (True at a close when ``until`` is None)."""
        deadline = time.monotonic() + timeout_s
        while until is None or not until(self):
            left = deadline - time.monotonic()
            if left <= 0 or self.closed:
                return until is None and self.closed
            try:
                frame = self.ws.recv(timeout=min(left, 0.5))
            except TimeoutError:
                continue
            except ConnectionClosed:
                self.closed = True
                continue
            self._take(frame)
        return True

    def _take(self, frame: str | bytes) -> None:
        if isinstance(frame, bytes):
            if frame and frame[0] == MESSAGE_DATA:
                _, sub_id, log_time_ns = _HEADER.unpack_from(frame)
                channel = self.channels[self.subscriptions[sub_id]]
                self.messages.append((channel.topic, log_time_ns, frame[_HEADER.size:]))
            return
        msg = json.loads(frame)
        if msg.get("op") == "serverInfo":
            self.server_info = msg
        elif msg.get("op") == "advertise":
            new = []
            for c in msg["channels"]:
                ch = Advertised(c["id"], c["topic"], c["encoding"], c.get("schemaName", ""),
                                c.get("schemaEncoding", ""))
                self.channels[ch.id] = ch
                if self.wanted is None or ch.topic in self.wanted:
                    new.append(ch.id)
            self.subscribe(new)

    def subscribe(self, channel_ids: list[int]) -> None:
        subs = []
        for channel_id in channel_ids:
            sub_id = len(self.subscriptions) + 1
            self.subscriptions[sub_id] = channel_id
            subs.append({"id": sub_id, "channelId": channel_id})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def topics(self) -> set[str]:
        return {c.topic for c in self.channels.values()}

    def received(self, topic: str) -> list[tuple[int, bytes]]:
        return [(t, data) for name, t, data in self.messages if name == topic]

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.ws.close()


def connect_when_up(port: int, timeout_s: float = 30.0, wanted: Collection[str] | None = None,
                    receive_buffer_bytes: int | None = None, max_queue: int | None = 1024,
                    host: str = "127.0.0.1") -> FoxgloveClient:
    """Connect to ``ws://host:port`` once the server listens (retrying up to ``timeout_s``).

    ``receive_buffer_bytes`` sets SO_RCVBUF before connecting and ``max_queue`` bounds the frames
    ``websockets`` reads ahead: a small pair makes a client that stops calling :meth:`pump`
    back up the server's sends within a few frames (``websockets`` stops reading the socket
    once its queue is full).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if receive_buffer_bytes is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer_bytes)
        sock.settimeout(max(0.1, deadline - time.monotonic()))
        try:
            sock.connect((host, port))
            ws = connect(f"ws://{host}:{port}", sock=sock, subprotocols=list(SUBPROTOCOLS),
                         max_queue=max_queue, compression=None, open_timeout=10, ping_interval=None)
            ws.__enter__()  # the client owns the connection from here; FoxgloveClient.close ends it
            return FoxgloveClient(ws, wanted)
        except (ConnectionRefusedError, TimeoutError):
            sock.close()
            if time.monotonic() >= deadline:
                raise
            time.sleep(_CONNECT_RETRY_S)
