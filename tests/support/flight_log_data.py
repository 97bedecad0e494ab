"""Synthetic but realistic flight logs for the flight_logs tests: a short helix in lockstep,
written through the public recorder API with real MAVLink frames (pymavlink)."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight_logs import FlightLogWriter, topics

STEP_NS = 20_000_000  # 50 Hz
STEPS = 150  # 3 s
OMEGA_MAX_RAD_S = 400.0
HOVER_RAD_S = 225.7
Q_LEVEL = (1.0, 0.0, 0.0, 0.0)  # w, x, y, z


def mav(src_system: int, src_component: int) -> mavlink.MAVLink:
    m = mavlink.MAVLink(None)
    m.srcSystem, m.srcComponent = src_system, src_component
    return m


def helix_state(t_s: float) -> np.ndarray:
    """A state in order (5a) on a rising helix (x east, y north, z up)."""
    x = np.zeros(topics.STATE_SIZE)
    i = topics.STATE_INDEX
    x[i["x"]], x[i["y"]], x[i["z"]] = np.cos(t_s), np.sin(t_s), 0.5 * t_s
    x[i["dx"]], x[i["dy"]], x[i["dz"]] = -np.sin(t_s), np.cos(t_s), 0.5
    x[i["psi"]] = 0.3 * t_s
    return x


def write_flight(out_dir: Path, with_nan: bool = True) -> tuple[Path, Path, dict]:
    """A controller log and a stub log of the same flight; returns (controller, stub, sent)
    where ``sent`` lists what was written per topic (for round-trip checks)."""
    sent: dict[str, list] = {}
    vehicle, gcs = mav(1, 1), mav(255, 191)
    ctl = FlightLogWriter.create(out_dir, role="controller",
                                 metadata={"seed": 7, "omega_max_rad_s": OMEGA_MAX_RAD_S,
                                           "config": {"horizon": 10, "weights": [1.0, 2.0]}},
                                 attachments={"params.toml": b"mass_kg = 0.65\n"})
    stub = FlightLogWriter.create(out_dir, role="stub", metadata={"seed": 7})
    rng = np.random.default_rng(7)
    with ctl, stub:
        for k in range(STEPS):
            t_ns = k * STEP_NS
            t_s = t_ns / 1e9
            truth = helix_state(t_s)
            est = truth + rng.normal(0.0, 0.01, truth.shape)
            omega = HOVER_RAD_S + 5.0 * np.sin(t_s + np.arange(4))
            att = mavlink.MAVLink_attitude_message(int(t_s * 1e3), 0.0, 0.0, float(truth[4]), 0.0, 0.0, 0.0)
            frame = att.pack(vehicle)
            stub.write_mavlink("tx", frame, t_ns, att.to_dict(), "ATTITUDE")
            ctl.write_mavlink("rx", frame, t_ns, att.to_dict(), "ATTITUDE")
            sent.setdefault("rx_frames", []).append(frame)
            hil = mavlink.MAVLink_hil_actuator_controls_message(
                int(t_s * 1e6), [float(w / OMEGA_MAX_RAD_S) for w in omega] + [0.0] * 12, 0, 0)
            setpoint = hil.pack(gcs)
            ctl.write_mavlink("tx", setpoint, t_ns, hil.to_dict())
            stub.write_mavlink("rx", setpoint, t_ns, hil.to_dict(), "HIL_ACTUATOR_CONTROLS")
            sent.setdefault("tx_frames", []).append(setpoint)
            p_diag = np.full(12, 1e-3)
            if with_nan and k == 3:
                p_diag[0] = np.nan
            ctl.write_json(topics.ESTIMATOR_STATE, {"x": est, "P_diag": p_diag}, t_ns)
            ref = np.array([helix_state(t_s + 0.1 * j)[[8, 10, 6, 4]] for j in range(11)])
            ctl.write_json(topics.NMPC_REFERENCE, {"ref": ref}, t_ns)
            ctl.write_json(topics.NMPC_PREDICTION, {"dt_s": 0.1, "x": np.tile(est, (11, 1)),
                                                    "omega_rad_s": np.tile(omega, (10, 1))}, t_ns)
            ctl.write_json(topics.NMPC_SOLVER_STATS, {"status": "OK", "solve_ms": 0.5 + 0.1 * (k % 3),
                                                      "iterations": np.int64(1 + k % 2)}, t_ns)
            ctl.write_pose(topics.ESTIMATOR_POSE, est[[8, 10, 6]], Q_LEVEL, topics.FRAME_WORLD, t_ns)
            ctl.write_poses(topics.NMPC_PREDICTED_PATH, ref[:, :3], Q_LEVEL, topics.FRAME_WORLD, t_ns)
            stub.write_json(topics.SIM_GROUND_TRUTH,
                            {"x": truth, "omega_rad_s": omega, "mode": "OFFBOARD"}, t_ns)
            stub.write_pose(topics.SIM_POSE, truth[[8, 10, 6]], Q_LEVEL, topics.FRAME_WORLD, t_ns)
            if k % 50 == 0:
                ctl.write_log("info", f"step {k}", "nmpc", t_ns)
    return ctl.path, stub.path, sent
