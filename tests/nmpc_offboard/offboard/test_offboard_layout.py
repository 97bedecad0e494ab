"""The offboard loop's split into mixins (nmpc_offboard/offboard_*.py) stays a pure split.

The mixins hold no state and no name twice: with a name defined in two of them the method
resolution order would silently pick one, and the loop's behaviour would depend on the order of
the bases.
"""

from __future__ import annotations

import inspect

from nmpc_offboard.offboard import loop as offboard
from nmpc_offboard.offboard.loop import OffboardLoop

MIXINS = [base for base in OffboardLoop.__mro__[1:] if base is not object]


def _own_names(cls: type) -> set[str]:
    return {name for name in vars(cls) if not (name.startswith("__") and name.endswith("__"))}


def test_every_mixin_comes_from_its_own_offboard_module():
    modules = [cls.__module__ for cls in MIXINS]
    assert len(MIXINS) >= 5
    assert len(set(modules)) == len(modules)
    assert all(m.startswith("nmpc_offboard.offboard.") for m in modules)


def test_no_name_is_defined_twice_across_the_loop_and_its_mixins():
    seen: dict[str, str] = {}
    for cls in (OffboardLoop, *MIXINS):
        for name in _own_names(cls):
            assert name not in seen, f"{name} defined in {seen[name]} and {cls.__name__}"
            seen[name] = cls.__name__


def test_mixins_hold_no_state_of_their_own():
    for cls in MIXINS:
        assert "__init__" not in vars(cls), cls.__name__
        for name in _own_names(cls):
            value = inspect.getattr_static(cls, name)
            assert callable(value) or isinstance(value, property), f"{cls.__name__}.{name}"


def test_the_names_callers_use_are_still_on_the_loop_and_the_module():
    for name in ("run", "request_stop", "summary", "controller_name", "_receive", "_dispatch",
                 "_on_tick"):
        assert hasattr(OffboardLoop, name), name
    for name in ("OffboardConfig", "ExitReason", "Phase", "Link", "Wire", "Clock", "LOCKSTEP_MARKERS",
                 "quoted", "MAX_VEHICLE_TIME_LEAD_S", "CATCH_UP_DATAGRAMS", "LIFTOFF_HEIGHT_M",
                 "REJECTED_FRAME_COUNTERS"):
        assert hasattr(offboard, name), name
