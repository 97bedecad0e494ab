"""The baselines by name (``simulate --controller``)."""

from __future__ import annotations

from nmpc_offboard.control.baselines.lmpc import LinearMpc, LinearMpcConfig
from nmpc_offboard.control.baselines.pid import CascadedPid, PidConfig
from nmpc_offboard.control.interface import Controller
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.params import VehicleParams

BASELINES: tuple[str, ...] = ("lmpc", "pid")


def make_baseline(name: str, params: VehicleParams, ts_s: float = 0.1, horizon: int = 10) -> Controller:
    """The baseline controller ``name`` ("lmpc" or "pid") with default settings at period ts_s."""
    if name == "lmpc":
        return LinearMpc(params, LinearMpcConfig(ts_s=ts_s, horizon=horizon))
    if name == "pid":
        return CascadedPid(params, PidConfig.for_period(ts_s))
    raise ParamsError("controller", name, f"one of {', '.join(BASELINES)}")
