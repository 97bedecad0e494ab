"""The EKF's process model per inner loop, replayed offline on a recorded flight in the rates mode.

Run from the repository root: ``python bench/inner_loop_replay.py LOG.mcap [--inner-loop M ...]
[--tau S ...] [--angular-noise VAR ...]``. For each combination it feeds the controller log's
telemetry (``/mavlink/rx``) and commands (``/mavlink/tx`` SET_ATTITUDE_TARGET; for the
``rotors`` model the planned rotor speeds of ``/nmpc/prediction``) through the telemetry bridge
and the EKF as ``fly`` builds them, in the log's order, and prints the innovation-gate rejections
per kind, the recoveries, and the prediction error of the attitude against the telemetry: one
telemetry period ahead (each ATTITUDE_QUATERNION against the filter's prediction to its time, just
before it is fused) and one control period ahead (from each command to the attitude sample
nearest one period later). Only the airborne part counts (armed, 0.2 m above the disarmed height);
the rejections are also counted from ``SETTLED_S`` after arming on ("late_*": the take-off,
where the vehicle sits on the ground whatever it is commanded, left out).

The filter's figures mix the model with the filter's history (one divergence spoils the seconds
after it), so the model is also judged alone ("open loop"): from each attitude sample (its
angles and rates, with the latest position and velocity), the process model alone predicts the
next sample and the one a control period later, through the same input history and RK4 steps.
"""

from __future__ import annotations

import argparse
import bisect
import itertools
import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from nmpc_offboard.cli.assembly import INNER_LOOP_OF_OUTPUT
from nmpc_offboard.control.output import OutputMode, VehicleCommand, hover_command
from nmpc_offboard.estimation.config import EstimatorConfig
from nmpc_offboard.estimation.ekf import Estimator
from nmpc_offboard.estimation.kalman import ModelEkf
from nmpc_offboard.estimation.process import InputHistory, ProcessNoise, process_model, propagate
from nmpc_offboard.frames import attitude_from_ned, body_rates_from_euler_rates, ned_to_enu
from nmpc_offboard.mavlink.setpoints import SetpointScales, rates_from_wire
from nmpc_offboard.model import (
    DPHI,
    DPSI,
    DTHETA,
    DX,
    DY,
    DZ,
    NX,
    PHI,
    PSI,
    THETA,
    X,
    Y,
    Z,
    hover_virtual_input,
    virtual_inputs,
)
from nmpc_offboard.offboard.telemetry import EkfEstimator, rate_loop_input
from nmpc_offboard.params import params_from_mapping
from nmpc_offboard.replay.source import load_recorded_run

AIRBORNE_M = 0.2
SETTLED_S = 4.0
FLY_ACCEL_VAR = 100.0  # fly's EKF_ACCEL_VAR_M2_S4


def decode(frames: list[Any]) -> list[tuple[int, str, Any]]:
    """(log time ns, direction, message) in the loop's order."""
    out = []
    for f in frames:
        mav = mavlink2.MAVLink(None)
        mav.robust_parsing = True
        for msg in mav.parse_buffer(f.data) or []:
            out.append((f.log_time_ns, f.direction, msg))
    return out


def planned_omegas(path: str) -> list[tuple[int, np.ndarray]]:
    """(log time ns, the applied row of the plan) of every controller step."""
    from flight_logs.reader import open_log

    with open_log(path) as log:
        return [(t, np.asarray(p["omega_rad_s"][0], dtype=float))
                for t, p in log.payloads("/nmpc/prediction") if p.get("omega_rad_s")]


def replay(run: Any, msgs: list[tuple[int, str, Any]], plans: list[tuple[int, np.ndarray]],
           params: Any, inner_loop: str, tau_s: float, angular_var: float, period_s: float
           ) -> dict[str, float]:
    config = EstimatorConfig(angular_accel_var_rad2_s4=angular_var, linear_accel_var_m2_s4=FLY_ACCEL_VAR,
                             inner_loop=inner_loop, rate_time_constant_s=tau_s)
    ekf = Estimator(params, config)
    bridge = EkfEstimator(ekf, params)
    scales = SetpointScales.from_params(params)
    armed, landed, ground_z, armed_at = False, True, None, math.inf
    plan_k, last_sp = 0, None
    err1: list[np.ndarray] = []
    pending: list[tuple[float, np.ndarray]] = []  # control-period-ahead predictions (t, state)
    attitude_log: list[tuple[float, np.ndarray, bool]] = []
    gated_airborne = {"attitude": 0, "position": 0, "velocity": 0, "late_attitude": 0, "late_position": 0}
    inputs: list[tuple[float, np.ndarray]] = [(-math.inf, hover_virtual_input(params))]  # the model's
    samples: list[tuple[float, np.ndarray, bool]] = []  # (t, measured state, airborne)
    position = None
    for log_ns, direction, msg in msgs:
        kind = msg.get_type()
        if direction == "tx":
            if kind != "SET_ATTITUDE_TARGET":
                continue
            key = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate, msg.thrust)
            if key == last_sp:
                continue  # the stream's repetition of the same setpoint
            last_sp = key
            t_s = msg.time_boot_ms * 1e-3
            sp = rates_from_wire((msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust,
                                 scales)
            while plan_k + 1 < len(plans) and plans[plan_k + 1][0] <= log_ns:
                plan_k += 1
            omega = plans[plan_k][1] if plans and abs(plans[plan_k][0] - log_ns) < 5e6 else None
            if omega is None:
                omega = hover_command(OutputMode.RATES, params).omega_rad_s
            command = VehicleCommand(OutputMode.RATES, omega, virtual_inputs(omega, params),
                                     sp.body_rates_flu_rad_s)
            command = VehicleCommand(OutputMode.RATES, omega,
                                     np.array([sp.thrust_n, *command.u_tilde[1:]]), sp.body_rates_flu_rad_s)
            airborne = ekf.initialised and ground_z is not None and ekf.state[Z] > ground_z + 0.05
            on_ground = not armed or (landed and not airborne)
            substitute = on_ground and command.thrust_n < params.hover_thrust_n
            bridge.set_ground_contact(substitute)
            applied = hover_command(OutputMode.RATES, params) if substitute else command
            bridge.set_input(t_s, applied)
            inputs.append((t_s, virtual_inputs(applied.omega_rad_s, params) if inner_loop == "rotors"
                           else rate_loop_input(applied)))
            if ekf.initialised and _airborne(ekf, armed, ground_z):
                pending.append((t_s + period_s, ekf.predict_to(t_s + period_s).state))
            continue
        if kind == "HEARTBEAT" and msg.type == mavlink2.MAV_TYPE_QUADROTOR:
            armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            if armed and armed_at == math.inf and ekf.time_s is not None:
                armed_at = ekf.time_s
        elif kind == "EXTENDED_SYS_STATE":
            landed = msg.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
        if kind == "ATTITUDE_QUATERNION" and ekf.initialised:
            t_s = msg.time_boot_ms * 1e-3
            q = (msg.q1, msg.q2, msg.q3, msg.q4)
            rates_frd = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            angles, euler_rates = attitude_from_ned(q, rates_frd, float(ekf.state[PSI]))
            air = _airborne(ekf, armed, ground_z)
            if ekf.time_s is not None and t_s > ekf.time_s:
                x = ekf.predict_to(t_s).state
                if air:
                    err1.append(_attitude_error(x, angles, euler_rates))
            attitude_log.append((t_s, np.array([*angles, *euler_rates]), air))
            if position is not None:
                x = np.zeros(NX)
                x[[PHI, THETA, PSI]], x[[DPHI, DTHETA, DPSI]] = angles, euler_rates
                x[[X, Y, Z]], x[[DX, DY, DZ]] = position
                samples.append((t_s, x, air))
        if kind == "LOCAL_POSITION_NED":
            position = (ned_to_enu((msg.x, msg.y, msg.z)), ned_to_enu((msg.vx, msg.vy, msg.vz)))
        before = dict(ekf.counters)
        bridge.on_message(msg)
        if not armed and ekf.initialised:
            ground_z = float(ekf.state[Z])
        after = ekf.counters
        settled = ekf.time_s is not None and ekf.time_s > armed_at + SETTLED_S
        for k in list(gated_airborne):
            gate = f"{k.removeprefix('late_')}.innovation_gate"
            new = after[gate] - before[gate]
            if k.startswith("late_"):
                gated_airborne[k] += new if settled else 0
            elif _airborne(ekf, armed, ground_z):
                gated_airborne[k] += new
    c = ekf.counters
    err2 = _period_ahead_errors(pending, attitude_log)
    e1, e2 = np.array(err1), np.array(err2)
    o1, o2 = _open_loop_errors(samples, inputs, params, config, round(period_s / 0.02))
    return {
        "ol_angle_deg_1": _rms_deg(o1[:, :3]), "ol_rate_deg_s_1": _rms_deg(o1[:, 3:]),
        "ol_angle_deg_2": _rms_deg(o2[:, :3]), "ol_rate_deg_s_2": _rms_deg(o2[:, 3:]),
        "attitude_gated": c["attitude.innovation_gate"], "position_gated": c["position.innovation_gate"],
        "velocity_gated": c["velocity.innovation_gate"], "attitude_fused": c["attitude.fused"],
        "air_attitude_gated": gated_airborne["attitude"], "air_position_gated": gated_airborne["position"],
        "late_attitude_gated": gated_airborne["late_attitude"],
        "late_position_gated": gated_airborne["late_position"],
        "recoveries": c["recoveries"], "initialisations": c["initialisations"],
        "n1": len(e1), "angle_rmse_deg_1": _rms_deg(e1[:, :3]), "body_rate_rmse_deg_s_1": _rms_deg(e1[:, 3:]),
        "n2": len(e2), "angle_rmse_deg_2": _rms_deg(e2[:, :3]), "body_rate_rmse_deg_s_2": _rms_deg(e2[:, 3:]),
    }


def _open_loop_errors(samples: list[tuple[float, np.ndarray, bool]], inputs: list[tuple[float, np.ndarray]],
                      params: Any, config: EstimatorConfig, ahead: int) -> tuple[np.ndarray, np.ndarray]:
    """Attitude errors of the model alone, from each airborne sample to the next and to the one
    ``ahead`` samples later."""
    model = process_model(params, config.rk4_substeps, config.inner_loop, config.rate_time_constant_s)
    noise = ProcessNoise(1.0, 1.0)
    starts = [t for t, _ in inputs]
    out: tuple[list[np.ndarray], list[np.ndarray]] = ([], [])
    for k in range(len(samples) - ahead):
        t, x, air = samples[k]
        if not air:
            continue
        for j, n in enumerate((1, ahead)):
            t_to, x_to, _ = samples[k + n]
            ekf = ModelEkf(model.step)
            ekf.x, ekf.P = x.copy(), np.zeros((NX, NX))
            first = bisect.bisect_right(starts, t) - 1
            history = InputHistory(inputs[first][1])
            for t_from, u in inputs[first + 1:bisect.bisect_right(starts, t_to)]:
                history.set(u, t_from)
            propagate(ekf, history, noise, model.derivative, t, t_to, config.max_step_s)
            out[j].append(_attitude_error(ekf.x, x_to[[PHI, THETA, PSI]], x_to[[DPHI, DTHETA, DPSI]]))
    return np.array(out[0]), np.array(out[1])


def _airborne(ekf: Estimator, armed: bool, ground_z: float | None) -> bool:
    return bool(armed and ekf.initialised and ground_z is not None and ekf.state[Z] > ground_z + AIRBORNE_M)


def _attitude_error(x: np.ndarray, angles: np.ndarray, euler_rates: np.ndarray) -> np.ndarray:
    """Predicted − measured angles (rad, yaw modulo 2π) and body rates (rad/s)."""
    d = np.array([x[PHI], x[THETA], x[PSI]]) - angles
    d[2] = (d[2] + math.pi) % (2 * math.pi) - math.pi
    w_pred = body_rates_from_euler_rates(x[PHI], x[THETA], (x[DPHI], x[DTHETA], x[DPSI]))
    w_meas = body_rates_from_euler_rates(angles[0], angles[1], euler_rates)
    return np.concatenate([d, w_pred - w_meas])


def _period_ahead_errors(pending: list[tuple[float, np.ndarray]],
                         attitude_log: list[tuple[float, np.ndarray, bool]]) -> list[np.ndarray]:
    if not attitude_log:
        return []
    ts = np.array([a[0] for a in attitude_log])
    out = []
    for t, x in pending:
        k = int(np.argmin(np.abs(ts - t)))
        if abs(ts[k] - t) <= 0.011 and attitude_log[k][2]:
            v = attitude_log[k][1]
            out.append(_attitude_error(x, v[:3], v[3:]))
    return out


def _rms_deg(e: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(np.sum(e**2, axis=1))))) if len(e) else math.nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--inner-loop", nargs="+", default=["rotors", "rates", "hold"])
    ap.add_argument("--tau", nargs="+", type=float, default=[EstimatorConfig().rate_time_constant_s])
    ap.add_argument("--angular-noise", nargs="+", type=float, default=[0.5])
    args = ap.parse_args()
    run = load_recorded_run(args.log)
    params = params_from_mapping(run.params)
    period_s = 1.0 / float(run.config.get("rate") or 1.0 / float(run.config.get("ts", 0.1)))
    assert INNER_LOOP_OF_OUTPUT[run.config["output"]]  # a rates-mode log
    msgs = decode(list(run.frames))
    plans = planned_omegas(args.log)
    print(f"{args.log}: period {period_s * 1e3:.0f} ms, {len(plans)} steps")
    for loop, tau, var in itertools.product(args.inner_loop, args.tau, args.angular_noise):
        r = replay(run, msgs, plans, params, loop, tau, var, period_s)
        print(f"{loop:6s} tau={tau:.3f} var={var:g}: " + "  ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()))


if __name__ == "__main__":
    main()
