"""Handlers of incoming MAVLink, by message family: commands, setpoints, time sync, modes.

Each handler takes the vehicle and one decoded message and returns the replies (pymavlink
message objects). Messages addressed to another system or component are ignored (no reply);
target 0 is broadcast and accepted (DESIGN.md §6).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any, Protocol

from nmpc_offboard.mavlink.codec import DecodedMessage
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import px4_mode_parts
from nmpc_offboard.mavlink.setpoints import SetpointScales, parse_setpoint
from sitl_stub.autopilot import DEFAULT_TAKEOFF_ALTITUDE_M, FORCE_DISARM_MAGIC, Autopilot, Mode, Result
from sitl_stub.physics import Physics
from sitl_stub.telemetry import HOME_ALT_MM, NAMES_BY_ID, STREAMED, Snapshot, Telemetry


class Vehicle(Protocol):
    """What the handlers use of :class:`sitl_stub.vehicle.Vehicle` (which dispatches to them)."""

    system_id: int
    component_id: int
    physics: Physics
    scales: SetpointScales
    autopilot: Autopilot
    telemetry: Telemetry
    counters: Counter[str]

    @property
    def t_us(self) -> int: ...

    def snapshot(self) -> Snapshot: ...

    def heartbeat(self) -> Any: ...

MAV_RESULTS = {
    Result.ACCEPTED: mavlink2.MAV_RESULT_ACCEPTED,
    Result.TEMPORARILY_REJECTED: mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
    Result.DENIED: mavlink2.MAV_RESULT_DENIED,
    Result.UNSUPPORTED: mavlink2.MAV_RESULT_UNSUPPORTED,
}

Params = list[float]
CommandHandler = Callable[[Vehicle, Params], tuple[Result, list[Any]]]


def addressed_to(v: Vehicle, target_system: int, target_component: int | None) -> bool:
    """Whether a command's target ids name this vehicle (0 is broadcast)."""
    sys_ok = target_system in (0, v.system_id)
    comp_ok = target_component is None or target_component in (0, v.component_id)
    return sys_ok and comp_ok


# ---- COMMAND_LONG / COMMAND_INT ----------------------------------------------------------------
def handle_command(v: Vehicle, m: DecodedMessage) -> list[Any]:
    """Answer a COMMAND_LONG addressed to this vehicle: the COMMAND_ACK and any messages it asked for."""
    msg = m.msg
    if not addressed_to(v, int(msg.target_system), int(msg.target_component)):
        v.counters["ignored_other_target"] += 1
        return []
    if m.name == "COMMAND_INT":
        params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
    else:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
    command = int(msg.command)
    handler = COMMANDS.get(command)
    if handler is None:
        result, extra = Result.UNSUPPORTED, []
    else:
        result, extra = handler(v, [float(p) for p in params])
    v.counters["commands"] += 1
    if result is not Result.ACCEPTED:
        v.counters["commands_refused"] += 1
    ack = mavlink2.MAVLink_command_ack_message(command, MAV_RESULTS[result], 0, 0, m.sysid, m.compid)
    return [ack, *extra]


def _arm_disarm(v: Vehicle, p: Params) -> tuple[Result, list[Any]]:
    force = p[1] == FORCE_DISARM_MAGIC
    ap, landed = v.autopilot, v.physics.on_ground
    if p[0] == 1.0:
        result = ap.arm(v.t_us, v.physics.x, landed, force)
    elif p[0] == 0.0:
        result = ap.disarm(landed, force)
    else:
        result = Result.DENIED
    return result, [v.heartbeat()]


def _set_mode(v: Vehicle, p: Params) -> tuple[Result, list[Any]]:
    if not math.isfinite(p[0]) or not int(p[0]) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return Result.UNSUPPORTED, []
    if not (math.isfinite(p[1]) and math.isfinite(p[2])):
        return Result.DENIED, []
    mode = Mode.from_px4(int(p[1]), int(p[2]))
    if mode is None:
        return Result.UNSUPPORTED, []
    return v.autopilot.set_mode(mode, v.t_us, v.physics.x), [v.heartbeat()]


def _land(v: Vehicle, p: Params) -> tuple[Result, list[Any]]:
    return v.autopilot.set_mode(Mode.LAND, v.t_us, v.physics.x), [v.heartbeat()]


def _takeoff(v: Vehicle, p: Params) -> tuple[Result, list[Any]]:
    """MAV_CMD_NAV_TAKEOFF: param7 is the altitude AMSL (PX4); without one, 2.5 m above ground."""
    rel = p[6] - HOME_ALT_MM / 1000.0 if math.isfinite(p[6]) else math.nan
    altitude = rel if 0.5 <= rel <= 100.0 else DEFAULT_TAKEOFF_ALTITUDE_M
    return v.autopilot.set_mode(Mode.TAKEOFF, v.t_us, v.physics.x, altitude), [v.heartbeat()]


def _set_message_interval(v: Vehicle, p: Params) -> tuple[Result, list[Any]]:
    name = NAMES_BY_ID.get(int(p[0])) if math.isfinite(p[0]) else None
    if name not in STREAMED or not math.isfinite(p[1]):
        return Result.UNSUPPORTED, []
    v.telemetry.schedule.set_interval(name, int(p[1]), v.t_us)
    return Result.ACCEPTED, []


def _get_message_interval(v: Vehicle, p: Params) -> tuple[Result, list[Any]]:
    name = NAMES_BY_ID.get(int(p[0])) if math.isfinite(p[0]) else None
    if name not in STREAMED:
        return Result.UNSUPPORTED, []
    interval = v.telemetry.schedule.interval_us[name]
    return Result.ACCEPTED, [mavlink2.MAVLink_message_interval_message(int(p[0]),
                                                                       -1 if interval is None else interval)]


def _request_message(v: Vehicle, p: Params) -> tuple[Result, list[Any]]:
    name = NAMES_BY_ID.get(int(p[0])) if math.isfinite(p[0]) else None
    if name is None:
        return Result.UNSUPPORTED, []
    return Result.ACCEPTED, [v.telemetry.build(name, v.snapshot())]


def _request_capabilities(v: Vehicle, p: Params) -> tuple[Result, list[Any]]:
    return Result.ACCEPTED, [v.telemetry.build("AUTOPILOT_VERSION", v.snapshot())]


COMMANDS: dict[int, CommandHandler] = {
    mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: _arm_disarm,
    mavlink2.MAV_CMD_DO_SET_MODE: _set_mode,
    mavlink2.MAV_CMD_NAV_LAND: _land,
    mavlink2.MAV_CMD_NAV_TAKEOFF: _takeoff,
    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL: _set_message_interval,
    mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL: _get_message_interval,
    mavlink2.MAV_CMD_REQUEST_MESSAGE: _request_message,
    mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _request_capabilities,
}


# ---- setpoints ---------------------------------------------------------------------------------
def handle_setpoint(v: Vehicle, m: DecodedMessage) -> bool:
    """Offer a setpoint to the autopilot; True when it counts as a lockstep tick.

    Every setpoint addressed to us is a tick, valid or not (a lockstep client always gets its
    step back); only valid ones feed the offboard stream.
    """
    msg = m.msg
    if hasattr(msg, "target_system") and not addressed_to(v, int(msg.target_system),
                                                          int(msg.target_component)):
        v.counters["ignored_other_target"] += 1
        return False
    sp = parse_setpoint(msg, v.scales)
    if sp is None:
        v.autopilot.counters.rejected += 1
    else:
        v.autopilot.offer_setpoint(sp, v.t_us)
    return True


# ---- time and legacy mode ------------------------------------------------------------------------
def handle_timesync(v: Vehicle, m: DecodedMessage) -> list[Any]:
    """Answer a TIMESYNC request (tc1 = 0) with our boot time in ns (PX4 convention)."""
    if int(m.msg.tc1) != 0:
        return []
    return [mavlink2.MAVLink_timesync_message(v.t_us * 1000, int(m.msg.ts1))]


def handle_set_mode(v: Vehicle, m: DecodedMessage) -> list[Any]:
    """Legacy SET_MODE: as MAV_CMD_DO_SET_MODE, answered with a COMMAND_ACK of DO_SET_MODE."""
    msg = m.msg
    if not addressed_to(v, int(msg.target_system), None):
        v.counters["ignored_other_target"] += 1
        return []
    main, sub = px4_mode_parts(int(msg.custom_mode))
    result, extra = _set_mode(v, [float(msg.base_mode), float(main), float(sub), 0, 0, 0, 0])
    v.counters["commands"] += 1  # counted like MAV_CMD_DO_SET_MODE, so a refusal is visible
    if result is not Result.ACCEPTED:
        v.counters["commands_refused"] += 1
    ack = mavlink2.MAVLink_command_ack_message(mavlink2.MAV_CMD_DO_SET_MODE, MAV_RESULTS[result], 0, 0,
                                               m.sysid, m.compid)
    return [ack, *extra]
