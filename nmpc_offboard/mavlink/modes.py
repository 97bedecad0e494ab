"""PX4's flight modes as MAVLink carries them: ``custom_mode = main << 16 | sub << 24``.

The one definition of the encoding (DESIGN.md §6), shared by the offboard loop (which mode the
vehicle is in, which to ask for) and the SITL stub (which modes it reports). Numbers only: no
codec, no pymavlink.
"""

from __future__ import annotations

PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_SUB_AUTO_READY = 1
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_MISSION = 4
PX4_SUB_AUTO_RTL = 5
PX4_SUB_AUTO_LAND = 6

PX4_MAIN_MODES = {PX4_MAIN_MANUAL: "MANUAL", PX4_MAIN_ALTCTL: "ALTCTL", PX4_MAIN_POSCTL: "POSCTL",
                  PX4_MAIN_AUTO: "AUTO", PX4_MAIN_ACRO: "ACRO", PX4_MAIN_OFFBOARD: "OFFBOARD",
                  PX4_MAIN_STABILIZED: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB_MODES = {PX4_SUB_AUTO_READY: "READY", PX4_SUB_AUTO_TAKEOFF: "TAKEOFF",
                      PX4_SUB_AUTO_LOITER: "LOITER", PX4_SUB_AUTO_MISSION: "MISSION",
                      PX4_SUB_AUTO_RTL: "RTL", PX4_SUB_AUTO_LAND: "LAND"}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """The 32-bit ``custom_mode`` of a PX4 (main, sub) mode pair."""
    return (int(main) & 0xFF) << 16 | (int(sub) & 0xFF) << 24


def px4_mode_parts(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 ``custom_mode``."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


def px4_mode_name(custom_mode: int) -> str:
    """``OFFBOARD``, ``AUTO.LOITER``, ... of a PX4 ``custom_mode`` (``MODE(n)`` if unknown)."""
    main, sub = px4_mode_parts(custom_mode)
    name = PX4_MAIN_MODES.get(main, f"MODE({main})")
    if main == PX4_MAIN_AUTO:
        name += "." + PX4_AUTO_SUB_MODES.get(sub, str(sub))
    return name


# ArduPilot Copter: ``custom_mode`` is the mode number itself (DESIGN.md §6a; 6 is RTL there).
COPTER_STABILIZE = 0
COPTER_GUIDED = 4
COPTER_LOITER = 5
COPTER_RTL = 6
COPTER_LAND = 9
COPTER_MODES = {COPTER_STABILIZE: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", COPTER_GUIDED: "GUIDED",
                COPTER_LOITER: "LOITER", COPTER_RTL: "RTL", 7: "CIRCLE", COPTER_LAND: "LAND", 11: "DRIFT",
                13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW",
                19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW",
                24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL"}


def copter_mode_name(custom_mode: int) -> str:
    """``GUIDED``, ``LOITER``, ... of an ArduPilot Copter ``custom_mode`` (``MODE(n)`` if unknown)."""
    return COPTER_MODES.get(int(custom_mode), f"MODE({int(custom_mode)})")
