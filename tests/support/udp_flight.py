"""A real-time flight over loopback UDP through the link proxy: the stub's vehicle and the proxy
in threads of this process, the controller (``python -m nmpc_offboard fly``) as a child.

Used by the link-fault tests (the bench scripts start their own processes). The vehicle runs in
this process so the ground truth, its mode and failsafe flag can be sampled directly.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nmpc_offboard.mavlink.transport import UdpLink
from sitl_stub.autopilot import Mode
from sitl_stub.clock import run_realtime
from sitl_stub.config import StubConfig
from sitl_stub.link_faults import LinkFaults
from sitl_stub.linkproxy import LinkProxy
from sitl_stub.vehicle import Vehicle
from tests.support.processes import REPO_ROOT, child_env, free_udp_port

SAMPLE_S = 0.02


@dataclass(frozen=True)
class Sample:
    host_s: float  # monotonic
    t_s: float  # vehicle time
    x: np.ndarray
    mode: Mode
    armed: bool
    failsafe: bool


@dataclass
class UdpFlight:
    summary: dict
    loop: Any  # None: the controller ran as a child process
    vehicle: Vehicle
    proxy_stats: dict
    samples: list[Sample] = field(default_factory=list)
    events: dict[str, float] = field(default_factory=dict)  # name → vehicle time

    def modes_after(self, t_s: float) -> set[Mode]:
        return {s.mode for s in self.samples if s.t_s >= t_s}


def fly_command(port: int, duration_s: float, trajectory: str = "step", link_timeout_s: float = 1.0,
                log_dir: str | None = None, extra: tuple[str, ...] = ()) -> list[str]:
    """``nmpc-offboard fly --arm`` in real time, listening on ``port``, JSON summary on stdout."""
    cmd = [sys.executable, "-m", "nmpc_offboard", "fly", "--udp", f"127.0.0.1:{port}", "--arm",
           "--trajectory", trajectory, "--duration", repr(duration_s), "--link-timeout",
           repr(link_timeout_s), "--target-system", "1", "--heartbeat-timeout", "30", "--json",
           "--quiet", *extra]
    if log_dir is not None:
        cmd += ["--log", str(log_dir)]
    return cmd


def fly_over_proxy(faults: LinkFaults, duration_s: float, trajectory: str = "step", seed: int = 0,
                   link_timeout_s: float = 1.0, stub_config: StubConfig | None = None,
                   log_dir: str | None = None, stub_recorder: Any = None,
                   on_sample: Callable[[Sample, LinkProxy, dict[str, float]], None] | None = None,
                   inject: Callable[[LinkProxy, Vehicle], None] | None = None,
                   extra: tuple[str, ...] = (), timeout_s: float | None = None) -> UdpFlight:
    """Fly ``trajectory`` for ``duration_s`` s through a proxy with ``faults``.

    The controller is a child process (``python -m nmpc_offboard fly``: its NMPC must not share
    a GIL with the vehicle's 500 Hz physics); the vehicle, the proxy and a monitor run here.
    ``on_sample(sample, proxy, events)`` runs every SAMPLE_S in the monitor thread (cut the link
    there, note events); ``inject(proxy, vehicle)`` runs in its own thread during the flight.
    """
    port = free_udp_port()
    proxy = LinkProxy(("127.0.0.1", port), faults=faults, seed=seed).start()
    vehicle = Vehicle(stub_config or StubConfig(seed=seed), recorder=stub_recorder,
                      log_clock_ns=time.time_ns)
    vlink = UdpLink.connect(proxy.listen_address)
    stop = threading.Event()
    samples: list[Sample] = []
    events: dict[str, float] = {}

    def monitor() -> None:
        while not stop.is_set():
            ap = vehicle.autopilot
            s = Sample(time.monotonic(), vehicle.t_s, vehicle.physics.x.copy(), ap.mode, ap.armed,
                       ap.failsafe)
            samples.append(s)
            if on_sample is not None:
                on_sample(s, proxy, events)
            stop.wait(SAMPLE_S)

    threads = [threading.Thread(target=run_realtime, args=(vehicle, vlink),
                                kwargs={"should_stop": stop.is_set}, daemon=True),
               threading.Thread(target=monitor, daemon=True)]
    if inject is not None:
        threads.append(threading.Thread(target=inject, args=(proxy, vehicle), daemon=True))
    proc = subprocess.Popen(fly_command(port, duration_s, trajectory, link_timeout_s, log_dir, extra),
                            cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    for t in threads:
        t.start()
    try:
        out, err = proc.communicate(timeout=timeout_s or duration_s + 60.0)
        time.sleep(0.3)  # let the vehicle react to the hand-back
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        stop.set()
        for t in threads:
            t.join(2.0)
        proxy.close()
        vlink.close()
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    summary = json.loads(lines[-1]) if lines else {"exit_reason": None, "message": err.strip()}
    summary["returncode"] = proc.returncode
    summary["stderr"] = err
    return UdpFlight(summary, None, vehicle, proxy.stats(), samples, events)
