"""The live view: a run's log channels served to Foxglove as they are written (foxglove-sdk).

A :class:`LiveView` starts the SDK's WebSocket server (Foxglove's WebSocket protocol) and a
:class:`LiveSink` that publishes what the producers write: the same channels, schemas and JSON
bytes as the MCAP log (:mod:`flight_logs.topics`), so a layout made on a log works live.

Publishing never waits on a client. Producers only append to a bounded :class:`LiveQueue` that
drops its oldest entry when full (counted); the sink's thread publishes from it, and the SDK
keeps a bounded backlog per client that drops that client's oldest messages when it does not
read. A slow, stuck or vanished client therefore costs the producer one append per message.

A producer with idle moments of its own (the lockstep loop waiting for the vehicle) publishes
there instead (:meth:`LiveSink.publish_queued`, through the recorder's ``write_queued``): a
thread drawing on the GIL while the control thread computes would delay it. With
``owner_delay_s`` set the thread leaves it the recent entries, as the MCAP writer's thread does
(:mod:`flight_logs.sink`), and it gives the GIL up every few entries.

:class:`Derivation` objects see the records of the topics they name, on the publishing side,
and may publish channels of their own (the controller's 3-D scene). This package knows
nothing of vehicles; the derivations come from the producer.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Sequence
from types import TracebackType
from typing import Any, Protocol

import foxglove

from flight_logs.errors import FlightLogError, UsageError
from flight_logs.tee import LiveRecorder
from flight_logs.writer import FlightLogWriter

DEFAULT_HOST = "127.0.0.1"  # loopback unless the user names a host
DEFAULT_PORT = 8765  # Foxglove's default for a WebSocket connection
DEFAULT_MAX_QUEUED = 4096  # ~80 control steps of every channel; a backstop, not a buffer
_POLL_S = 0.02
# Entries published between voluntary GIL releases of the thread (~5 µs each with a client):
# the control thread, when it wants the GIL, waits for one batch at most.
_BATCH = 4
_STOP_TIMEOUT_S = 2.0  # for the publisher to finish, and for the server to stop


class LiveViewError(FlightLogError, OSError):
    """The live view cannot be served (the port is taken, the host is not this machine's)."""

    def __init__(self, host: str, port: int, reason: str) -> None:
        self.host = host
        self.port = port
        self.reason = reason
        super().__init__(f"cannot serve the live view on {host}:{port}: {reason}")


class Derivation(Protocol):
    """Something built from the published records, on the publishing side.

    ``topics``: the JSON topics whose records it reads. :meth:`start` creates its channels in
    the view's SDK context; :meth:`observe` takes one record's JSON bytes as published. It runs
    where publishing runs (the thread, or the producer in its waits), holding the GIL: it must
    be quick, so it keeps bytes and decodes only what it publishes.
    """

    topics: frozenset[str]

    def start(self, context: foxglove.Context) -> None:
        ...

    def observe(self, topic: str, data: bytes, log_time_ns: int) -> None:
        ...


class LiveQueue:
    """A bounded FIFO for one consumer at a time that never blocks its producers: appending to
    a full queue drops the oldest entry. Entries are tuples whose third element is their
    enqueue time in ns (for :meth:`take`'s ``due_before_ns``)."""

    def __init__(self, max_items: int) -> None:
        if max_items <= 0:
            raise UsageError(f"the live view's queue needs room for at least one entry, got {max_items}")
        self.max_items = int(max_items)
        # deque(maxlen) drops from the left on a full append, atomically under the GIL.
        self._items: collections.deque[tuple[Any, ...]] = collections.deque(maxlen=self.max_items)
        self._count_lock = threading.Lock()
        self.put_count = 0
        self.taken = 0

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: tuple[Any, ...]) -> None:
        """Append ``item``; when full the oldest entry goes (see :attr:`dropped`)."""
        with self._count_lock:  # uncontended: ~0.1 µs; exact with several producer threads
            self.put_count += 1
        self._items.append(item)

    def take(self, due_before_ns: int | None = None) -> tuple[Any, ...] | None:
        """The oldest entry, or None when empty or (with ``due_before_ns``) when the oldest
        entry's enqueue time is not before that time. The caller is the only consumer while it
        takes."""
        items = self._items
        try:
            head = items[0]
        except IndexError:
            return None
        if due_before_ns is not None and head[2] >= due_before_ns:
            return None
        try:
            item = items.popleft()  # head, unless a full append has just dropped it
        except IndexError:
            return None
        self.taken += 1
        return item

    @property
    def dropped(self) -> int:
        """Entries lost to a full queue so far (exact once producers and consumer are idle)."""
        return max(0, self.put_count - self.taken - len(self._items))


def _channel_schema(encoding: str, schema_name: str | None, schema: bytes | None) -> foxglove.Schema:
    """The SDK's schema for a log channel; an empty one for raw (schemaless) channels."""
    if schema is None:
        return foxglove.Schema(name=schema_name or "", encoding="", data=b"")
    return foxglove.Schema(name=schema_name or "", encoding="jsonschema", data=schema)


class LiveSink(threading.Thread):
    """Publishes queued messages on SDK channels; a :class:`~flight_logs.encoder.Mirror`.

    :meth:`declare` and :meth:`put` come from producers: the first opens (advertises) the
    channel, the second only appends; the thread (or the owner, :meth:`publish_queued`)
    publishes. An exception while publishing is counted (``errors``), never raised.
    """

    def __init__(self, context: foxglove.Context, max_queued: int = DEFAULT_MAX_QUEUED,
                 derivations: Sequence[Derivation] = ()) -> None:
        super().__init__(name="foxglove-publisher", daemon=True)
        self._context = context
        self.queue = LiveQueue(max_queued)
        self._declared: dict[str, tuple[str, str | None, bytes | None, dict[str, str]]] = {}
        self._channels: dict[str, foxglove.Channel] = {}
        self._derivations: dict[str, list[Derivation]] = {}
        for d in derivations:
            d.start(context)
            for topic in d.topics:
                self._derivations.setdefault(topic, []).append(d)
        self._publish_lock = threading.Lock()  # one publisher at a time: this thread or the owner
        self._open_lock = threading.Lock()
        self._stop_requested = threading.Event()
        self.owner_delay_s: float | None = None
        self.published = 0
        self.errors = 0
        self.first_error: str | None = None

    # -- producers ------------------------------------------------------------------------------

    def declare(self, topic: str, encoding: str, schema_name: str | None, schema: bytes | None,
                metadata: dict[str, str]) -> None:
        """A channel of the log, before its first message: advertised to the clients at once
        (~6 µs, once a topic), so they can subscribe before its messages come."""
        with self._open_lock:
            if topic in self._declared:
                return
            self._declared[topic] = (encoding, schema_name, schema, dict(metadata))
            try:
                self._open(topic)
            except Exception as exc:  # e.g. a schema the SDK refuses: counted, never raised
                self._count_error(topic, exc)

    def put(self, topic: str, log_time_ns: int, publish_ns: int, data: bytes) -> None:
        """One message's bytes, to publish soon; never blocks (drops the oldest when full)."""
        self.queue.put((topic, log_time_ns, publish_ns, data))

    # -- publishing -----------------------------------------------------------------------------

    def publish_queued(self, max_items: int) -> int:
        """Publish up to ``max_items`` queued messages now, on the calling thread; how many.
        0 while the thread is publishing: the caller has better to do than wait for it."""
        if max_items <= 0 or not self._publish_lock.acquire(blocking=False):
            return 0
        try:
            done = 0
            while done < max_items and self._publish_next(None):
                done += 1
            return done
        finally:
            self._publish_lock.release()

    def stop(self) -> None:
        """Ask the thread to publish what is queued and end."""
        self._stop_requested.set()

    def run(self) -> None:
        while True:
            stopping = self._stop_requested.is_set()
            self._drain(stopping)
            if stopping:
                return
            self._stop_requested.wait(_POLL_S)

    def _drain(self, everything: bool) -> None:
        done = 0
        while True:
            delay = self.owner_delay_s
            due_ns = None if everything or delay is None else time.time_ns() - int(delay * 1e9)
            with self._publish_lock:
                if not self._publish_next(due_ns):
                    return
            done += 1
            if done % _BATCH == 0:
                time.sleep(0)  # let the producers run

    def _publish_next(self, due_before_ns: int | None) -> bool:
        item = self.queue.take(due_before_ns)
        if item is None:
            return False
        topic, log_time_ns, _publish_ns, data = item
        try:
            channel = self._channels.get(topic) or self._open(topic)
            if channel is not None:
                channel.log(data, log_time=log_time_ns)
                self.published += 1
            for derivation in self._derivations.get(topic, ()):
                derivation.observe(topic, data, log_time_ns)
        except Exception as exc:  # a bad record or a broken derivation must not stop the view
            self._count_error(topic, exc)
        return True

    def _count_error(self, topic: str, exc: Exception) -> None:
        self.errors += 1
        if self.first_error is None:
            self.first_error = f"{topic}: {type(exc).__name__}: {exc}"

    def _open(self, topic: str) -> foxglove.Channel | None:
        declared = self._declared.get(topic)
        if declared is None:  # a message before its channel: cannot happen through the encoders
            return None
        encoding, schema_name, schema, metadata = declared
        channel = foxglove.Channel(topic, message_encoding=encoding,
                                   schema=_channel_schema(encoding, schema_name, schema),
                                   context=self._context, metadata=metadata)
        self._channels[topic] = channel
        return channel

    def stats(self) -> dict[str, Any]:
        """Counters: messages published, dropped by the full queue, still queued, errors."""
        return {"published": self.published, "dropped": self.queue.dropped,
                "queued": len(self.queue), "max_queued": self.queue.max_items,
                "errors": self.errors, "first_error": self.first_error}


class _Subscriptions:
    """The SDK's server listener: counts subscriptions so a run can wait for a viewer."""

    def __init__(self) -> None:
        self.count = 0
        self.first = threading.Event()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.count += 1
        self.first.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None


class LiveView:
    """The WebSocket server of one run and the sink that feeds it; a context manager.

    Raises :class:`LiveViewError` when the server cannot listen on ``host:port`` (port 0: any
    free port, see :attr:`port`).
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "flight_logs",
                 derivations: Sequence[Derivation] = (), max_queued: int = DEFAULT_MAX_QUEUED) -> None:
        if not 0 <= int(port) <= 65535:
            raise LiveViewError(host, port, "a port is a number from 0 to 65535")
        self.host = host
        self.context = foxglove.Context()
        self._subscriptions = _Subscriptions()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=int(port),
                                                context=self.context,
                                                server_listener=self._subscriptions)
        except (RuntimeError, OverflowError) as exc:
            reason = str(exc).removeprefix("FoxgloveError: ").removeprefix("Failed to bind port: ")
            raise LiveViewError(host, port, reason) from None
        self.port = int(self.server.port)
        self.sink = LiveSink(self.context, max_queued, derivations)
        self.sink.start()
        self._closed = False
        self._server_stopped: bool | None = None  # None while serving

    @property
    def endpoint(self) -> str:
        """``HOST:PORT`` the server listens on."""
        return f"{self.host}:{self.port}"

    def recorder(self, logged: Any = None) -> Any:
        """The recorder a producer writes through: a :class:`LiveRecorder` teeing ``logged`` (a
        :class:`FlightLogWriter`) to this view, or, given anything else (no log: None or a null
        recorder), feeding the view alone."""
        return LiveRecorder(self.sink, logged if isinstance(logged, FlightLogWriter) else None)

    def wait_for_subscriber(self, timeout_s: float) -> bool:
        """Wait until a client has subscribed to a channel, at most ``timeout_s``; whether one has."""
        return self._subscriptions.first.wait(max(0.0, float(timeout_s)))

    def stats(self) -> dict[str, Any]:
        """The sink's counters, the endpoint and the subscriptions seen (for the run's summary)."""
        return {"endpoint": self.endpoint, "subscriptions": self._subscriptions.count,
                **self.sink.stats(), "server_stopped": self._server_stopped}

    def close(self) -> None:
        """Publish what is queued, then stop the server (its clients are disconnected). Idempotent.

        The SDK's ``stop`` waits for every client to take its close; one that stopped reading
        never does. So it runs on a helper thread for at most ``_STOP_TIMEOUT_S``: the run ends
        either way (``server_stopped`` in :meth:`stats` says which), and the process's exit
        ends what is left of the server.
        """
        if self._closed:
            return
        self._closed = True
        self.sink.stop()
        self.sink.join(_STOP_TIMEOUT_S)
        stopper = threading.Thread(target=self.server.stop, name="foxglove-server-stop", daemon=True)
        stopper.start()
        stopper.join(_STOP_TIMEOUT_S)
        self._server_stopped = not stopper.is_alive()

    def finish(self) -> dict[str, Any]:
        """:meth:`close`, then :meth:`stats`; never raises (the run is over, its report is due
        whatever the SDK does at shutdown: a failure is ``close_error``)."""
        try:
            self.close()
        except Exception as exc:
            return {**self.stats(), "close_error": f"{type(exc).__name__}: {exc}"}
        return self.stats()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


__all__ = ["DEFAULT_HOST", "DEFAULT_MAX_QUEUED", "DEFAULT_PORT", "Derivation", "LiveQueue",
           "LiveRecorder", "LiveSink", "LiveView", "LiveViewError"]
