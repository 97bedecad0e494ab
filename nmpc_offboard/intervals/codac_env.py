"""Import codac without leaving the whole process in upward rounding.

Measured with codac 2.1.2: ``import codac`` switches the FPU rounding mode of the process to
round-upward (``fegetround()`` 0 → 2048 on x86-64) and leaves it there, because its interval
arithmetic relies on that mode for outward rounding. Every later NumPy/CasADi/IPOPT operation
of the process would then round upward (e.g. ``np.float64(1) / 3`` gives 0.33333333333333337),
and hypothesis refuses to import. Resetting the mode behind codac's back is no fix either: its
intervals then stop being outward-rounded (1/3 becomes a degenerate interval).

So this module imports codac once, records the mode codac wants, restores the caller's mode,
and :func:`codac_rounding` switches to codac's mode only around codac calls. Import ``cd``
from here, never ``codac`` directly. If the C library's ``fegetround``/``fesetround`` cannot be
found (not glibc), the mode is left as codac sets it (documented fallback).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


def _load_libm() -> Any:
    for name in (ctypes.util.find_library("m"), "libm.so.6", None):
        try:
            lib = ctypes.CDLL(name)
            lib.fegetround.restype = ctypes.c_int
            lib.fesetround.argtypes = [ctypes.c_int]
            return lib
        except (OSError, AttributeError):
            continue
    return None


# <fenv.h> values of glibc: FE_TONEAREST is 0 everywhere, FE_UPWARD depends on the CPU.
_FE_TONEAREST = 0
_FE_UPWARD = {"x86_64": 0x800, "AMD64": 0x800, "i686": 0x800, "aarch64": 0x400000,
              "arm64": 0x400000}.get(platform.machine())

_LIBM = _load_libm()
_ALREADY_IMPORTED = "codac" in sys.modules
_MODE_BEFORE = _LIBM.fegetround() if _LIBM is not None and not _ALREADY_IMPORTED else _FE_TONEAREST

import codac as cd  # noqa: E402  (the rounding mode must be read before this import)

if _LIBM is not None and not _ALREADY_IMPORTED:
    CODAC_MODE: int | None = _LIBM.fegetround()
else:  # someone imported codac before us: assume what it does on import
    CODAC_MODE = _FE_UPWARD
if _LIBM is not None:
    _LIBM.fesetround(_MODE_BEFORE)


def rounding_mode() -> int | None:
    """The current FPU rounding mode (``fegetround()``), or None when unavailable."""
    return _LIBM.fegetround() if _LIBM is not None else None


@contextmanager
def codac_rounding() -> Iterator[None]:
    """Run the body in codac's rounding mode, then restore the caller's."""
    if _LIBM is None or CODAC_MODE is None:
        yield
        return
    before = _LIBM.fegetround()
    _LIBM.fesetround(CODAC_MODE)
    try:
        yield
    finally:
        _LIBM.fesetround(before)


__all__ = ["CODAC_MODE", "cd", "codac_rounding", "rounding_mode"]
