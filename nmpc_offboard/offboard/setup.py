"""What is read from the vehicle in preflight: its thrust scale (PX4's MPC_THR_HOVER, ArduPilot's
MOT_THST_HOVER) and the option bits without which our setpoints would mean something else.

A normalised collective thrust means what the vehicle makes of it: PX4 scales it so that its
hover thrust parameter carries the weight (:mod:`nmpc_offboard.thrust`), and a real vehicle's
hover thrust is not its datasheet's. So before the handshake the loop asks the vehicle for the
profile's hover-thrust parameter (PARAM_REQUEST_READ, a few tries) and normalises thrust by
m·g / u_hover; a vehicle that does not answer, or answers with an unusable value, is flown on the
vehicle file's scale, and the loop says which scale it uses either way.

Some autopilots read a setpoint's fields by an option (ArduPilot: SET_ATTITUDE_TARGET's thrust is
a climb rate unless GUID_OPTIONS bit 3 is set). Flying one field as the other is a fall or a
runaway climb, so those options are read too (:class:`RequiredBitsCheck`) and a vehicle without
them, or that does not say, is refused before the handshake.
"""

from __future__ import annotations

from typing import Any

from nmpc_offboard.errors import ParamsError, VehicleRefusedError
from nmpc_offboard.mavlink.parameters import ParamEncoding, ParamReader, ReadStatus
from nmpc_offboard.offboard.autopilot import RequiredBits
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.thrust import ThrustModel


class ThrustScaleReader:
    """Reads the hover-thrust parameter (None: nothing to read, the file's scale at once).

    Parameters
    ----------
    param : the parameter's name (PX4: "MPC_THR_HOVER"), or None.
    params : the vehicle file (its weight m·g, and its own scale b·ΣΩ_max² as the fallback).
    target_system, target_component : the autopilot.
    encoding : the vehicle's parameter encoding.
    """

    def __init__(self, param: str | None, params: VehicleParams, target_system: int,
                 target_component: int, encoding: ParamEncoding = ParamEncoding.BYTEWISE):
        self.params = params
        self.reader = (None if param is None else
                       ParamReader(param, target_system, target_component, encoding, timeout_s=0.5,
                                   requests=4))
        self.model: ThrustModel | None = None if param is not None else ThrustModel.from_params(params)

    @property
    def done(self) -> bool:
        """Whether the scale is known (read, or given up on)."""
        return self.model is not None

    def poll(self, now_s: float) -> Any | None:
        """The PARAM_REQUEST_READ to send now, if any (``now_s``: the control clock)."""
        if self.reader is None or self.done:
            return None
        request = self.reader.poll(now_s)
        if self.reader.done:
            self._finish()
        return request

    def feed(self, msg: Any, now_s: float) -> bool:
        """A PARAM_VALUE (or anything else); True when it settled the scale."""
        if self.reader is None or self.done or not self.reader.feed(msg, now_s):
            return False
        self._finish()
        return True

    def _finish(self) -> None:
        assert self.reader is not None
        read = self.reader.result
        weight_n = self.params.mass_kg * self.params.gravity_m_s2
        file_model = ThrustModel.from_params(self.params)
        file_hover = file_model.hover_thrust(weight_n)
        if read.status is ReadStatus.OK:
            try:
                self.model = ThrustModel.from_hover(weight_n, float(read.value or 0.0), source=(
                    f"{read.name} {float(read.value or 0.0):.4g} read from the vehicle"))
                return
            except ParamsError:
                why = f"{read.name} = {read.value!r} is not a hover thrust in (0, 1)"
        else:
            why = f"{read.name}: {read.status.value} after {read.requests} request(s)"
        self.model = ThrustModel(file_model.full_thrust_n, source=(
            f"the vehicle file's hover thrust {file_hover:.4g} ({why})"))

    def describe(self) -> str:
        """The scale in use, for the log and the status line."""
        if self.model is None:
            return "thrust scale not known yet"
        weight_n = self.params.mass_kg * self.params.gravity_m_s2
        return (f"thrust scale: {self.model.source}: hover at "
                f"{self.model.hover_thrust(weight_n):.3f}, full thrust {self.model.full_thrust_n:.2f} N")

    def summary(self) -> dict[str, Any] | None:
        """The summary's ``thrust_scale`` (None before it is known)."""
        if self.model is None:
            return None
        weight_n = self.params.mass_kg * self.params.gravity_m_s2
        return {"source": self.model.source, "full_thrust_n": self.model.full_thrust_n,
                "hover_thrust": self.model.hover_thrust(weight_n)}


class RequiredBitsCheck:
    """Reads the profile's required option parameters, one after the other, and refuses a
    vehicle on which one lacks its bits, or that does not answer (what its setpoints would mean
    is then unknown).

    Parameters
    ----------
    required : the parameters and their bits (none: done at once).
    target_system, target_component : the autopilot.
    encoding : the vehicle's parameter encoding (ArduPilot: integers cast to float).
    """

    def __init__(self, required: tuple[RequiredBits, ...], target_system: int, target_component: int,
                 encoding: ParamEncoding = ParamEncoding.BYTEWISE):
        self._pending = list(required)
        self._target = (target_system, target_component, encoding)
        self._reader = self._next_reader()
        self.confirmed: list[str] = []  # "GUID_OPTIONS = 8" of each parameter found set

    def _next_reader(self) -> ParamReader | None:
        if not self._pending:
            return None
        system, component, encoding = self._target
        return ParamReader(self._pending[0].param, system, component, encoding, timeout_s=0.5, requests=4)

    @property
    def done(self) -> bool:
        """Whether every required parameter was read and found set."""
        return self._reader is None

    def poll(self, now_s: float) -> Any | None:
        """The PARAM_REQUEST_READ to send now, if any; raises
        :class:`~nmpc_offboard.errors.VehicleRefusedError` once a parameter went unanswered."""
        if self._reader is None:
            return None
        request = self._reader.poll(now_s)
        if self._reader.done:
            self._judge()
            return self.poll(now_s)
        return request

    def feed(self, msg: Any, now_s: float) -> bool:
        """A PARAM_VALUE (or anything else); True when it answered the current read. Raises
        :class:`~nmpc_offboard.errors.VehicleRefusedError` when the bits are not set."""
        if self._reader is None or not self._reader.feed(msg, now_s):
            return False
        self._judge()
        return True

    def _judge(self) -> None:
        assert self._reader is not None
        need = self._pending.pop(0)
        read = self._reader.result
        self._reader = self._next_reader()
        if read.status is not ReadStatus.OK:
            raise VehicleRefusedError(
                f"{need.param} could not be read ({read.status.value} after {read.requests} "
                f"request(s)): without bit value {need.bits} set the vehicle does not take "
                f"{need.meaning}; refusing to fly")
        value = float(read.value or 0.0)
        bits = int(value) if value.is_integer() else None  # a bit field is an integer
        if bits is None or bits & need.bits != need.bits:
            suggested = need.bits if bits is None else bits | need.bits
            raise VehicleRefusedError(
                f"{need.param} = {read.value!r} lacks bit value {need.bits}, so the vehicle does "
                f"not take {need.meaning}; set {need.param}={suggested} on the vehicle and start "
                "again")
        self.confirmed.append(f"{need.param} = {bits}")
