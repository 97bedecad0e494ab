"""Lockstep over a lossy link: a lost setpoint or end of step is sent again, and the vehicle
answers a repeated setpoint with the same step (never a second one), so the flight completes
in exactly the mission's steps instead of stalling."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sitl_stub.link_faults import LinkFaults
from sitl_stub.linkproxy import LinkProxy
from tests.support.processes import REPO_ROOT, child_env, end_process, free_udp_port

pytestmark = pytest.mark.sitl

DURATION_S = 3.0
TIMEOUT_S = 60.0


def _last_json(text: str) -> dict:
    """The last JSON object of a process's output (the stub's stats line has a prefix)."""
    lines = [ln[ln.index("{"):] for ln in text.splitlines() if "{" in ln]
    assert lines, text[-800:]
    return json.loads(lines[-1])


def test_lockstep_flight_completes_through_a_lossy_link():
    ctl_port = free_udp_port()
    with LinkProxy(("127.0.0.1", ctl_port), faults=LinkFaults(loss=0.08), seed=3).start() as proxy:
        host, port = proxy.listen_address
        stub = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--udp", f"{host}:{port}",
                                 "--lockstep", "--seed", "0"], cwd=REPO_ROOT, env=child_env(),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ctl = subprocess.Popen([sys.executable, "-m", "nmpc_offboard", "fly", "--udp",
                                f"127.0.0.1:{ctl_port}", "--lockstep", "--arm", "--trajectory", "hover",
                                "--duration", repr(DURATION_S), "--target-system", "1", "--json",
                                "--quiet"], cwd=REPO_ROOT, env=child_env(),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            out, err = ctl.communicate(timeout=TIMEOUT_S)
        finally:
            end_process(ctl)
            stub.terminate()
            _, stub_err = stub.communicate(timeout=10)
            end_process(stub)
        lost = proxy.stats()
    summary = _last_json(out)
    stub_stats = _last_json(stub_err)
    assert summary["exit_reason"] == "completed", (summary.get("message"), err[-600:])
    assert lost["up"]["lost"] + lost["down"]["lost"] > 0  # the link did lose datagrams
    assert summary["setpoint_resends"] > 0 and stub_stats["lockstep_repeats"] > 0
    # every mission step flown once: the vehicle's clock moved one period per control step
    assert summary["steps"] == round(DURATION_S / 0.1)


def test_a_setpoint_stamped_with_the_last_steps_start_repeats_that_step():
    import numpy as np

    from nmpc_offboard.mavlink.codec import MavlinkCodec
    from nmpc_offboard.mavlink.setpoints import RotorSpeeds, rotors_setpoint_msg
    from sitl_stub.config import StubConfig
    from sitl_stub.vehicle import Vehicle

    sent: list[bytes] = []
    v = Vehicle(StubConfig(lockstep_period_s=0.1))
    v.on_datagram = sent.append
    codec = MavlinkCodec(255, 190)
    v.start()
    idle = RotorSpeeds(np.zeros(4))

    def setpoint(stamp_us: int) -> list[bytes]:
        sent.clear()
        return v.receive(codec.encode(rotors_setpoint_msg(idle, v.scales, time_usec=stamp_us)))

    setpoint(0)  # unstamped: always a step
    setpoint(0)
    assert v.t_us == 200_000
    step = setpoint(200_000)  # the step from t = 0.2 s
    step_datagrams = list(sent)
    assert v.t_us == 300_000
    again = setpoint(200_000)  # lost on the way back: asked again
    assert v.t_us == 300_000  # not stepped twice
    assert again == step and sent == step_datagrams
    assert v.stats()["lockstep_repeats"] == 1
    setpoint(300_000)
    assert v.t_us == 400_000
