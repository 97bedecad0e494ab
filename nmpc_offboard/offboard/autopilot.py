"""Autopilot profiles: what the phase machine must know of the autopilot it hands over with.

The handshake is the same on every autopilot (DESIGN.md §6): stream setpoints, ask with
MAV_CMD_DO_SET_MODE for the mode that obeys them, arm, fly, and at the end ask for a mode in
which the autopilot flies the vehicle itself. What differs (DESIGN.md §6a) is data: the mode
numbers, how HEARTBEAT.custom_mode says which mode the vehicle is in, and which setpoint
messages the vehicle obeys. An :class:`AutopilotProfile` holds exactly that, so another
autopilot is another profile object; none of the loop's logic changes.

The profile is chosen from the vehicle's first HEARTBEAT (``autopilot``, :func:`profile_for`):
PX4 (MAV_AUTOPILOT_PX4) takes SET_ATTITUDE_TARGET only, reports PWM in ACTUATOR_OUTPUT_STATUS
and tells its hover thrust in MPC_THR_HOVER; ArduPilot Copter (MAV_AUTOPILOT_ARDUPILOTMEGA)
flies GUIDED on SET_ATTITUDE_TARGET, which it obeys at once from anyone, so nothing is streamed
to it before the handshake, and it takes the thrust field as throttle only with GUID_OPTIONS
bit 3; the bundled stub announces itself as a generic autopilot (MAV_AUTOPILOT_GENERIC) with
PX4's custom modes, obeys every output mode and reports rotor speeds. Any other autopilot is
refused before anything is sent.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.errors import VehicleRefusedError
from nmpc_offboard.mavlink.modes import (
    COPTER_GUIDED,
    COPTER_LAND,
    COPTER_LOITER,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    copter_mode_name,
    px4_mode_name,
    px4_mode_parts,
)
from nmpc_offboard.mavlink.vehicle import (
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    VehicleStatus,
)


@dataclass(frozen=True)
class ModeRequest:
    """A mode to ask for: its name (in logs and messages) and MAV_CMD_DO_SET_MODE's param2 on.

    PX4 takes (main mode, sub mode); ArduPilot the mode number alone.
    """

    name: str
    params: tuple[float, ...]


@dataclass(frozen=True)
class RequiredBits:
    """An integer parameter whose ``bits`` must all be set before the vehicle may be flown: what
    our setpoints mean depends on it (ArduPilot: GUID_OPTIONS bit 3, thrust as throttle rather
    than a climb rate), and a setpoint read the other way must never be flown.

    ``meaning`` says in the refusal what the bits make the vehicle do.
    """

    param: str
    bits: int
    meaning: str


@dataclass(frozen=True)
class AutopilotProfile:
    """Mode numbers and accepted outputs of one autopilot.

    Attributes
    ----------
    name : short name of the profile (messages).
    fly : the mode in which the vehicle obeys our setpoints (PX4: OFFBOARD).
    handback : the modes to hand the vehicle back to, by ``OffboardConfig.handback``
        (``"loiter"``, ``"land"``).
    outputs : the output modes whose setpoint messages the vehicle obeys.
    describe_mode : HEARTBEAT.custom_mode → the mode's name.
    flies_in : HEARTBEAT.custom_mode → whether that is the ``fly`` mode.
    default_output : the output flown when none is asked for (the best the vehicle obeys).
    reports_rotor_speeds : whether ACTUATOR_OUTPUT_STATUS carries rotor speeds (rad/s); where it
        does not (PX4: PWM µs), the estimator and motor-health detection must not read it.
    hover_thrust_param : the parameter that holds the normalised hover thrust (PX4:
        MPC_THR_HOVER), read at start to scale the thrust; None: the vehicle file's scale.
    start_frame : whether missions are flown in the vehicle's start frame by default (origin
        where the flight begins, x along the heading; a landed vehicle takes off first) rather
        than the autopilot's local frame.
    estimator : the estimator ``--estimator auto`` flies on: "ekf" (ours, on the vehicle's
        telemetry) or "telemetry" (the vehicle's own estimate).
    streams_before_handshake : whether setpoints are streamed before the vehicle is in the
        ``fly`` mode and armed. PX4 accepts OFFBOARD only while a stream is alive, so it gets
        idle (ground) or hover (air) setpoints first; ArduPilot obeys SET_ATTITUDE_TARGET in
        GUIDED at once from anyone and needs no stream, so a setpoint before the controller owns
        the flight could only move a vehicle someone else flies: nothing is sent until then.
    required_bits : parameters read in preflight whose bits must be set, else the run is
        refused before the handshake (:class:`RequiredBits`).
    retries_arming : whether a refused arming is retried until ``OffboardConfig.arm_timeout_s``
        (ArduPilot refuses it while its pre-arm checks fail, for tens of seconds after boot),
        rather than ending the handshake at once.
    setpoint_leads_s : per output mode (its value), how far ahead in the plan each setpoint is
        sampled, (attitude and rates, thrust), s: how long the vehicle's own loops take to follow
        each, so that the vehicle follows the plan instead of lagging it.
    """

    name: str
    fly: ModeRequest
    handback: Mapping[str, ModeRequest]
    outputs: frozenset[OutputMode]
    describe_mode: Callable[[int], str]
    flies_in: Callable[[int], bool]
    default_output: OutputMode = OutputMode.ROTORS
    reports_rotor_speeds: bool = True
    hover_thrust_param: str | None = None
    start_frame: bool = False
    setpoint_leads_s: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    estimator: str = "ekf"
    streams_before_handshake: bool = True
    required_bits: tuple[RequiredBits, ...] = ()
    retries_arming: bool = False

    def mode_name(self, vehicle: VehicleStatus) -> str:
        """The vehicle's mode as its latest HEARTBEAT says (``UNKNOWN`` before one came)."""
        return self.describe_mode(vehicle.custom_mode) if vehicle.heartbeats else "UNKNOWN"

    def in_fly_mode(self, vehicle: VehicleStatus) -> bool:
        """Whether the vehicle's latest HEARTBEAT puts it in the mode that obeys our setpoints."""
        return vehicle.heartbeats > 0 and self.flies_in(vehicle.custom_mode)

    def set_mode_params(self, request: ModeRequest, armed: bool) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE's parameters for ``request``: param1 the base mode (custom modes
        on, the armed flag kept as it is: a set-mode must not disarm), then the profile's own."""
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return (float(base), *request.params)

    def check_output(self, output: OutputMode) -> None:
        """Refuse an output mode whose setpoints this autopilot would not obey."""
        if output not in self.outputs:
            allowed = ", ".join(sorted(m.value for m in self.outputs))
            raise VehicleRefusedError(f"--output {output.value}: {self.name} does not obey it; "
                                      f"choose one of {allowed}")

    def output_for(self, asked: OutputMode | None) -> OutputMode:
        """The output to fly: ``asked`` if the vehicle obeys it (else refused), or the default."""
        if asked is None:
            return self.default_output
        self.check_output(asked)
        return asked


def _px4_in_offboard(custom_mode: int) -> bool:
    return px4_mode_parts(custom_mode)[0] == PX4_MAIN_OFFBOARD


_PX4_FLY = ModeRequest("OFFBOARD", (float(PX4_MAIN_OFFBOARD), 0.0))
_PX4_HANDBACK = {"loiter": ModeRequest("AUTO.LOITER", (float(PX4_MAIN_AUTO), float(PX4_SUB_AUTO_LOITER))),
                 "land": ModeRequest("AUTO.LAND", (float(PX4_MAIN_AUTO), float(PX4_SUB_AUTO_LAND)))}

# The SITL stub (PX4's custom-mode encoding): OFFBOARD to fly, AUTO.LOITER or AUTO.LAND to hand
# back; it obeys rotor speeds, thrust + torques and body rates (not attitude targets), reports its
# rotor speeds, and starts at the local origin facing east (its local frame is the start frame).
PX4_STUB = AutopilotProfile(
    name="the PX4-like SITL stub",
    fly=_PX4_FLY,
    handback=_PX4_HANDBACK,
    outputs=frozenset((OutputMode.ROTORS, OutputMode.THRUST_TORQUE, OutputMode.RATES)),
    describe_mode=px4_mode_name,
    flies_in=_px4_in_offboard,
)

# PX4 (v1.14+): SET_ATTITUDE_TARGET only (actuator setpoints are not taken over MAVLink), its
# own rate and attitude loops, PWM in ACTUATOR_OUTPUT_STATUS, MPC_THR_HOVER for the thrust scale;
# it boots wherever the vehicle stands, facing wherever it faces.
PX4 = AutopilotProfile(
    name="PX4",
    fly=_PX4_FLY,
    handback=_PX4_HANDBACK,
    outputs=frozenset((OutputMode.ATTITUDE, OutputMode.RATES)),
    describe_mode=px4_mode_name,
    flies_in=_px4_in_offboard,
    default_output=OutputMode.ATTITUDE,
    reports_rotor_speeds=False,
    hover_thrust_param="MPC_THR_HOVER",
    start_frame=True,
    # Measured on PX4 SIH (docs/px4.md): the attitude follows its target ≈ 0.15 s later (MC_ROLL_P
    # 6.5 behind the rate loop), the thrust ≈ 0.05 s (the motors' time constant); the rate loop
    # follows a rate within a few tens of milliseconds.
    setpoint_leads_s={"attitude": (0.15, 0.05), "rates": (0.03, 0.05)},
    # EKF2's LOCAL_POSITION_NED on SIH is not self-consistent (velocity off the position's
    # derivative by up to 0.3 m/s for seconds, resets): our EKF on it gates position and
    # attitude samples and goes unhealthy, PX4's own estimate flies (docs/px4.md).
    estimator="telemetry",
)


def _copter_in_guided(custom_mode: int) -> bool:
    return int(custom_mode) == COPTER_GUIDED


# ArduPilot Copter (4.7-dev SITL, DESIGN.md §6a): GUIDED to fly, LOITER or LAND to hand back, the
# mode number in custom_mode; SET_ATTITUDE_TARGET only (attitude, or all three rates), obeyed in
# GUIDED at once from anyone, so nothing is streamed before the handshake; its thrust field is
# throttle only with GUID_OPTIONS bit 3 (else a climb rate, 0.5 holding altitude), its hover
# throttle MOT_THST_HOVER (learned in flight). Arming is refused ("PreArm: ...") until its EKF
# has a position, ~40 s after boot: retried. No ACTUATOR_OUTPUT_STATUS. A stream that stops
# leaves the vehicle to GUID_TIMEOUT (3 s): it levels and holds altitude.
ARDUPILOT = AutopilotProfile(
    name="ArduPilot",
    fly=ModeRequest("GUIDED", (float(COPTER_GUIDED),)),
    handback={"loiter": ModeRequest("LOITER", (float(COPTER_LOITER),)),
              "land": ModeRequest("LAND", (float(COPTER_LAND),))},
    outputs=frozenset((OutputMode.ATTITUDE, OutputMode.RATES)),
    describe_mode=copter_mode_name,
    flies_in=_copter_in_guided,
    default_output=OutputMode.ATTITUDE,
    reports_rotor_speeds=False,
    hover_thrust_param="MOT_THST_HOVER",
    start_frame=True,
    # Not measured yet: the setpoints are sampled where they apply (no lead).
    # Its own estimate (EKF3's LOCAL_POSITION_NED and attitude): our EKF's process model would
    # have to know ArduPilot's attitude loop, throttle curve (MOT_THST_EXPO) and angle boost,
    # which it does not, and it has not been measured against this autopilot.
    estimator="telemetry",
    streams_before_handshake=False,
    required_bits=(RequiredBits("GUID_OPTIONS", 8, "SET_ATTITUDE_TARGET's thrust as "
                                "throttle (without it, a climb rate)"),),
    retries_arming=True,
)

MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
_PROFILES = {MAV_AUTOPILOT_GENERIC: PX4_STUB, MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT,
             MAV_AUTOPILOT_PX4: PX4}


def profile_for(autopilot: int) -> AutopilotProfile:
    """The profile of a vehicle whose HEARTBEAT says ``autopilot`` (MAV_AUTOPILOT); an autopilot
    without one is refused (:class:`~nmpc_offboard.errors.VehicleRefusedError`)."""
    profile = _PROFILES.get(int(autopilot))
    if profile is None:
        raise VehicleRefusedError(f"autopilot type {int(autopilot)} (MAV_AUTOPILOT) is not "
                                  "supported: this controller flies PX4, ArduPilot Copter and the "
                                  "bundled sitl-stub")
    return profile
