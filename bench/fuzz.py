"""Fuzz both MAVLink endpoints over real loopback UDP with ≥ 100 000 hostile datagrams each.

1. **stub**: ``python -m sitl_stub`` (real time) hovering in OFFBOARD on a genuine 50 Hz setpoint
   stream from this script, while hostile datagrams (``sitl_stub.hostile``, role vehicle) are
   sent to its port from another socket. Checked at the end: still OFFBOARD and armed, altitude
   held, no hostile setpoint or command accepted (from the stub's own counters).
2. **controller**: ``python -m nmpc_offboard fly --arm`` flying a hover mission against a stub
   process through :class:`sitl_stub.linkproxy.LinkProxy`; hostile datagrams (role controller,
   partly impersonating the vehicle's system id, stamped with the vehicle's clock as seen on the
   link) are injected into the proxy, so they reach the controller from the vehicle's address.
   Checked: the run completes, every setpoint it sent was finite (the stub rejected none), the
   codec counters.

Usage: ``python bench/fuzz.py [--count N] [--rate HZ] [--only stub|controller]
[--without-time-forwards]``; ``--only virtual`` runs the controller's receive path on the
virtual clock of ``tests/support/virtual_link.py`` instead (load-independent). Prints one JSON object
per endpoint and a summary line each.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from nmpc_offboard.mavlink.codec import MavlinkCodec  # noqa: E402
from nmpc_offboard.mavlink.dialect import mavlink2  # noqa: E402
from nmpc_offboard.mavlink.modes import PX4_MAIN_OFFBOARD, px4_custom_mode  # noqa: E402
from nmpc_offboard.mavlink.setpoints import RatesThrust, SetpointScales  # noqa: E402
from nmpc_offboard.mavlink.transport import UdpLink  # noqa: E402
from nmpc_offboard.params import VehicleParams  # noqa: E402
from sitl_stub.hostile import KINDS_CONTROLLER, HostileTraffic  # noqa: E402
from sitl_stub.link_faults import UP, LinkFaults  # noqa: E402
from sitl_stub.linkproxy import LinkProxy  # noqa: E402
from tests.support.processes import child_env, children_cpu_s, end_process  # noqa: E402

P = VehicleParams()
SCALES = SetpointScales.from_params(P)
PERIOD_S = 0.02


def stub_stats(stderr: str) -> dict:
    m = re.search(r"(\{.*\})\s*$", stderr.strip())
    return json.loads(m.group(1)) if m else {"stderr": stderr[-300:]}


class Gcs:
    """The genuine ground station: telemetry in, rates setpoints out (altitude loop)."""

    def __init__(self, link: UdpLink):
        self.link = link
        self.codec = MavlinkCodec(255, 190)
        self.latest: dict[str, object] = {}

    def pump(self, timeout_s: float = 0.0) -> None:
        data = self.link.recv(timeout_s)
        while data is not None:
            for m in self.codec.decode(data):
                self.latest[m.name] = m.msg
            data = self.link.recv(0.0)

    def setpoint(self, z_target_m: float) -> None:
        lp = self.latest.get("LOCAL_POSITION_NED")
        z, vz = (0.0, 0.0) if lp is None else (-lp.z, -lp.vz)
        thrust = P.hover_thrust_n * (1.0 + 0.6 * (z_target_m - z) - 0.6 * vz)
        self.send(_rates(thrust))

    def send(self, msg: object) -> None:
        self.link.send(self.codec.encode(msg))

    def command(self, command: int, *params: float) -> None:
        self.send(self.codec.command_long(1, 1, command, params))


def _rates(thrust_n: float) -> object:
    import numpy as np

    from nmpc_offboard.mavlink.setpoints import rates_setpoint_msg

    return rates_setpoint_msg(RatesThrust(np.zeros(3), thrust_n), SCALES)


def paced(items: list, rate_hz: float, tick: callable) -> float:  # type: ignore[valid-type]
    """Call ``tick(batch)`` every PERIOD_S with the next ``rate_hz × PERIOD_S`` items."""
    per_tick = max(1, round(rate_hz * PERIOD_S))
    t0 = time.monotonic()
    for k, i in enumerate(range(0, len(items), per_tick)):
        tick(items[i:i + per_tick])
        sleep = t0 + (k + 1) * PERIOD_S - time.monotonic()
        if sleep > 0:
            time.sleep(sleep)
    return time.monotonic() - t0


def fuzz_stub(count: int, rate_hz: float, seed: int) -> dict:
    t_gen = time.monotonic()
    hostile = [h.data for h in HostileTraffic(seed, "vehicle").take(count)]
    gen_s = time.monotonic() - t_gen
    with UdpLink.listen(("127.0.0.1", 0)) as link:
        port = link.local_address[1]
        proc = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--udp", f"127.0.0.1:{port}"],
                                cwd=ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            gcs = Gcs(link)
            deadline = time.monotonic() + 30
            while "HEARTBEAT" not in gcs.latest and time.monotonic() < deadline:
                gcs.pump(0.1)
            gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            for k in range(round(3.0 / PERIOD_S)):  # stream, OFFBOARD, climb to 2 m
                gcs.pump(0.0)
                gcs.setpoint(2.0 if k > 10 else 0.0)
                if k == 10:
                    gcs.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD, 0)
                time.sleep(PERIOD_S)
            attacker = UdpLink.connect(link.peer)  # type: ignore[arg-type]
            heights: list[float] = []
            stamps: set[int] = set()  # telemetry kept coming (not one stale sample)

            def tick(batch: list[bytes]) -> None:
                gcs.pump(0.0)
                gcs.setpoint(2.0)
                for data in batch:
                    attacker.send(data)
                lp = gcs.latest.get("LOCAL_POSITION_NED")
                if lp is not None:
                    heights.append(-lp.z)
                    stamps.add(int(lp.time_boot_ms))

            fuzz_s = paced(hostile, rate_hz, tick)
            for _ in range(25):
                gcs.pump(0.0)
                gcs.setpoint(2.0)
                time.sleep(PERIOD_S)
            hb = gcs.latest["HEARTBEAT"]
            attacker.close()
        finally:
            _, err = end_process(proc)
    stats = stub_stats(err)
    tail = heights[len(heights) // 10:]
    return {"endpoint": "stub", "datagrams": count, "generate_s": round(gen_s, 1),
            "fuzz_s": round(fuzz_s, 1), "rate_hz": round(count / fuzz_s),
            "offboard_at_end": int(hb.custom_mode) == px4_custom_mode(PX4_MAIN_OFFBOARD),  # type: ignore[attr-defined]
            "armed_at_end": bool(hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED),  # type: ignore[attr-defined]
            "altitude_error_max_m": round(max(abs(h - 2.0) for h in tail), 3) if tail else None,
            "position_samples_seen": len(stamps),
            "stub_returncode": proc.returncode, "stub_stats": stats}


class VehicleClock:
    """The vehicle's clock as seen in its SYSTEM_TIME frames on the link (so that impersonated
    frames carry believable timestamps; the time_* kinds do the jumping)."""

    def __init__(self) -> None:
        self.codec = MavlinkCodec(0, 0)
        self.seen: tuple[float, int] | None = None

    def tap(self, direction: int, data: bytes) -> None:
        if direction == UP and len(data) < 40:  # SYSTEM_TIME is a short frame; skip the rest
            for m in self.codec.decode(data):
                if m.name == "SYSTEM_TIME":
                    self.seen = (time.monotonic(), int(m.msg.time_boot_ms))

    def now_ms(self) -> int:
        if self.seen is None:
            return 0
        t, ms = self.seen
        return ms + int((time.monotonic() - t) * 1000)


def failsafe_notes(log_dir: Path) -> list[str]:
    """The stub's STATUSTEXTs (mode changes, failsafe) from its log, with vehicle times."""
    from flight_logs.reader import open_log

    notes = []
    for f in sorted(log_dir.glob("*.mcap")):
        with open_log(f) as log:
            t0 = log.start_ns
            for m in log.messages("/mavlink/tx/STATUSTEXT"):
                notes.append(f"{(m.log_time_ns - t0) / 1e9:.2f}s {m.payload.get('text')}")
    return notes


class Starver:
    """Emulates a loaded machine for one process, reproducibly: SIGSTOP it for a random time
    (exponential, mean ``mean_s``, at most ``max_s``) after every random run of 50–250 ms."""

    def __init__(self, pid: int, mean_s: float, max_s: float, seed: int):
        import threading

        import numpy as np

        self.pid, self.mean_s, self.max_s = pid, mean_s, max_s
        self.rng = np.random.default_rng(seed)
        self.stalls: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Starver:
        if self.mean_s > 0:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def _run(self) -> None:
        while not self._stop.wait(float(self.rng.uniform(0.05, 0.25))):
            stall = min(float(self.rng.exponential(self.mean_s)), self.max_s)
            try:
                os.kill(self.pid, signal.SIGSTOP)
                time.sleep(stall)
            except OSError:
                return
            finally:
                with contextlib.suppress(OSError):
                    os.kill(self.pid, signal.SIGCONT)
            self.stalls.append(stall)

    def stats(self) -> dict:
        s = self.stalls
        return {"stalls": len(s), "stalled_s": round(sum(s), 1),
                "max_stall_ms": round(max(s) * 1e3) if s else 0}


def udp_drops(port: int) -> int | None:
    """The kernel's count of datagrams dropped at the socket bound to 127.0.0.1:``port`` (its
    receive buffer was full), from /proc/net/udp; None if there is no such socket."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        fields = line.split()
        if len(fields) >= 13 and fields[1] == f"0100007F:{port:04X}":
            return int(fields[12])
    return None


def fuzz_controller(count: int, rate_hz: float, seed: int, with_time_forwards: bool,
                    stall_mean_s: float = 0.0, stall_max_s: float = 0.6) -> dict:
    kinds = KINDS_CONTROLLER if with_time_forwards else tuple(k for k in KINDS_CONTROLLER
                                                             if k != "time_forwards")
    ctrl_port = UdpLink.listen(("127.0.0.1", 0))
    port = ctrl_port.local_address[1]
    ctrl_port.close()
    duration_s = count / rate_hz + 8.0
    clock = VehicleClock()
    with LinkProxy(("127.0.0.1", port), faults=LinkFaults(), tap=clock.tap) as proxy:
        host, pport = proxy.listen_address
        stub_log = Path(tempfile.mkdtemp(prefix="fuzz-stub-"))
        stub = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--udp", f"{host}:{pport}",
                                 "--log", str(stub_log)],
                                cwd=ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        cpu0 = children_cpu_s()  # nothing is reaped before the controller
        ctrl = subprocess.Popen([sys.executable, "-m", "nmpc_offboard", "fly", "--udp", f"127.0.0.1:{port}",
                                 "--arm", "--trajectory", "hover", "--duration", repr(duration_s),
                                 "--target-system", "1", "--json", "--quiet"],
                                cwd=ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            gen = HostileTraffic(seed, "controller", kinds=kinds, clock_ms=clock.now_ms)
            deadline = time.monotonic() + 40
            while proxy.stats()["down"]["received"] < 20 and time.monotonic() < deadline:
                time.sleep(0.2)  # the controller is streaming: the handshake is under way
            time.sleep(3.0)
            t0 = time.monotonic()
            sent = 0
            per_tick = max(1, round(rate_hz * PERIOD_S))
            drops = 0
            with Starver(ctrl.pid, stall_mean_s, stall_max_s, seed) as starver:
                while sent < count and ctrl.poll() is None:
                    for h in gen.take(min(per_tick, count - sent)):
                        proxy.inject(UP, h.data)
                    sent += per_tick
                    if sent % (50 * per_tick) == 0:  # every second: the controller socket's drops
                        drops = max(drops, udp_drops(port) or 0)
                    time.sleep(max(0.0, t0 + (sent / per_tick) * PERIOD_S - time.monotonic()))
            drops = max(drops, udp_drops(port) or 0)
            fuzz_s = time.monotonic() - t0
            out, err = ctrl.communicate(timeout=duration_s + 60)
            ctrl_cpu_s = children_cpu_s() - cpu0  # the controller is the first child reaped
        finally:
            if ctrl.poll() is None:
                ctrl.kill()
                ctrl.communicate()
            _, stub_err = end_process(stub)
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    summary = json.loads(lines[-1]) if lines else {"stderr": err[-500:]}
    keep = ("exit_reason", "message", "steps", "hover_steps", "overruns", "skipped_ticks", "fallbacks",
            "frames_rx", "frames_tx", "ignored_messages", "estimator_alarms", "codec")
    return {"endpoint": "controller", "datagrams": min(sent, count), "kinds": list(kinds),
            "fuzz_s": round(fuzz_s, 1), "rate_hz": round(min(sent, count) / max(fuzz_s, 1e-9)),
            "controller_returncode": ctrl.returncode, "starved": starver.stats(),
            "controller_cpu_s": round(ctrl_cpu_s, 1), "controller_socket_drops": drops,
            "load_average": [round(x, 1) for x in os.getloadavg()],
            "controller": {k: summary.get(k) for k in keep},
            "stub_stats": stub_stats(stub_err), "stub_notes": failsafe_notes(stub_log),
            "proxy": proxy.stats()}


def fuzz_controller_virtual(count: int, rate_hz: float, seed: int) -> dict:
    """The controller's receive path on the virtual clock (``tests/support/virtual_link.py``): the real
    loop, codec, EKF and NMPC against the stub's free-running vehicle, every hostile kind at
    ``rate_hz`` of vehicle time, impersonated frames stamped with the exact vehicle clock. No
    dependence on the machine's load; the wall time of every receive and tick is measured."""
    from flight_logs.recorder import NullRecorder
    from nmpc_offboard.model import X, Y, Z
    from nmpc_offboard.offboard.loop import OffboardLoop
    from nmpc_offboard.reference import hover_reference
    from tests.support.virtual_link import fly_virtual

    per_sample = max(1, round(rate_hz * 0.02))  # the monitor runs every 20 ms of vehicle time
    duration_s = count / rate_hz + 4.0
    state = {"sent": 0, "gen": None, "max_rx_s": 0.0, "max_tick_s": 0.0}

    def monitor(link) -> None:
        if state["gen"] is None:
            state["gen"] = HostileTraffic(seed, "controller", clock_ms=lambda: int(link.t_s * 1000))
        if link.t_s > 2.0 and state["sent"] < count:
            n = min(per_sample, count - state["sent"])
            link._push(UP, [h.data for h in state["gen"].take(n)])
            state["sent"] += n

    def timed(name: str, fn):
        def wrapper(self, *a):
            t = time.perf_counter()
            out = fn(self, *a)
            state[name] = max(state[name], time.perf_counter() - t)
            return out
        return wrapper

    OffboardLoop.receive = timed("max_rx_s", OffboardLoop.receive)  # type: ignore[method-assign]
    OffboardLoop.tick = timed("max_tick_s", OffboardLoop.tick)  # type: ignore[method-assign]
    t0 = time.monotonic()
    f = fly_virtual(hover_reference(duration_s=duration_s), duration_s, monitor=monitor, seed=seed,
                    recorder=NullRecorder())
    wall_s = time.monotonic() - t0
    s = f.summary
    x = f.link.samples[-1].x
    return {"endpoint": "controller (virtual clock)", "datagrams": state["sent"], "fuzz_s": round(wall_s, 1),
            "rate_hz": round(state["sent"] / wall_s), "vehicle_time_s": round(f.link.t_s, 1),
            "exit_reason": s["exit_reason"], "steps": s["steps"], "hover_steps": s["hover_steps"],
            "end_position_m": [round(float(x[i]), 3) for i in (X, Y, Z)],
            "ignored_messages": f.loop.record.ignored_messages,
            "estimator_rejected": f.loop.estimator.counters.get("rejected"),
            "codec": f.loop.wire.codec.stats.as_dict(),
            "vehicle_setpoints_rejected": f.link.vehicle.stats()["setpoints_rejected"],
            "max_receive_ms": round(state["max_rx_s"] * 1e3, 1),
            "max_tick_ms": round(state["max_tick_s"] * 1e3, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=100_000)
    p.add_argument("--rate", type=float, default=2000.0, help="hostile datagrams per second")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", choices=("stub", "controller", "virtual"), default=None,
                   help="one run; 'virtual': the controller's receive path on the virtual clock")
    p.add_argument("--without-time-forwards", action="store_true",
                   help="leave far-future timestamps out of the controller run")
    p.add_argument("--stall-ms", type=float, default=0.0,
                   help="emulate a loaded machine: SIGSTOP the controller for random stalls of this "
                   "mean (exponential, at most --stall-max-ms) every 50-250 ms")
    p.add_argument("--stall-max-ms", type=float, default=600.0)
    args = p.parse_args(argv)
    results = []
    if args.only in (None, "stub"):
        r = fuzz_stub(args.count, args.rate, args.seed)
        print(json.dumps(r), flush=True)
        results.append(r)
    if args.only in (None, "controller"):
        r = fuzz_controller(args.count, args.rate, args.seed + 1, not args.without_time_forwards,
                            args.stall_ms / 1e3, args.stall_max_ms / 1e3)
        print(json.dumps(r), flush=True)
        results.append(r)
    if args.only == "virtual":
        r = fuzz_controller_virtual(args.count, args.rate, args.seed + 2)
        print(json.dumps(r), flush=True)
        results.append(r)
    for r in results:
        print(f"{r['endpoint']}: {r['datagrams']} hostile datagrams in {r['fuzz_s']} s "
              f"({r['rate_hz']}/s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
