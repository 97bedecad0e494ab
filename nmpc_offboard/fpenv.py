"""Keep codac's rounding mode away from the rest of the process.

Importing codac (its interval arithmetic backend) switches the thread's floating-point rounding
mode to *upward* and leaves it there. Everything else in the controller — CasADi, IPOPT, NumPy,
the simulator — then computes with upward rounding: results change in the last bits, so runs
are no longer reproducible against a process that never imported codac, and equality checks
(hover equilibrium, lockstep determinism) fail at random depending on import order.

This module is the one place that imports codac. It restores round-to-nearest right after the
import, and :func:`interval_rounding` switches to upward rounding only for the duration of the
codac calls, which is what interval arithmetic needs to stay sound (outward rounding).
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Iterator
from contextlib import contextmanager

_libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
_fegetround = _libm.fegetround
_fesetround = _libm.fesetround
_fegetround.restype = ctypes.c_int
_fesetround.argtypes = [ctypes.c_int]

_before_import = _fegetround()
import codac  # noqa: E402  (the import is what changes the rounding mode)

CODAC_ROUNDING = _fegetround()  # the mode codac chose for itself (FE_UPWARD on x86-64)
_fesetround(_before_import)

__all__ = ["CODAC_ROUNDING", "codac", "current_rounding", "interval_rounding"]


def current_rounding() -> int:
    """The C library's current rounding mode (``fegetround()``)."""
    return int(_fegetround())


@contextmanager
def interval_rounding() -> Iterator[None]:
    """Run a block of codac calls in codac's rounding mode, then restore the caller's."""
    saved = _fegetround()
    _fesetround(CODAC_ROUNDING)
    try:
        yield
    finally:
        _fesetround(saved)
