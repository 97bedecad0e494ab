"""How fast the stub simulates: wall time per lockstep step and the real-time factor.

Run from the repository root: ``PYTHONPATH=. python bench/stub_speed.py [--steps N] [--log DIR]``.
It drives an in-process vehicle (no sockets) through arming, OFFBOARD and an altitude hold, in
rates mode (``--output rates``, the stub's rate loop runs every physics step) or rotor-speed mode
(``--output rotors``, the demo's: the physics runs in chunks, see ``sitl_stub.physics``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from flight_logs.recorder import NullRecorder
from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.setpoints import RatesThrust, RotorSpeeds, rates_setpoint_msg, rotors_setpoint_msg
from sitl_stub.config import StubConfig
from sitl_stub.recording import open_recorder
from sitl_stub.vehicle import Vehicle


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--period", type=float, default=0.1)
    ap.add_argument("--log", default=None)
    ap.add_argument("--output", choices=("rates", "rotors"), default="rates")
    args = ap.parse_args()
    rec = NullRecorder() if args.log is None else open_recorder(args.log, {"bench": "stub_speed"}, {})
    v = Vehicle(StubConfig(lockstep_period_s=args.period), recorder=rec)
    codec = MavlinkCodec(255, 190)
    v.start()
    v.receive(codec.encode(codec.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1])))
    params = v.config.physics.params
    hover = params.hover_thrust_n
    z = vz = 0.0
    t0, cpu0 = time.perf_counter(), time.process_time()
    for k in range(args.steps):
        thrust_n = hover * (1 + 0.6 * (1.0 - z) - 0.6 * vz)
        if args.output == "rates":
            msg = rates_setpoint_msg(RatesThrust(np.zeros(3), thrust_n), v.scales)
        else:
            omega = np.full(4, params.hover_omega_rad_s * np.sqrt(max(thrust_n, 0.0) / hover))
            msg = rotors_setpoint_msg(RotorSpeeds(omega), v.scales)
        for f in v.receive(codec.encode(msg)):
            for m in codec.decode(f):
                if m.name == "LOCAL_POSITION_NED":
                    z, vz = -m.msg.z, -m.msg.vz
        if k == 5:
            v.receive(codec.encode(codec.command_long(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, [1, 6, 0])))
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    rec.close()
    sim = args.steps * args.period
    print(f"{args.output}: {args.steps} lockstep steps of {args.period} s: {wall:.2f} s wall for "
          f"{sim:.1f} s sim "
          f"-> {1e3 * wall / args.steps:.2f} ms per step ({1e3 * cpu / args.steps:.2f} ms CPU), "
          f"{sim / wall:.1f}x real time; z = {z:.3f} m")


if __name__ == "__main__":
    main()
