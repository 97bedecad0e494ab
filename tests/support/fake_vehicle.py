"""A fake PX4-like vehicle, link, wire and clock for fast tests of the offboard loop.

Messages travel as Python objects (no bytes, no codec): the loop's logic is what is tested,
the codec has its own tests. The vehicle follows the PX4 rules the loop must respect:
OFFBOARD only while setpoints stream, arming with COMMAND_ACK, HEARTBEAT at 1 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.frames import state_to_ned
from nmpc_offboard.mavlink.modes import px4_custom_mode
from nmpc_offboard.model import NX, PSI, X, Y, Z, hover_state, virtual_inputs
from nmpc_offboard.params import VehicleParams
from tests.support.clock import FakeClock


class FakeMsg:
    """A decoded message: ``get_type()``, ids, fields as attributes."""

    def __init__(self, name: str, sysid: int = 1, compid: int = 1, **fields: Any):
        self._name = name
        self._sysid = sysid
        self._compid = compid
        self.__dict__.update(fields)

    def get_type(self) -> str:
        return self._name

    def get_srcSystem(self) -> int:
        return self._sysid

    def get_srcComponent(self) -> int:
        return self._compid

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}


@dataclass
class Decoded:
    name: str
    msg: FakeMsg
    sysid: int
    compid: int

    def to_dict(self) -> dict:
        return self.msg.to_dict()


class FakeWire:
    """Frames are the message objects themselves."""

    def decode(self, data: Any) -> list[Decoded]:
        if isinstance(data, FakeMsg):
            return [Decoded(data.get_type(), data, data.get_srcSystem(), data.get_srcComponent())]
        return []  # garbage

    def message(self, msg: Any) -> tuple[Any, Any]:
        return msg, msg

    def heartbeat(self) -> tuple[Any, Any]:
        m = FakeMsg("HEARTBEAT", 255, 191, type=18, autopilot=8, base_mode=0, custom_mode=0)
        return m, m

    def command_long(self, target_system: int, target_component: int, command: int,
                     params: tuple[float, ...], confirmation: int) -> tuple[Any, Any]:
        p = tuple(params) + (0.0,) * (7 - len(params))
        m = FakeMsg("COMMAND_LONG", 255, 191, target_system=target_system,
                    target_component=target_component, command=command, confirmation=confirmation,
                    params=p)
        return m, m

    def setpoint(self, command: Any, target_system: int, target_component: int,
                 time_boot_ms: int) -> tuple[Any, Any]:
        m = FakeMsg("SETPOINT", 255, 191, command=command, time_boot_ms=time_boot_ms)
        return m, m


@dataclass
class FakeVehicle:
    """The vehicle side: answers commands, streams telemetry, holds a scripted state.

    ``lockstep``: time advances ``period_s`` per received setpoint. Otherwise telemetry comes
    every ``telemetry_period_s`` of the fake clock. ``silent_after_s``: vehicle time after which
    it sends nothing more (a killed vehicle).
    """

    clock: FakeClock
    lockstep: bool = True
    period_s: float = 0.1
    telemetry_period_s: float = 0.02
    sysid: int = 1
    silent_after_s: float = math.inf
    reject_mode: list[int] = field(default_factory=list)  # MAV_RESULTs to answer first
    reject_arm: list[int] = field(default_factory=list)
    ignore_commands: bool = False
    leave_offboard_at_s: float = math.inf
    pilot_mode_at: tuple[float, int] | None = None  # (vehicle time, custom_mode): a pilot's switch
    heartbeat_at_start: bool = True
    stall_after_s: float = math.inf  # lockstep: ignore setpoints from then on, keep beaconing
    send_telemetry: bool = True
    autopilot: int = 0  # HEARTBEAT.autopilot: MAV_AUTOPILOT_GENERIC, the stub's (12: PX4)
    params: dict[str, float] = field(default_factory=dict)  # answered to PARAM_REQUEST_READ
    param_types: dict[str, int] = field(default_factory=dict)  # MAV_PARAM_TYPE of each (default REAL32)
    arm_statustext: str = ""  # sent with each refused arming (ArduPilot: "PreArm: ...")
    landed_state: int | None = None  # EXTENDED_SYS_STATE.landed_state with each HEARTBEAT (2: in air)
    x: np.ndarray = field(default_factory=lambda: hover_state((0.0, 0.0, 0.0)))
    t_s: float = 0.0
    armed: bool = False
    custom_mode: int = px4_custom_mode(4, 3)
    received: list[tuple[float, FakeMsg]] = field(default_factory=list)
    outbox: list[FakeMsg] = field(default_factory=list)
    last_setpoint_s: float = -math.inf
    _next_hb_s: float = 0.0
    _next_tel_s: float = 0.0
    _host_origin_s: float | None = None

    def __post_init__(self) -> None:
        self._host_origin_s = self.clock.t_s - self.t_s  # the vehicle may have booted long ago
        self._next_hb_s = self.t_s
        self._next_tel_s = self.t_s + self.telemetry_period_s
        if self.heartbeat_at_start:
            self._heartbeat()
            self._next_hb_s = self.t_s + 1.0
        if self.send_telemetry:
            self._telemetry()

    # vehicle -> loop
    def _emit(self, msg: FakeMsg) -> None:
        if self.t_s <= self.silent_after_s:
            self.outbox.append(msg)

    def _heartbeat(self) -> None:
        base = 1 | (128 if self.armed else 0)
        self._emit(FakeMsg("HEARTBEAT", self.sysid, 1, type=2, autopilot=self.autopilot, base_mode=base,
                           custom_mode=self.custom_mode))
        if self.landed_state is not None:
            self._emit(FakeMsg("EXTENDED_SYS_STATE", self.sysid, 1, vtol_state=0,
                               landed_state=self.landed_state))

    def _telemetry(self) -> None:
        if not self.send_telemetry:
            return
        ned = state_to_ned(self.x)
        ms = round(self.t_s * 1000)
        q = ned.q_wxyz
        r = ned.body_rates_frd_rad_s
        self._emit(FakeMsg("ATTITUDE_QUATERNION", self.sysid, 1, time_boot_ms=ms, q1=q[0], q2=q[1],
                           q3=q[2], q4=q[3], rollspeed=r[0], pitchspeed=r[1], yawspeed=r[2]))
        p, v = ned.position_ned_m, ned.velocity_ned_m_s
        self._emit(FakeMsg("LOCAL_POSITION_NED", self.sysid, 1, time_boot_ms=ms, x=p[0], y=p[1],
                           z=p[2], vx=v[0], vy=v[1], vz=v[2]))

    def _advance(self, dt_s: float) -> None:
        end = self.t_s + dt_s
        while True:
            nxt = min(self._next_hb_s, self._next_tel_s if not self.lockstep else math.inf)
            if nxt > end:
                break
            self.t_s = nxt
            if nxt == self._next_hb_s:
                self._heartbeat()
                self._next_hb_s += 1.0
            else:
                self._telemetry()
                self._next_tel_s += self.telemetry_period_s
        self.t_s = end
        self._pilot_moves()

    def _pilot_moves(self) -> None:
        if self.t_s >= self.leave_offboard_at_s and self.custom_mode == px4_custom_mode(6):
            self.custom_mode = px4_custom_mode(4, 3)
        if self.pilot_mode_at is not None and self.t_s >= self.pilot_mode_at[0]:
            self.custom_mode = self.pilot_mode_at[1]
            self.pilot_mode_at = None
            self._heartbeat()

    def on_receive(self, msg: FakeMsg) -> None:
        self.received.append((self.t_s, msg))
        kind = msg.get_type()
        if kind == "SETPOINT":
            if self.t_s >= self.stall_after_s:
                return
            self.last_setpoint_s = self.t_s
            if self.lockstep and self.t_s <= self.silent_after_s:
                self._advance(self.period_s)
                self._telemetry()
                self._emit(FakeMsg("SYSTEM_TIME", self.sysid, 1, time_boot_ms=round(self.t_s * 1000),
                                   time_unix_usec=0))  # the end-of-step marker (sitl_stub.clock)
        elif kind == "COMMAND_LONG" and not self.ignore_commands:
            self._command(msg)
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id.decode() if isinstance(msg.param_id, bytes) else str(msg.param_id)
            name = name.split("\x00", 1)[0]
            if name in self.params:
                self._emit(FakeMsg("PARAM_VALUE", self.sysid, 1, param_id=name,
                                   param_value=float(self.params[name]),
                                   param_type=self.param_types.get(name, 9),
                                   param_index=0, param_count=len(self.params)))

    def _ack(self, command: int, result: int) -> None:
        self._emit(FakeMsg("COMMAND_ACK", self.sysid, 1, command=command, result=result))

    def _command(self, msg: FakeMsg) -> None:
        if msg.command == 176:
            if self.reject_mode:
                self._ack(176, self.reject_mode.pop(0))
                return
            if self.autopilot == 3:  # ArduPilot: param2 is the mode number, no stream needed first
                self.custom_mode = int(msg.params[1])
                self._ack(176, 0)
                self._heartbeat()
                return
            main, sub = int(msg.params[1]), int(msg.params[2])
            if main == 6 and self.t_s - self.last_setpoint_s > 0.5:
                self._ack(176, 1)
                return
            self.custom_mode = px4_custom_mode(main, sub)
            self._ack(176, 0)
            self._heartbeat()
        elif msg.command == 400:
            if self.reject_arm:
                if self.arm_statustext:
                    self._emit(FakeMsg("STATUSTEXT", self.sysid, 1, severity=2, text=self.arm_statustext))
                self._ack(400, self.reject_arm.pop(0))
                return
            self.armed = bool(msg.params[0])
            self._ack(400, 0)
            self._heartbeat()
        else:
            self._ack(msg.command, 0)

    # real time: the vehicle's clock is the host clock minus an origin
    def next_event_host_s(self) -> float:
        return min(self._next_hb_s, self._next_tel_s) + (self._host_origin_s or 0.0)

    def run_next_event(self) -> None:
        """Process exactly the next heartbeat or telemetry event."""
        if self._next_hb_s <= self._next_tel_s:
            self.t_s = self._next_hb_s
            self._heartbeat()
            self._next_hb_s += 1.0
        else:
            self.t_s = self._next_tel_s
            self._telemetry()
            self._next_tel_s += self.telemetry_period_s
        self._pilot_moves()

    def sync_host(self, host_s: float) -> None:
        """Run every event due by ``host_s`` (the controller's time moved on)."""
        while self.next_event_host_s() <= host_s:
            self.run_next_event()
        self.t_s = max(self.t_s, host_s - (self._host_origin_s or 0.0))

    def sent(self, kind: str) -> list[tuple[float, FakeMsg]]:
        return [(t, m) for t, m in self.received if m.get_type() == kind]


class FakeLink:
    """Delivers the vehicle's outbox; advances the fake clock on waits."""

    description = "udp:127.0.0.1:14550 (fake)"

    def __init__(self, vehicle: FakeVehicle, clock: FakeClock, extra: list[Any] | None = None):
        self.vehicle = vehicle
        self.clock = clock
        self.extra = list(extra or [])
        self._beacon_s = -math.inf

    def recv(self, timeout_s: float) -> Any:
        if self.extra:
            return self.extra.pop(0)
        v = self.vehicle
        if not v.lockstep:
            v.sync_host(self.clock.t_s)  # the controller's computation took time
            end = self.clock.t_s + timeout_s
            while not v.outbox and v.next_event_host_s() <= end:
                self.clock.t_s = max(self.clock.t_s, v.next_event_host_s())
                v.run_next_event()
        if v.outbox:
            return v.outbox.pop(0)
        self.clock.t_s += timeout_s
        if v.lockstep and v.t_s >= v.stall_after_s and self.clock.t_s - self._beacon_s >= 1.0:
            self._beacon_s = self.clock.t_s  # a stalled lockstep vehicle still sends heartbeats
            v._heartbeat()
        return None

    def send(self, data: Any) -> None:
        self.vehicle.on_receive(data)


class FakeController:
    """Hover rotor speeds, a prediction that holds the estimate; optional cost on the clock."""

    name = "fake"

    def __init__(self, params: VehicleParams, clock: FakeClock | None = None, cost_s: float = 0.0,
                 status: SolveStatus = SolveStatus.OK, rate_dpsi: float = 0.0):
        self.params = params
        self.clock = clock
        self.cost_s = cost_s
        self.status = status
        self.rate_dpsi = rate_dpsi
        self.calls: list[tuple[float, np.ndarray, np.ndarray]] = []
        self.resets = 0
        self.omega = np.full(4, params.hover_omega_rad_s)

    def reset(self) -> None:
        self.resets += 1

    def step(self, t_s: float, x_hat: np.ndarray, reference: np.ndarray,
             params: VehicleParams | None = None) -> ControlResult:
        self.calls.append((t_s, np.array(x_hat), np.array(reference)))
        if self.clock is not None:
            self.clock.t_s += self.cost_s
        pred = np.tile(np.asarray(x_hat, dtype=float), (11, 1))
        pred[:, 5] = self.rate_dpsi  # DPSI
        return ControlResult(self.omega.copy(), virtual_inputs(self.omega, self.params), self.status,
                             self.cost_s * 1e3, 3, pred)


class HoldReference:
    """A reference that holds a point (x, y, z, ψ)."""

    def __init__(self, point: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 0.0),
                 duration_s: float = 5.0):
        self.point = np.asarray(point, dtype=float)
        self.duration_s = duration_s

    def window(self, t_s: float, ts_s: float, horizon: int) -> np.ndarray:
        return np.tile(self.point, (horizon + 1, 1))


class ListRecorder:
    """Keeps every call, for assertions."""

    def __init__(self) -> None:
        self.mavlink: list[tuple] = []
        self.json: list[tuple[str, dict, int]] = []
        self.logs: list[tuple[str, str]] = []
        self.poses = 0

    def write_mavlink(self, direction: str, data: Any, log_time_ns: int, decoded: Any = None,
                      msg_name: Any = None) -> None:
        self.mavlink.append((direction, data, log_time_ns, decoded, msg_name))

    def write_json(self, topic: str, payload: dict, log_time_ns: int, **_: Any) -> None:
        self.json.append((topic, payload, log_time_ns))

    def write_pose(self, *args: Any) -> None:
        self.poses += 1

    def write_poses(self, *args: Any) -> None:
        self.poses += 1

    def write_log(self, level: str, message: str, name: str, log_time_ns: int) -> None:
        self.logs.append((level, message))

    def topics(self) -> set[str]:
        return {t for t, _, _ in self.json}


def estimate_position(x: np.ndarray) -> np.ndarray:
    return np.array([x[X], x[Y], x[Z], x[PSI]])


__all__ = ["NX", "Decoded", "FakeClock", "FakeController", "FakeLink", "FakeMsg", "FakeVehicle",
           "FakeWire", "HoldReference", "ListRecorder"]
