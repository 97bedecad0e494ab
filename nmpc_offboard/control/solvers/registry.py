"""The solver backends by name (``--backend``), each built from a transcribed Problem 1
(:class:`~nmpc_offboard.control.ocp.OcpDescription`).

A backend imports the description, never the reverse, so another backend plugs in by adding a
class with the :class:`~nmpc_offboard.control.solvers.base.Backend` signature and an entry in
:data:`BACKEND_FACTORIES`. All but IPOPT are imported only when chosen.
"""

from __future__ import annotations

from collections.abc import Callable

from nmpc_offboard.control.ocp import OcpDescription
from nmpc_offboard.control.solvers.base import Backend
from nmpc_offboard.control.solvers.ipopt import IpoptBackend


def _rti(qp: str, compiled: bool) -> Callable[[OcpDescription], Backend]:
    """Real-time iteration backends (nmpc_offboard.control.solvers.rti), imported when chosen."""

    def make(description: OcpDescription) -> Backend:
        from nmpc_offboard.control.solvers.rti import RtiBackend, RtiOptions

        return RtiBackend(description, RtiOptions(qp=qp, compiled=compiled))

    return make


def _fatrop(description: OcpDescription) -> Backend:
    from nmpc_offboard.control.solvers.fatrop import FatropBackend

    return FatropBackend(description)


def _opti_cold(description: OcpDescription) -> Backend:
    from nmpc_offboard.control.solvers.opti import OptiColdBackend

    return OptiColdBackend(description)


BACKEND_FACTORIES: dict[str, Callable[[OcpDescription], Backend]] = {
    "ipopt": IpoptBackend,
    "rti": _rti("hpipm", compiled=False),  # HPIPM, interpreted CasADi
    "rti-c": _rti("auto", compiled=True),  # generated C: condensed for short H_p, else HPIPM
    "rti-hpipm-c": _rti("hpipm", compiled=True),  # HPIPM, generated C (cached)
    "rti-dense": _rti("condensed", compiled=False),  # condensed + daqp, interpreted
    "rti-dense-c": _rti("condensed", compiled=True),  # condensed + daqp, generated C
    "fatrop": _fatrop,
    "opti-cold": _opti_cold,  # paper-style baseline: Opti + IPOPT, cold start every step
}


def make_backend(description: OcpDescription) -> Backend:
    """The backend named by ``description.config.backend``, built for this description."""
    return BACKEND_FACTORIES[description.config.backend](description)
