"""PX4's own position control flying our missions: the baseline the NMPC on PX4 is measured against.

The same mission as ``nmpc-offboard --trajectory NAME`` (the built-in reference behind
:func:`~nmpc_offboard.placement.with_takeoff`), placed in the same start frame (origin: the
vehicle's LOCAL_POSITION_NED when the flight begins, x axis: its heading then), streamed as
SET_POSITION_TARGET_LOCAL_NED at ``rate_hz``: position, velocity and acceleration feed-forward
(central differences of the reference) and heading, converted to NED by
:mod:`nmpc_offboard.frames`. PX4 takes OFFBOARD only once a setpoint stream is alive (> 2 Hz,
for its COM_OF_LOSS_T): the stream holds the mission's first point for ``prestream_s`` before
MAV_CMD_DO_SET_MODE (main mode 6) and the arming command go out; mission time t = 0 is the
moment PX4's HEARTBEAT shows it armed in OFFBOARD. At the end the vehicle is handed to
AUTO.LOITER. The flight's summary carries the marks of :class:`~tests.support.px4_flight.FlightMarks`,
so both controllers are scored by one function, :func:`~tests.support.px4_flight.score_flight`.

A true step (the 1 m step) has no derivative: where the difference quotients exceed what a
vehicle can fly (:data:`MAX_FEEDFORWARD_SPEED_M_S`, :data:`MAX_FEEDFORWARD_ACCEL_M_S2`) the
feed-forward is zero, and PX4 sees a position step, as the NMPC does.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from nmpc_offboard.frames import (
    NedTelemetry,
    attitude_from_ned,
    enu_to_ned,
    euler_zyx_from_rotation,
    ned_to_enu,
    rotation_enu_flu_to_ned_frd,
    rotation_from_euler_zyx,
    state_from_ned,
)
from nmpc_offboard.mavlink.modes import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LOITER,
    px4_mode_name,
    px4_mode_parts,
)
from nmpc_offboard.model import NX, PSI
from nmpc_offboard.placement import StartFrame, with_takeoff
from nmpc_offboard.reference import Reference, reference_from_name
from tests.support.px4_flight import FlightMarks, FlightOutcome, TruthRecorder, TruthTrace, finish_outcome
from tests.support.px4_sitl import Px4Sitl

CONTROLLER = "px4-position"
RATE_HZ = 50.0
PRESTREAM_S = 1.0  # PX4 wants the stream alive ≥ 0.5 s (COM_OF_LOSS_T 1.0 s on SIH) first
DIFF_STEP_S = 0.02  # central differences of the reference for the feed-forward
MAX_FEEDFORWARD_SPEED_M_S = 10.0  # beyond these a difference quotient is a jump, not a motion
MAX_FEEDFORWARD_ACCEL_M_S2 = 30.0
TELEMETRY_WAIT_S = 20.0  # for position and attitude telemetry once PX4 is ready
COMMAND_TIMEOUT_S = 5.0  # for OFFBOARD + armed, and for the hand-back
COMMAND_RETRY_S = 0.5
TELEMETRY_TIMEOUT_S = 1.0  # no LOCAL_POSITION_NED (30 Hz) for this long = link lost
# position, velocity, acceleration (not forces) and yaw; the yaw rate is left to PX4
TYPE_MASK = mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED


@dataclass(frozen=True)
class PositionTarget:
    """One setpoint in the local ENU frame (m, m/s, m/s², rad; heading ψ ENU)."""

    position_enu_m: np.ndarray
    velocity_enu_m_s: np.ndarray
    accel_enu_m_s2: np.ndarray
    yaw_enu_rad: float


def target_at(reference: Reference, t_s: float, h_s: float = DIFF_STEP_S) -> PositionTarget:
    """``reference`` (already placed in the local frame) at ``t_s`` with its feed-forward: the
    central differences over ±``h_s`` (one-sided at t = 0), zero across a jump."""
    before, now, after = reference.sample([max(t_s - h_s, 0.0), t_s, t_s + h_s])
    span = (t_s + h_s) - max(t_s - h_s, 0.0)
    velocity = (after[:3] - before[:3]) / span
    accel = (after[:3] - 2.0 * now[:3] + before[:3]) / (h_s * h_s) if t_s >= h_s else np.zeros(3)
    if (np.linalg.norm(velocity) > MAX_FEEDFORWARD_SPEED_M_S
            or np.linalg.norm(accel) > MAX_FEEDFORWARD_ACCEL_M_S2):
        velocity, accel = np.zeros(3), np.zeros(3)
    return PositionTarget(now[:3], velocity, accel, float(now[3]))


def yaw_ned_rad(yaw_enu_rad: float) -> float:
    """A heading ψ (ENU, from east, counter-clockwise) as MAVLink's yaw (NED, from north,
    clockwise), through the attitude matrices of :mod:`nmpc_offboard.frames`."""
    R = rotation_enu_flu_to_ned_frd(rotation_from_euler_zyx(0.0, 0.0, yaw_enu_rad))
    return euler_zyx_from_rotation(R)[2]


def position_target_msg(target: PositionTarget, time_boot_ms: int, target_system: int) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED of ``target`` (LOCAL_NED; position, velocity, acceleration
    and yaw)."""
    p, v, a = (enu_to_ned(x) for x in (target.position_enu_m, target.velocity_enu_m_s, target.accel_enu_m_s2))
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, target_system, 1, mavlink2.MAV_FRAME_LOCAL_NED, TYPE_MASK,
        *(float(x) for x in (*p, *v, *a)), yaw_ned_rad(target.yaw_enu_rad), 0.0)


def command_msg(target_system: int, command: int, *params: float) -> Any:
    """COMMAND_LONG to the autopilot (component 1), seven parameters."""
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return mavlink2.MAVLink_command_long_message(target_system, 1, command, 0, *p)


class VehicleView:
    """What the flight needs to know of PX4, from its offboard-link telemetry."""

    def __init__(self, sysid: int):
        self.sysid = sysid
        self.position_ned_m: np.ndarray | None = None
        self.position_host_s = -math.inf
        self.q_wxyz: np.ndarray | None = None
        self.base_mode = 0
        self.custom_mode = 0
        self.heartbeats = 0
        self.acks: list[tuple[int, int]] = []  # (command, result)
        self.rates_frd_rad_s = np.zeros(3)
        # PX4's own estimate as states (5a) with arrival times: what its controller believed
        self.estimate_ns: list[int] = []
        self.estimate_states: list[np.ndarray] = []

    def feed(self, msgs: list[Any], now_s: float) -> None:
        for m in msgs:
            if m.get_srcSystem() != self.sysid or m.get_srcComponent() != 1:
                continue
            kind = m.get_type()
            if kind == "LOCAL_POSITION_NED":
                self.position_ned_m, self.position_host_s = np.array([m.x, m.y, m.z]), now_s
                self._record_estimate(np.array([m.vx, m.vy, m.vz]))
            elif kind == "ATTITUDE_QUATERNION":
                self.q_wxyz = np.array([m.q1, m.q2, m.q3, m.q4])
                self.rates_frd_rad_s = np.array([m.rollspeed, m.pitchspeed, m.yawspeed])
            elif kind == "HEARTBEAT":
                self.base_mode, self.custom_mode = m.base_mode, m.custom_mode
                self.heartbeats += 1
            elif kind == "COMMAND_ACK":
                self.acks.append((m.command, m.result))

    def _record_estimate(self, velocity_ned_m_s: np.ndarray) -> None:
        if self.q_wxyz is None or self.position_ned_m is None:
            return
        yaw_ref = self.estimate_states[-1][PSI] if self.estimate_states else 0.0
        telemetry = NedTelemetry(self.position_ned_m, velocity_ned_m_s, self.q_wxyz, self.rates_frd_rad_s)
        self.estimate_ns.append(time.time_ns())
        self.estimate_states.append(state_from_ned(telemetry, yaw_ref))

    def estimate_trace(self) -> TruthTrace:
        """PX4's estimate as a trace (its local frame), for the same scoring as the truth."""
        return TruthTrace(np.array(self.estimate_ns, dtype=np.int64),
                          np.array(self.estimate_states).reshape(-1, NX))

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & ARMED)

    @property
    def offboard(self) -> bool:
        return px4_mode_parts(self.custom_mode)[0] == PX4_MAIN_OFFBOARD

    @property
    def mode(self) -> str:
        return px4_mode_name(self.custom_mode) + (" armed" if self.armed else "")

    def start_frame(self) -> StartFrame:
        """Where the vehicle stands and faces now, in PX4's local frame (ENU)."""
        assert self.position_ned_m is not None and self.q_wxyz is not None
        heading = float(attitude_from_ned(self.q_wxyz, None)[0][2])
        return StartFrame(tuple(ned_to_enu(self.position_ned_m)), heading)


class PositionControlFlight:
    """One flight of a mission by PX4's position controller (see the module docstring)."""

    def __init__(self, px4: Px4Sitl, trajectory: str, rate_hz: float = RATE_HZ,
                 speed_factor: float = 1.0, prestream_s: float = PRESTREAM_S, settle_s: float = 0.0):
        self.px4, self.trajectory, self.speed_factor = px4, trajectory, float(speed_factor)
        self.settle_s = settle_s
        self.period_s, self.prestream_s = 1.0 / rate_hz, prestream_s
        base = reference_from_name(trajectory)
        self.mission = with_takeoff(base)  # what nmpc-offboard flies: the default climb
        self.takeoff_s = self.mission.duration_s - base.duration_s
        self.vehicle = VehicleView(px4.sysid)
        self.placed: Reference | None = None
        self.sent = 0
        self.t0_host_s = time.monotonic()

    # ---- the wire ------------------------------------------------------------------------------
    def pump(self, until: Callable[[], bool], timeout_s: float, t_mission: Callable[[], float],
             every: Callable[[], None] | None = None) -> bool:
        """Stream setpoints of ``t_mission()`` at the rate and read telemetry until ``until()``
        (True) or ``timeout_s`` (False); ``every`` runs once per period (command retries)."""
        deadline = time.monotonic() + timeout_s
        next_send = time.monotonic()
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now >= next_send:
                self._send_setpoint(t_mission())
                if every is not None:
                    every()
                next_send += self.period_s
            self.vehicle.feed(self.px4.recv(max(next_send - time.monotonic(), 0.0)), time.monotonic())
            if until():
                return True
        return False

    def _send_setpoint(self, t_s: float) -> None:
        if self.placed is None:
            return
        boot_ms = int((time.monotonic() - self.t0_host_s) * 1000.0)
        self.px4.send(position_target_msg(target_at(self.placed, t_s), boot_ms, self.px4.sysid))
        self.sent += 1

    def _retrying(self, *commands: tuple[int, tuple[float, ...]]) -> Callable[[], None]:
        """A callback that sends ``commands`` every COMMAND_RETRY_S."""
        last = [-math.inf]

        def every() -> None:
            if time.monotonic() - last[0] >= COMMAND_RETRY_S:
                last[0] = time.monotonic()
                for command, params in commands:
                    self.px4.send(command_msg(self.px4.sysid, command, *params))

        return every

    # ---- the flight ------------------------------------------------------------------------------
    def wait_ready(self, settle_s: float = 0.0) -> None:
        """Until PX4 accepts arming (:meth:`Px4Sitl.wait_ready`) and streams position and
        attitude, then ``settle_s`` more (its estimator converging on the ground)."""
        self.px4.wait_ready()
        deadline = time.monotonic() + TELEMETRY_WAIT_S
        v = self.vehicle
        while v.position_ned_m is None or v.q_wxyz is None:
            if time.monotonic() > deadline:
                raise AssertionError("no LOCAL_POSITION_NED and ATTITUDE_QUATERNION within "
                                     f"{TELEMETRY_WAIT_S} s")
            v.feed(self.px4.recv(0.1), time.monotonic())
        settled = time.monotonic() + settle_s
        while (left := settled - time.monotonic()) > 0.0:
            v.feed(self.px4.recv(min(left, 0.1)), time.monotonic())

    def engage(self) -> tuple[bool, str]:
        """Pre-stream, then OFFBOARD and arm; (engaged, message)."""
        self.pump(lambda: False, self.prestream_s, lambda: 0.0)
        v = self.vehicle
        commands = ((mavlink2.MAV_CMD_DO_SET_MODE, (float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                                                    float(PX4_MAIN_OFFBOARD), 0.0)),
                    (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)))
        if self.pump(lambda: v.armed and v.offboard, COMMAND_TIMEOUT_S, lambda: 0.0,
                     self._retrying(*commands)):
            return True, "armed in OFFBOARD"
        return False, (f"not armed in OFFBOARD within {COMMAND_TIMEOUT_S} s (mode {v.mode}, "
                       f"acks {v.acks[-4:]})")

    def run_mission(self, start_ns: int) -> tuple[str, str, float]:
        """Stream the mission to its end; (exit reason, message, mission time flown)."""
        v = self.vehicle

        def t_mission() -> float:
            return (time.time_ns() - start_ns) / 1e9 * self.speed_factor

        def stop() -> bool:
            return (t_mission() >= self.mission.duration_s or not (v.armed and v.offboard)
                    or time.monotonic() - v.position_host_s > TELEMETRY_TIMEOUT_S)

        self.pump(stop, self.mission.duration_s / self.speed_factor + 5.0, t_mission)
        flown = min(t_mission(), self.mission.duration_s)
        if not (v.armed and v.offboard):
            return "vehicle_took_control", f"PX4 left OFFBOARD at t={flown:.2f} s (mode {v.mode})", flown
        if time.monotonic() - v.position_host_s > TELEMETRY_TIMEOUT_S:
            return "link_lost", f"no LOCAL_POSITION_NED for {TELEMETRY_TIMEOUT_S} s at t={flown:.2f} s", flown
        return "completed", "mission complete", flown

    def hand_back(self, hold_s: float) -> bool:
        """AUTO.LOITER (the armed flag kept), still streaming the last setpoint meanwhile."""
        v = self.vehicle
        base = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (ARMED if v.armed else 0))
        loiter = (mavlink2.MAV_CMD_DO_SET_MODE, (base, float(PX4_MAIN_AUTO), float(PX4_SUB_AUTO_LOITER)))
        return self.pump(lambda: px4_mode_parts(v.custom_mode) == (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
                         COMMAND_TIMEOUT_S, lambda: hold_s, self._retrying(loiter))

    def fly(self) -> dict[str, Any]:
        """Engage, fly, hand back; the flight's summary (with :class:`FlightMarks`' fields)."""
        self.wait_ready(self.settle_s)
        start = self.vehicle.start_frame()
        self.placed = start.place(self.mission)
        engaged, message = self.engage()
        start_ns = time.time_ns()
        marks = FlightMarks(start_ns, self.takeoff_s, start, self.mission.name)
        summary: dict[str, Any] = {"controller": CONTROLLER, **marks.as_summary(), "sent": 0}
        if not engaged:
            summary.update(ok=False, exit_reason="handshake_refused", message=message, sim_s=0.0)
            return summary
        reason, message, flown = self.run_mission(start_ns)
        handed_back = self.hand_back(flown)
        summary.update(ok=reason == "completed" and handed_back, exit_reason=reason,
                       message=message if handed_back else f"{message}; AUTO.LOITER not confirmed",
                       sim_s=flown, vehicle_mode=self.vehicle.mode, sent=self.sent)
        return summary


def fly_px4_position(px4: Px4Sitl, trajectory: str, speed_factor: float = 1.0,
                     rate_hz: float = RATE_HZ, settle_s: float = 0.0) -> FlightOutcome:
    """Fly ``trajectory`` with PX4's position control on a booted ``px4`` (its offboard link still
    ours) and score it on the truth, as :func:`~tests.support.px4_flight.fly_nmpc_offboard` does
    for our controller. An AssertionError when PX4 never gets ready; every other failure is in
    the outcome."""
    flight = PositionControlFlight(px4, trajectory, rate_hz, speed_factor, settle_s=settle_s)
    started = time.monotonic()
    with TruthRecorder(px4.ports.display_listen) as recorder:
        summary = flight.fly()
        truth = recorder.stop()
    summary["wall_s"] = time.monotonic() - started
    rc = 0 if summary["ok"] else 1
    return finish_outcome(summary, rc, "", truth, trajectory, speed_factor, summary["wall_s"], px4.console(),
                          flight.vehicle.estimate_trace())


__all__ = ["CONTROLLER", "PositionControlFlight", "PositionTarget", "command_msg", "fly_px4_position",
           "position_target_msg", "target_at", "yaw_ned_rad"]
