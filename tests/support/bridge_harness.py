"""The real offboard loop (codec, EKF, NMPC) against the stub's vehicle, in-process, in lockstep.

Bytes travel both ways through the real codecs, but no socket and no wall clock: the host
clock is a fake advanced by every receive timeout, so a run is fast and deterministic. Hostile
datagrams (:mod:`sitl_stub.hostile`) can be slipped in between the vehicle's datagrams.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.estimation.config import EstimatorConfig
from nmpc_offboard.estimation.ekf import Estimator
from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.offboard.loop import OffboardConfig, OffboardLoop
from nmpc_offboard.offboard.telemetry import EkfEstimator
from nmpc_offboard.offboard.wire import CONTROLLER_COMPONENT_ID, CONTROLLER_SYSTEM_ID, OffboardWire
from sitl_stub.config import StubConfig
from sitl_stub.hostile import Hostile
from sitl_stub.vehicle import Vehicle
from tests.support.fake_vehicle import FakeClock, HoldReference, ListRecorder
from tests.support.virtual_link import P, shared_nmpc


@dataclass
class InProcessLink:
    """Loop ↔ vehicle through bytes; ``hostile`` datagrams come with probability ``rate``."""

    vehicle: Vehicle
    clock: FakeClock
    hostile: Iterator[Hostile] | None = None
    rate: float = 0.0
    seed: int = 0
    inbox: deque = field(default_factory=deque)
    hostile_sent: int = 0
    kinds: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.inbox.extend(self.vehicle.start())

    def send(self, data: bytes) -> bool:
        self.inbox.extend(self.vehicle.receive(data))
        return True

    def recv(self, timeout_s: float) -> bytes | None:
        if self.hostile is not None and self.rng.random() < self.rate:
            h = next(self.hostile)
            self.hostile_sent += 1
            self.kinds[h.kind] = self.kinds.get(h.kind, 0) + 1
            return h.data
        if self.inbox:
            return self.inbox.popleft()
        self.clock.t_s += timeout_s
        return None

    def close(self) -> None:
        pass


@dataclass
class Flight:
    loop: OffboardLoop
    link: InProcessLink
    codec: MavlinkCodec
    summary: dict
    recorder: Any


def fly_in_process(duration_s: float = 4.0, point: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0),
                   hostile: Callable[[Vehicle], Iterator[Hostile]] | None = None, rate: float = 0.0,
                   stub_config: StubConfig | None = None, output: OutputMode = OutputMode.ROTORS,
                   target_system: int | None = 1, wire: Callable[[OffboardWire], Any] | None = None,
                   seed: int = 0) -> Flight:
    """One lockstep flight holding ``point``; ``hostile(vehicle)`` gives the hostile stream."""
    clock = FakeClock()
    vehicle = Vehicle(stub_config or StubConfig(lockstep_period_s=0.1))
    link = InProcessLink(vehicle, clock, hostile(vehicle) if hostile else None, rate, seed)
    codec = MavlinkCodec(CONTROLLER_SYSTEM_ID, CONTROLLER_COMPONENT_ID)
    config = OffboardConfig(output=output, lockstep=True, arm=True, duration_s=duration_s,
                            target_system=target_system)
    recorder = ListRecorder()
    the_wire = OffboardWire(codec, P)
    estimator = EkfEstimator(Estimator(P, EstimatorConfig()), P)
    loop = OffboardLoop(config, link, wire(the_wire) if wire else the_wire, estimator, shared_nmpc(),
                        HoldReference(point, duration_s), P, recorder, clock, address="in-process")
    summary = loop.run()
    return Flight(loop, link, codec, summary, recorder)
