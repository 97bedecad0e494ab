"""Link faults between the offboard loop and the stub: loss, latency, jitter, cuts, and taking
control back afterwards.

Most tests fly on a virtual clock (``tests/support/virtual_link.py``: the proxy's fault schedule, a
free-running vehicle, no dependence on the machine's load); two fly over real loopback UDP
through :class:`sitl_stub.linkproxy.LinkProxy` with the controller as a child process.

Proved: the harness flies the mission within bounds on a clean link; a 2 s cut mid-flight
triggers the stub's failsafe (hold, then land) about ``offboard_timeout_s`` after the last
setpoint; the controller stops commanding (link lost) or, if it rode out the cut, sees the
vehicle out of OFFBOARD and stops; nothing puts the vehicle back in OFFBOARD except a new
handshake (setpoint stream, DO_SET_MODE acknowledged); with 5 % loss and 20 ± 10 ms latency the
step mission is flown within bounds (the EKF takes the rotor speeds the vehicle reports, with
the switching-time uncertainty; setpoints go out three times a period). With the paper's
problem (±π/2 angle bounds, λ_Δu = 0.1) the NMPC pitches to ~90° on the 1 m step and switches
rotors between 0 and Ω_max; a late command then holds a full torque too long, and of seeds 0-5
of this schedule only some fly within bounds. With flying's defaults (``fly``/``demo``: a
0.5 rad tilt limit, λ_Δu = 1) every seed does, the true tilt staying near the limit
(``bench/lossy_seeds.py`` measures all of them; seeds 3 and 5, the last two lost, are tested).
"""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_offboard.cli.fly import FLY_MAX_TILT_RAD, FLY_SLEW_WEIGHT
from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig
from nmpc_offboard.model import PHI, THETA, X, Y, Z
from nmpc_offboard.reference import hover_reference, step_reference
from sitl_stub.autopilot import Mode
from tests.support.bridge_harness import P
from tests.support.virtual_link import LOSSY_LAGGY as LOSSY
from tests.support.virtual_link import VirtualLink, fly_virtual, make_loop

STEP_END = np.array([1.0, 0.0, 1.0])
MAV_CMD_DO_SET_MODE = 176


def end_position(flight) -> np.ndarray:
    return flight.link.samples[-1].x[[X, Y, Z]]


def cut_after_offboard(seconds_in_offboard: float, cut_s: float):
    """A monitor that cuts the link once, ``seconds_in_offboard`` after OFFBOARD began."""
    state: dict[str, float] = {}

    def monitor(link: VirtualLink) -> None:
        s = link.samples[-1]
        if s.mode is Mode.OFFBOARD and "offboard" not in state:
            state["offboard"] = s.t_s
        if "offboard" in state and "cut" not in state and s.t_s - state["offboard"] >= seconds_in_offboard:
            state["cut"] = s.t_s
            link.cut(cut_s)
        if "cut" in state and s.failsafe and "failsafe" not in state:
            state["failsafe"] = s.t_s

    return monitor, state


def test_clean_link_flies_the_hover_mission_within_bounds():
    f = fly_virtual(hover_reference(duration_s=5.0), 5.0)
    assert f.summary["exit_reason"] == "completed", f.summary["message"]
    assert np.linalg.norm(end_position(f) - np.array([0.0, 0.0, 1.0])) < 0.05
    assert f.summary["hover_steps"] <= 5 and f.link.counts["lost"] == 0


def test_clean_link_flies_the_step_mission_within_bounds():
    f = fly_virtual(step_reference(duration_s=5.0), 5.0)
    assert f.summary["exit_reason"] == "completed", f.summary["message"]
    assert np.linalg.norm(end_position(f) - STEP_END) < 0.1
    assert f.summary["hover_steps"] <= 5 and f.link.counts["lost"] == 0


@pytest.mark.sitl
def test_lossy_laggy_link_still_flies_the_step_mission_within_bounds():
    f = fly_virtual(step_reference(duration_s=5.0), 5.0, LOSSY)
    assert f.summary["exit_reason"] == "completed", f.summary["message"]
    assert f.link.counts["lost"] > 50
    assert np.linalg.norm(end_position(f) - STEP_END) < 0.2
    assert f.summary["hover_steps"] <= 10


_FLYING: dict[str, Nmpc] = {}


def flying_nmpc() -> Nmpc:
    """The NMPC as ``fly`` builds it by default, with rti-c's QP form interpreted (rti-dense:
    the same numbers, no compiler needed)."""
    if "nmpc" not in _FLYING:
        _FLYING["nmpc"] = Nmpc(NmpcConfig(backend="rti-dense", max_tilt_rad=FLY_MAX_TILT_RAD,
                                          lambda_du=FLY_SLEW_WEIGHT), P)
    return _FLYING["nmpc"]


@pytest.mark.sitl
@pytest.mark.parametrize("seed", [3, 5])
def test_lossy_laggy_link_with_flying_defaults_keeps_the_tilt_near_its_limit(seed):
    nmpc = flying_nmpc()
    nmpc.reset()
    f = fly_virtual(step_reference(duration_s=5.0), 5.0, LOSSY, seed=seed, controller=nmpc)
    assert f.summary["exit_reason"] == "completed", f.summary["message"]
    assert f.link.counts["lost"] > 50
    assert np.linalg.norm(end_position(f) - STEP_END) < 0.1
    tilt = max(float(np.max(np.abs(smp.x[[PHI, THETA]]))) for smp in f.link.samples)
    assert tilt < FLY_MAX_TILT_RAD + 0.3  # measured 0.60-0.67; 1.0-6.7 with the paper's λ_Δu
    assert f.summary["fallbacks"] <= 2 and f.summary["hover_steps"] <= 5


def test_a_cut_triggers_the_failsafe_and_only_a_new_handshake_retakes_control():
    monitor, state = cut_after_offboard(4.0, 2.0)
    f = fly_virtual(hover_reference(duration_s=10.0), 10.0, monitor=monitor)
    link, vehicle = f.link, f.link.vehicle
    # The controller heard nothing for its telemetry timeout: it stopped commanding.
    assert f.summary["exit_reason"] == "link_lost", f.summary["message"]
    assert "cut" in state and "failsafe" in state
    assert 0.85 <= state["failsafe"] - state["cut"] <= 1.15  # offboard_timeout_s after the last setpoint
    held = f.samples_between(state["failsafe"], state["cut"] + 2.0)
    assert {s.mode for s in held} <= {Mode.HOLD, Mode.LAND}
    z_hold = [s.x[Z] for s in held if s.mode is Mode.HOLD]
    assert z_hold and z_hold[0] > 0.5 and max(abs(z - z_hold[0]) for z in z_hold) < 0.1  # holds
    # The link is back; nothing changes until someone does the handshake.
    link.cut_until_s = -np.inf
    t_back = link.t_s
    for _ in range(100):
        link.recv(0.01)
    assert vehicle.mode is not Mode.OFFBOARD
    # A new controller run: stream, DO_SET_MODE OFFBOARD acknowledged, then control.
    loop, _ = make_loop(link, hover_reference(duration_s=3.0), 3.0)
    summary = loop.run()
    assert summary["exit_reason"] == "completed", summary["message"]
    back = [s for s in link.samples if s.t_s > t_back and s.mode is Mode.OFFBOARD]
    asked = [t for t, m in link.received_by_vehicle
             if t > t_back and m.name == "COMMAND_LONG" and m.msg.command == MAV_CMD_DO_SET_MODE
             and int(m.msg.param2) == 6]
    assert back and asked and asked[0] <= back[0].t_s


def test_a_controller_that_rides_out_the_cut_does_not_retake_control_by_itself():
    monitor, state = cut_after_offboard(4.0, 2.0)
    f = fly_virtual(hover_reference(duration_s=10.0), 10.0, monitor=monitor, telemetry_timeout_s=5.0)
    # It sees the vehicle out of OFFBOARD when the link returns, or (since the bridge's safety
    # window) hands back on its own stale estimate during the cut: either way it stops.
    assert f.summary["exit_reason"] in ("left_offboard", "estimator_unhealthy"), f.summary["message"]
    assert "failsafe" in state
    after = f.samples_between(state["failsafe"])
    assert Mode.OFFBOARD not in {s.mode for s in after}
    set_modes = [m for t, m in f.link.received_by_vehicle
                 if t > state["cut"] and m.name == "COMMAND_LONG" and m.msg.command == MAV_CMD_DO_SET_MODE
                 and int(m.msg.param2) == 6]
    assert set_modes == []  # no OFFBOARD request after the cut


@pytest.mark.sitl
def test_over_real_udp_a_lossy_link_then_a_cut_ends_in_the_failsafe_without_a_retake():
    from tests.support.udp_flight import fly_over_proxy

    state: dict[str, float] = {}

    def on_sample(s, proxy, events) -> None:
        if s.mode is Mode.OFFBOARD and s.armed and "offboard" not in state:
            state["offboard"] = s.t_s
        if "offboard" in state and "cut" not in state and s.t_s - state["offboard"] >= 3.0:
            state["cut"] = s.t_s
            proxy.cut(2.0)
        if "cut" in state and s.failsafe and "failsafe" not in state:
            state["failsafe"] = s.t_s

    f = fly_over_proxy(LOSSY, 12.0, trajectory="hover", on_sample=on_sample)
    s = f.summary
    # Silence: the link timeout, or the bridge's stale-estimate hand-back, whichever comes first.
    assert s["exit_reason"] in ("link_lost", "estimator_unhealthy"), (s.get("message"), s.get("stderr"))
    assert s["returncode"] == 1
    up = f.proxy_stats["up"]
    assert up["received"] > 300 and 0.02 < up["lost"] / up["received"] < 0.09
    assert up["cut"] > 20 and f.proxy_stats["down"]["cut"] > 5
    assert "cut" in state and "failsafe" in state
    assert 0.8 <= state["failsafe"] - state["cut"] <= 1.4  # 1 s after the last setpoint (+ load)
    assert Mode.OFFBOARD not in {x.mode for x in f.samples if x.t_s >= state["failsafe"]}
    assert not any(x.failsafe for x in f.samples if x.t_s < state["cut"])  # loss alone: no failsafe
