"""A lossy loopback UDP link between a vehicle and its offboard controller, for tests and benches.

The proxy sits where a radio link would be. Like the controller it listens on a known port
(``listen``, the address the vehicle is told to send to) and it forwards what it hears to the
real controller (``target``) from a second socket, whose replies it sends back to the vehicle.
On the way each datagram meets the configured :class:`LinkFaults`: loss, a latency with
uniform jitter (which reorders datagrams closer together than the jitter), duplication,
deliberate reordering (a datagram held back by ``reorder_delay_s``) and link cuts
(:meth:`LinkProxy.cut`) that drop everything, in flight or not, until the link returns.

Determinism: the fate of the n-th datagram of a direction (dropped, delays of each copy) is
a pure function of the seed, the direction and n (:class:`FaultSchedule`), so a run with the
same traffic order gets the same schedule; only the wall-clock delivery has OS jitter.

Bounded: at most ``max_queue`` datagrams wait in the delay line (more are dropped and counted).
Loopback only: both addresses must be 127.0.0.0/8 (a test tool must not talk to the network).
Sockets come from :mod:`nmpc_offboard.mavlink.transport`, the project's only socket module.

In-process use (a thread)::

    with LinkProxy(target=("127.0.0.1", ctrl_port), faults=LinkFaults(loss=0.05)) as proxy:
        vehicle_sends_to(proxy.listen_address)
        proxy.cut(2.0)                       # 2 s without any traffic, both ways
        print(proxy.stats())

CLI: ``python -m sitl_stub.linkproxy --listen 127.0.0.1:14540 --target 127.0.0.1:14550
--loss 0.05 --latency 0.02 --jitter 0.01 [--cut 10:2] [--duration S]``; prints a JSON line of
counters at the end; SIGINT/SIGTERM stop it cleanly; errors are one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import heapq
import ipaddress
import json
import math
import select
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

from nmpc_offboard.arguments import OneLineArgumentParser
from nmpc_offboard.errors import LinkError
from nmpc_offboard.mavlink.transport import Address, UdpLink, parse_address
from sitl_stub.link_faults import DIRECTION_NAMES, DOWN, UP, FaultSchedule, LinkFaults

NO_FAULTS = LinkFaults()  # a perfect link
POLL_S = 0.02  # longest sleep of the proxy thread: bounds the shutdown latency


@dataclass
class DirectionStats:
    """Counters of one direction."""

    received: int = 0
    delivered: int = 0
    lost: int = 0  # dropped by the loss probability
    duplicated: int = 0  # extra copies scheduled
    reordered: int = 0  # held back on purpose
    cut: int = 0  # dropped (on arrival or in flight) because the link was cut
    overflow: int = 0  # dropped because the delay line was full
    unroutable: int = 0  # no peer known yet (the vehicle has not spoken) or send failed


@dataclass
class _Cut:
    until_s: float = -math.inf


@dataclass(order=True)
class _Pending:
    due_s: float
    order: int
    direction: int = field(compare=False)
    data: bytes = field(compare=False)


def check_loopback(addr: Address, what: str) -> Address:
    """``addr`` if it is a 127.0.0.0/8 address, else :class:`LinkError` (no real network)."""
    host = "127.0.0.1" if addr[0] == "localhost" else addr[0]
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise LinkError(f"{what} {addr[0]}:{addr[1]}: the link proxy works on loopback only "
                        "(127.0.0.0/8)")
    return host, int(addr[1])


class LinkProxy:
    """A two-way faulty UDP relay between a vehicle (talks to ``listen``) and ``target``.

    Parameters
    ----------
    target : where the controller listens (loopback).
    listen : the proxy's address the vehicle sends to; port 0 picks one (see ``listen_address``).
    faults : applied to both directions (``faults_down`` may differ for controller → vehicle).
    seed : of the :class:`FaultSchedule`.
    max_queue : bound of the delay line (datagrams).
    clock_s : monotonic time source (tests may inject one; the thread sleeps on real time).
    tap : ``tap(direction, data)`` sees every datagram received (in the proxy's thread; keep it
        cheap), e.g. to follow the vehicle's clock from its telemetry.
    """

    def __init__(self, target: Address, listen: Address = ("127.0.0.1", 0),
                 faults: LinkFaults = NO_FAULTS, seed: int = 0, max_queue: int = 10_000,
                 faults_down: LinkFaults | None = None,
                 clock_s: Callable[[], float] = time.monotonic,
                 tap: Callable[[int, bytes], None] | None = None):
        if max_queue < 1:
            raise ValueError(f"max_queue = {max_queue}: expected >= 1")
        self.target = check_loopback(target, "target")
        listen = check_loopback(listen, "listen address")
        self._clock_s = clock_s
        self._tap = tap
        self._lock = threading.Lock()
        self._schedules = [FaultSchedule(faults, seed), FaultSchedule(faults_down or faults, seed + 1)]
        self.max_queue = int(max_queue)
        self._stats = [DirectionStats(), DirectionStats()]
        self._queue: list[_Pending] = []
        self._order = 0
        self._cut = _Cut()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # learns (and follows) the vehicle: the relay is part of the test rig, trusted
        self._vehicle_side = UdpLink(bind=listen, peer=None, follow_peer=True)
        try:
            self._controller_side = UdpLink.connect(self.target)
        except LinkError:
            self._vehicle_side.close()
            raise

    # ---- configuration and control ---------------------------------------------------------------
    @property
    def listen_address(self) -> Address:
        return self._vehicle_side.local_address

    @property
    def controller_side_address(self) -> Address:
        """The proxy's address as the controller sees it (its vehicle's address)."""
        return self._controller_side.local_address

    def set_faults(self, faults: LinkFaults, faults_down: LinkFaults | None = None) -> None:
        """Change the faults from now on (the schedules keep their seeds and positions)."""
        with self._lock:
            self._schedules[UP].faults = faults
            self._schedules[DOWN].faults = faults_down or faults

    def cut(self, duration_s: float) -> None:
        """Cut the link both ways for ``duration_s`` from now (in-flight datagrams are lost too)."""
        self.cut_until(self._clock_s() + max(0.0, float(duration_s)))

    def cut_until(self, t_s: float) -> None:
        """Cut the link until monotonic time ``t_s`` (``-inf`` or the past: restore it now)."""
        with self._lock:
            self._cut.until_s = float(t_s)

    def restore(self) -> None:
        self.cut_until(-math.inf)

    @property
    def is_cut(self) -> bool:
        return self._clock_s() < self._cut.until_s

    def inject(self, direction: int, data: bytes) -> bool:
        """Send ``data`` at once as if it came over the link (no faults; fuzzing, spoofing).

        ``UP`` reaches the controller from the proxy's controller-side address, i.e. from the
        vehicle's address as the controller knows it; ``DOWN`` reaches the vehicle.
        """
        side = self._controller_side if direction == UP else self._vehicle_side
        return side.send(bytes(data))

    def stats(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {DIRECTION_NAMES[d]: asdict(self._stats[d]) for d in (UP, DOWN)}

    # ---- thread ------------------------------------------------------------------------------------
    def start(self) -> LinkProxy:
        if self._thread is None:
            self._thread = threading.Thread(target=self.run, name="linkproxy", daemon=True)
            self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (within about POLL_S) and close both sockets; idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._vehicle_side.close()
        self._controller_side.close()

    def __enter__(self) -> LinkProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        """The relay loop (the thread's body, or the CLI's main loop)."""
        sides = [self._vehicle_side, self._controller_side]
        while not (self._stop.is_set() or should_stop()):
            wait_s = POLL_S
            with self._lock:
                if self._queue:
                    wait_s = min(POLL_S, max(0.0, self._queue[0].due_s - self._clock_s()))
            try:
                ready, _, _ = select.select([s.fileno() for s in sides], [], [], wait_s)
            except (OSError, ValueError):  # sockets closed under us: shutting down
                return
            for direction, side in ((UP, sides[0]), (DOWN, sides[1])):
                if side.fileno() in ready:
                    self._drain(direction, side)
            self._deliver_due()

    def _drain(self, direction: int, side: UdpLink) -> None:
        try:
            data = side.recv(0.0)
        except LinkError:
            return
        while data is not None:
            self._accept(direction, data)
            try:
                data = side.recv(0.0)
            except LinkError:
                return

    def _accept(self, direction: int, data: bytes) -> None:
        if self._tap is not None:
            self._tap(direction, data)
        now = self._clock_s()
        with self._lock:
            st = self._stats[direction]
            st.received += 1
            fate = self._schedules[direction].fate(direction)
            if now < self._cut.until_s:
                st.cut += 1
                return
            if not fate.delays_s:
                st.lost += 1
                return
            st.duplicated += len(fate.delays_s) - 1
            st.reordered += int(fate.held_back)
            for d in fate.delays_s:
                if len(self._queue) >= self.max_queue:
                    st.overflow += 1
                    continue
                self._order += 1
                heapq.heappush(self._queue, _Pending(now + d, self._order, direction, data))

    def _deliver_due(self) -> None:
        while True:
            now = self._clock_s()
            with self._lock:
                if not self._queue or self._queue[0].due_s > now:
                    return
                p = heapq.heappop(self._queue)
                st = self._stats[p.direction]
                if now < self._cut.until_s:
                    st.cut += 1
                    continue
            out = self._controller_side if p.direction == UP else self._vehicle_side
            sent = out.send(p.data)
            with self._lock:
                if sent:
                    st.delivered += 1
                else:
                    st.unroutable += 1


# ---- CLI -------------------------------------------------------------------------------------------
def _parse_cut(text: str) -> tuple[float, float]:
    start, sep, dur = text.partition(":")
    try:
        a, b = float(start), float(dur)
    except ValueError:
        a = b = math.nan
    if not sep or not (math.isfinite(a) and math.isfinite(b) and a >= 0 and b > 0):
        raise ValueError(f"--cut {text!r}: expected START:DURATION in seconds, e.g. 10:2")
    return a, b


def build_parser() -> argparse.ArgumentParser:
    """The proxy's command line: the two endpoints and the fault settings."""
    p = OneLineArgumentParser(prog="python -m sitl_stub.linkproxy",
                                description="A lossy loopback UDP relay between a vehicle and its "
                                "offboard controller (loss, latency, jitter, duplication, reordering, "
                                "cuts).")
    p.add_argument("--listen", metavar="HOST:PORT", default="127.0.0.1:14540",
                   help="where the vehicle sends (default 127.0.0.1:14540)")
    p.add_argument("--target", metavar="HOST:PORT", default="127.0.0.1:14550",
                   help="where the controller listens (default 127.0.0.1:14550)")
    p.add_argument("--loss", type=float, default=0.0, help="loss probability 0..1")
    p.add_argument("--latency", type=float, default=0.0, help="one-way latency in s")
    p.add_argument("--jitter", type=float, default=0.0, help="uniform ± jitter in s")
    p.add_argument("--duplicate", type=float, default=0.0, help="duplication probability 0..1")
    p.add_argument("--reorder", type=float, default=0.0, help="hold-back probability 0..1")
    p.add_argument("--reorder-delay", type=float, default=0.02, help="hold-back delay in s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cut", metavar="START:DURATION", action="append", default=[],
                   help="cut the link DURATION s at START s after start (repeatable)")
    p.add_argument("--duration", type=float, default=None, help="stop after S s (default: on SIGINT)")
    return p


def _error(text: str) -> int:
    print(f"linkproxy: error: {text}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    """Run the proxy until SIGINT/SIGTERM; exit code 0, or 2 with one line on stderr for bad input."""
    try:
        args = build_parser().parse_args(argv)
        faults = LinkFaults(args.loss, args.latency, args.jitter, args.duplicate, args.reorder,
                            args.reorder_delay)
        cuts = sorted(_parse_cut(c) for c in args.cut)
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ValueError(f"--duration {args.duration}: expected seconds > 0")
        proxy = LinkProxy(parse_address(args.target), parse_address(args.listen), faults, args.seed)
    except (ValueError, LinkError) as exc:
        return _error(str(exc))
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    t0 = time.monotonic()
    host, port = proxy.listen_address
    print(f"linkproxy: vehicle side {host}:{port} -> controller {proxy.target[0]}:{proxy.target[1]}",
          flush=True)
    pending_cuts = list(cuts)

    def should_stop() -> bool:
        now = time.monotonic() - t0
        while pending_cuts and now >= pending_cuts[0][0]:
            start_s, dur_s = pending_cuts.pop(0)
            proxy.cut_until(t0 + start_s + dur_s)
        return stop.is_set() or (args.duration is not None and now >= args.duration)

    try:
        proxy.run(should_stop)
    finally:
        proxy.close()
        for s, h in previous.items():
            signal.signal(s, h)
    print(json.dumps(proxy.stats()), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
