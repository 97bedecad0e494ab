"""What logging costs the control loop: enqueue time per message and wake-up jitter.

Run from the repository root: ``PYTHONPATH=. python bench/flight_log_cost.py [--seconds 3]``.
Part 1 times each recorder call (the writer thread running, chunks compressed and flushed
meanwhile). Part 2 runs a 100 Hz loop that logs one controller step (~10 messages) per tick and
compares its wake-up lateness with the same loop using a NullRecorder.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight_logs import FlightLogWriter, NullRecorder, topics


def _step(log, k: int, frame: bytes, decoded: dict, x: np.ndarray, path: np.ndarray) -> None:
    t_ns = k * 10_000_000
    log.write_mavlink("rx", frame, t_ns, decoded, "ATTITUDE")
    log.write_mavlink("tx", frame, t_ns, decoded, "ATTITUDE")
    log.write_json(topics.ESTIMATOR_STATE, {"x": x, "P_diag": x}, t_ns)
    log.write_json(topics.NMPC_REFERENCE, {"ref": path[:, :4]}, t_ns)
    log.write_json(topics.NMPC_PREDICTION, {"dt_s": 0.1, "x": np.tile(x, (11, 1))}, t_ns)
    log.write_json(topics.NMPC_SOLVER_STATS, {"status": "OK", "solve_ms": 0.6, "iterations": 1}, t_ns)
    log.write_pose(topics.ESTIMATOR_POSE, x[[8, 10, 6]], (1.0, 0.0, 0.0, 0.0), "world", t_ns)
    log.write_poses(topics.NMPC_PREDICTED_PATH, path[:, :3], (1.0, 0.0, 0.0, 0.0), "world", t_ns)


def per_call(out_dir: str, n: int) -> None:
    m = mavlink.MAVLink(None)
    att = mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    frame, decoded = att.pack(m), att.to_dict()
    # ODOMETRY as the stub sends it: unknown covariances are NaN by MAVLink's convention, so
    # every one of them goes through the NaN → null conversion.
    odo = mavlink.MAVLink_odometry_message(1, 1, 8, 1.0, 2.0, -3.0, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2,
                                           0.3, 0.01, 0.02, 0.03, [math.nan] * 21, [math.nan] * 21,
                                           0, 0, 100)
    odo_frame, odo_decoded = odo.pack(m), odo.to_dict()
    x = np.linspace(0.0, 1.0, 12)
    path = np.tile(np.linspace(0, 1, 4), (11, 1))
    calls = {
        "write_mavlink raw only": lambda log, k: log.write_mavlink("rx", frame, k),
        "write_mavlink raw+decoded": lambda log, k: log.write_mavlink("rx", frame, k, decoded, "ATTITUDE"),
        "write_mavlink ODOMETRY (NaN)": lambda log, k: log.write_mavlink("rx", odo_frame, k, odo_decoded,
                                                                       "ODOMETRY"),
        "write_json estimator state": lambda log, k: log.write_json(
            topics.ESTIMATOR_STATE, {"x": x, "P_diag": x}, k),
        "write_json prediction 11x12": lambda log, k: log.write_json(
            topics.NMPC_PREDICTION, {"dt_s": 0.1, "x": np.tile(x, (11, 1))}, k),
        "write_pose": lambda log, k: log.write_pose(
            topics.ESTIMATOR_POSE, (1, 2, 3), (1, 0, 0, 0), "world", k),
        "write_poses 11 poses": lambda log, k: log.write_poses(
            topics.NMPC_PREDICTED_PATH, path[:, :3], (1, 0, 0, 0), "world", k),
    }
    print(f"{'call':32s} {'mean µs':>8s} {'p50':>7s} {'p99':>7s} {'max':>8s}")
    with FlightLogWriter.create(out_dir, role="bench") as log:
        for name, call in calls.items():
            samples = np.empty(n)
            for k in range(n):
                t0 = time.perf_counter_ns()
                call(log, k)
                samples[k] = (time.perf_counter_ns() - t0) / 1e3
            print(f"{name:32s} {samples.mean():8.1f} {np.percentile(samples, 50):7.1f} "
                  f"{np.percentile(samples, 99):7.1f} {samples.max():8.0f}")
        stats = log.stats()
    print(f"writer stats: {stats}")


def jitter(out_dir: str, seconds: float) -> None:
    m = mavlink.MAVLink(None)
    att = mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    frame, decoded = att.pack(m), att.to_dict()
    x = np.linspace(0.0, 1.0, 12)
    path = np.tile(np.linspace(0, 1, 4), (11, 1))
    for name, make in (("NullRecorder", NullRecorder),
                       ("FlightLogWriter", lambda: FlightLogWriter.create(out_dir, role="bench"))):
        late_ms, step_us = [], []
        with make() as log:
            period_s = 0.01
            next_s = time.monotonic() + period_s
            for k in range(int(seconds / period_s)):
                time.sleep(max(0.0, next_s - time.monotonic()))
                late_ms.append((time.monotonic() - next_s) * 1e3)
                t0 = time.perf_counter_ns()
                _step(log, k, frame, decoded, x, path)
                step_us.append((time.perf_counter_ns() - t0) / 1e3)
                next_s += period_s
        late, step = np.array(late_ms), np.array(step_us)
        print(f"{name:16s} wake-up lateness p50 {np.percentile(late, 50):.2f} ms, p99 "
              f"{np.percentile(late, 99):.2f} ms, max {late.max():.2f} ms; logging one step: "
              f"mean {step.mean():.0f} µs, p99 {np.percentile(step, 99):.0f} µs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--seconds", type=float, default=3.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        per_call(tmp, args.calls)
        jitter(tmp, args.seconds)


if __name__ == "__main__":
    main()
