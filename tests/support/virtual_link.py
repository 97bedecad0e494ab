"""The virtual-clock harness of :mod:`bench.virtual_link` with a recorder that keeps every call
(``ListRecorder``), for assertions on what the loop logged."""

from __future__ import annotations

from typing import Any

from bench.virtual_link import (  # noqa: F401 - re-exported for the tests
    NO_FAULTS,
    SAMPLE_S,
    STEP_S,
    Sample,
    VirtualFlight,
    VirtualLink,
)
from bench.virtual_link import fly_virtual as _fly_virtual
from bench.virtual_link import make_loop as _make_loop
from nmpc_offboard.offboard.loop import OffboardLoop
from tests.support.fake_vehicle import ListRecorder


def make_loop(*args: Any, **kwargs: Any) -> tuple[OffboardLoop, ListRecorder]:
    kwargs.setdefault("recorder", ListRecorder())
    return _make_loop(*args, **kwargs)


def fly_virtual(*args: Any, **kwargs: Any) -> VirtualFlight:
    kwargs.setdefault("recorder", ListRecorder())
    return _fly_virtual(*args, **kwargs)
