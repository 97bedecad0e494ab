"""Real-time flights on a virtual clock: the offboard loop and the stub's vehicle (free-running,
not lockstep) joined by a simulated link with the proxy's seeded fault schedule.

Used by the tests and by ``bench/fuzz.py --only virtual`` and ``bench/lossy_seeds.py`` (which pass
a :class:`~flight_logs.NullRecorder`; the tests' default keeps every call, :class:`ListRecorder`).
It sits outside the three packages because it joins two of them that must not import each
other: the controller's loop and the stub's vehicle.

Why: on a loaded 2-core machine the wall clock is not ours, so real-time results over real UDP
depend on the load. Here the host clock is a fake that only moves while the loop waits for
data; the vehicle's physics follows it in steps of at most ``STEP_S``; datagrams are delayed,
lost, duplicated or cut exactly as :class:`sitl_stub.linkproxy.FaultSchedule` says. Control
computation takes no virtual time, so what is tested is the link's effect alone.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig
from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.estimation.config import EstimatorConfig
from nmpc_offboard.estimation.ekf import Estimator
from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.offboard.loop import OffboardConfig, OffboardLoop
from nmpc_offboard.offboard.telemetry import EkfEstimator
from nmpc_offboard.offboard.wire import CONTROLLER_COMPONENT_ID, CONTROLLER_SYSTEM_ID, OffboardWire
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import Reference
from sitl_stub.autopilot import Mode
from sitl_stub.config import StubConfig
from sitl_stub.link_faults import DOWN, UP, FaultSchedule, LinkFaults
from sitl_stub.vehicle import US_PER_S, Vehicle
from tests.support.clock import FakeClock
from tests.support.fake_vehicle import ListRecorder

STEP_S = 0.002
SAMPLE_S = 0.02
NO_FAULTS = LinkFaults()
LOSSY_LAGGY = LinkFaults(loss=0.05, latency_s=0.02, jitter_s=0.01)  # 5 %, 20 ± 10 ms
P = VehicleParams()
_NMPC: dict[str, Nmpc] = {}


def shared_nmpc() -> Nmpc:
    """One NMPC for every flight of a process (building it costs ~1 s); the loop resets it."""
    if "nmpc" not in _NMPC:
        _NMPC["nmpc"] = Nmpc(NmpcConfig(ts_s=0.1, horizon=10), P)
    return _NMPC["nmpc"]


@dataclass(frozen=True)
class Sample:
    t_s: float  # vehicle time
    x: np.ndarray
    mode: Mode
    armed: bool
    failsafe: bool


@dataclass
class VirtualLink:
    """Loop ↔ free-running vehicle through a faulty link, on the loop's fake clock."""

    vehicle: Vehicle
    clock: FakeClock  # or anything with a settable ``t_s`` and the Clock methods
    faults: LinkFaults = field(default_factory=LinkFaults)
    seed: int = 0
    monitor: Callable[[VirtualLink], None] | None = None
    faults_down: LinkFaults | None = None  # controller → vehicle, if different
    samples: list[Sample] = field(default_factory=list)
    received_by_vehicle: list[tuple[float, Any]] = field(default_factory=list)  # (t_s, decoded)

    def __post_init__(self) -> None:
        self.schedules = {UP: FaultSchedule(self.faults, self.seed),
                          DOWN: FaultSchedule(self.faults_down or self.faults, self.seed + 1)}
        self.queues: dict[int, list] = {UP: [], DOWN: []}
        self.counts = {"lost": 0, "cut": 0, "delivered": 0}
        self.cut_until_s = -math.inf
        self._order = 0
        self._t0 = self.clock.t_s
        self._next_sample_s = 0.0
        self._sniffer = MavlinkCodec(0, 0)
        self._push(UP, self.vehicle.start())

    # ---- control of the link -----------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Vehicle time (the vehicle boots at the link's creation)."""
        return self.clock.t_s - self._t0

    def cut(self, duration_s: float) -> None:
        self.cut_until_s = self.clock.t_s + duration_s

    @property
    def is_cut(self) -> bool:
        return self.clock.t_s < self.cut_until_s

    # ---- the loop's Link ---------------------------------------------------------------------------
    def send(self, data: bytes) -> bool:
        self._push(DOWN, [data])
        return True

    def recv(self, timeout_s: float) -> bytes | None:
        deadline = self.clock.t_s + max(0.0, timeout_s)
        while True:
            self._run_vehicle_to(self.clock.t_s)
            q = self.queues[UP]
            if q and q[0][0] <= self.clock.t_s:
                data = self._pop(UP)
                if data is not None:
                    return data
                continue
            if self.clock.t_s >= deadline:
                return None
            nxt = min(deadline, self.clock.t_s + STEP_S)
            if q:
                nxt = min(nxt, max(q[0][0], self.clock.t_s))
            self.clock.t_s = max(nxt, self.clock.t_s + 1e-6)

    def close(self) -> None:
        pass

    # ---- internals ---------------------------------------------------------------------------------
    def _push(self, direction: int, frames: list[bytes]) -> None:
        now = self.clock.t_s
        for data in frames:
            delays = self.schedules[direction].delays(direction)
            if self.is_cut:
                self.counts["cut"] += 1
                continue
            if not delays:
                self.counts["lost"] += 1
            for d in delays:
                self._order += 1
                heapq.heappush(self.queues[direction], (now + d, self._order, data))

    def _pop(self, direction: int) -> bytes | None:
        due, _, data = heapq.heappop(self.queues[direction])
        if due < self.cut_until_s:  # in flight when the link went down
            self.counts["cut"] += 1
            return None
        self.counts["delivered"] += 1
        return data

    def _run_vehicle_to(self, t_host_s: float) -> None:
        q = self.queues[DOWN]
        while q and q[0][0] <= t_host_s:
            self._advance_vehicle(q[0][0])
            data = self._pop(DOWN)
            if data is not None:
                for m in self._sniffer.decode(data):
                    self.received_by_vehicle.append((self.vehicle.t_s, m))
                self._push(UP, self.vehicle.receive(data))
        self._advance_vehicle(t_host_s)

    def _advance_vehicle(self, t_host_s: float) -> None:
        t_us = round((t_host_s - self._t0) * US_PER_S)
        v = self.vehicle
        while v.t_us + v.physics.dt_us <= t_us:
            self._push(UP, v.advance_to(v.t_us + v.physics.dt_us))
            if v.t_s >= self._next_sample_s:
                self._next_sample_s += SAMPLE_S
                ap = v.autopilot
                self.samples.append(Sample(v.t_s, v.physics.x.copy(), ap.mode, ap.armed, ap.failsafe))
                if self.monitor is not None:
                    self.monitor(self)


@dataclass
class VirtualFlight:
    loop: OffboardLoop
    link: VirtualLink
    summary: dict
    recorder: Any

    def samples_between(self, t0_s: float, t1_s: float = math.inf) -> list[Sample]:
        return [s for s in self.link.samples if t0_s <= s.t_s < t1_s]


def make_loop(link: VirtualLink, reference: Reference, duration_s: float,
              output: OutputMode = OutputMode.ROTORS, telemetry_timeout_s: float = 1.0,
              arm: bool = True, recorder: Any = None, controller: Any = None) -> tuple[OffboardLoop, Any]:
    """The real loop (codec, EKF) on ``link``; ``recorder`` default: a ListRecorder; ``controller``
    default: the process's shared NMPC."""
    config = OffboardConfig(output=output, lockstep=False, arm=arm, duration_s=duration_s,
                            target_system=1, telemetry_timeout_s=telemetry_timeout_s)
    recorder = ListRecorder() if recorder is None else recorder
    codec = MavlinkCodec(CONTROLLER_SYSTEM_ID, CONTROLLER_COMPONENT_ID)
    estimator = EkfEstimator(Estimator(P, EstimatorConfig()), P)
    controller = shared_nmpc() if controller is None else controller
    loop = OffboardLoop(config, link, OffboardWire(codec, P), estimator, controller, reference, P,
                        recorder, link.clock, address="virtual link")
    return loop, recorder


def fly_virtual(reference: Reference, duration_s: float, faults: LinkFaults = NO_FAULTS,
                seed: int = 0, monitor: Callable[[VirtualLink], None] | None = None,
                stub_config: StubConfig | None = None, output: OutputMode = OutputMode.ROTORS,
                telemetry_timeout_s: float = 1.0, faults_down: LinkFaults | None = None,
                recorder: Any = None, controller: Any = None) -> VirtualFlight:
    """One flight of ``reference`` for ``duration_s`` on a fresh vehicle and virtual clock."""
    clock = FakeClock()
    link = VirtualLink(Vehicle(stub_config or StubConfig(seed=seed)), clock, faults, seed, monitor,
                       faults_down)
    loop, recorder = make_loop(link, reference, duration_s, output, telemetry_timeout_s,
                               recorder=recorder, controller=controller)
    summary = loop.run()
    return VirtualFlight(loop, link, summary, recorder)
