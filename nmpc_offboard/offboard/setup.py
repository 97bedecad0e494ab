"""The vehicle's own thrust scale, read in preflight: PX4's hover thrust (MPC_THR_HOVER).

A normalised collective thrust means what the vehicle makes of it: PX4 scales it so that its
hover thrust parameter carries the weight (:mod:`nmpc_offboard.thrust`), and a real vehicle's
hover thrust is not its datasheet's. So before the handshake the loop asks the vehicle for the
profile's hover-thrust parameter (PARAM_REQUEST_READ, a few tries) and normalises thrust by
m·g / u_hover; a vehicle that does not answer, or answers with an unusable value, is flown on the
vehicle file's scale, and the loop says which scale it uses either way.
"""

from __future__ import annotations

from typing import Any

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.mavlink.parameters import ParamEncoding, ParamReader, ReadStatus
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
