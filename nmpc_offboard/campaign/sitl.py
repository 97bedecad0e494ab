"""The ``sitl`` run kind: one lockstep flight over MAVLink, as three processes on the worker.

``sitl-stub`` (the drawn vehicle: its parameters, friction, noise seed and motor faults) sends
to the controller — through ``sitl_stub.linkproxy`` when the spec asks for link faults — and
``nmpc-offboard fly --lockstep --arm --json`` flies the mission with the nominal vehicle and the
faults declared, as :func:`~nmpc_offboard.campaign.runner.simulate_run` tells its controller.
Processes, not imports: the controller never imports the stub, a crashing flight cannot take
the worker with it, and each flight is exactly what a user would run by hand. They run this
checkout's code (its folder first on ``PYTHONPATH``), on loopback ports, and are always ended.

Tracking is measured on the stub's ground truth (its MCAP log) against the reference, like
``demo``; the rotor-bound violations, fallbacks and step times are the controller's own counts.
A flight that does not complete (link lost, handshake refused) is a flown row that failed; a
controller that prints no summary, or a flight over ``timeout_s``, is an error row.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

import nmpc_offboard
from nmpc_offboard.campaign.expand import RunSpec
from nmpc_offboard.campaign.metrics import timing_metrics, tracking_metrics
from nmpc_offboard.model import PHI, PSI, THETA, X, Y, Z

STOP_TIMEOUT_S = 5.0
# Runs ``python ARGS`` after asking Linux for SIGTERM when the parent goes (PR_SET_PDEATHSIG = 1,
# kept across exec); elsewhere the flight's own timeouts end it. A wrapper rather than a
# preexec_fn, which is unsafe in a threaded worker.
DIE_WITH_PARENT = ("import ctypes, os, sys\n"
                   "try:\n    ctypes.CDLL(None).prctl(1, 15)\nexcept (OSError, AttributeError):\n    pass\n"
                   "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])")
SEED_MODULUS = 2**31  # the stub's and the proxy's seeds: plain ints
CODE_ROOT = Path(nmpc_offboard.__file__).resolve().parents[1]
ANGLE_BOUND_RAD = math.pi / 2  # (1a)-(1b): what the state-bound violations count against


def sitl_run(run: RunSpec) -> dict[str, Any]:
    """Fly ``run`` against ``sitl-stub`` over loopback UDP; the metric columns of its row."""
    from nmpc_offboard.sim.truth import read_ground_truth

    with tempfile.TemporaryDirectory(prefix="campaign-sitl-") as tmp:
        work = Path(tmp)
        ctl_port = free_udp_port()
        procs: list[subprocess.Popen] = []
        try:
            vehicle_port = ctl_port
            if run.link is not None and run.link.faulty:
                vehicle_port = free_udp_port()
                procs.append(_start(proxy_command(run, vehicle_port, ctl_port), work / "proxy"))
            ctl = _start(controller_command(run, ctl_port, work), work / "controller")
            procs.append(ctl)
            procs.append(_start(stub_command(run, vehicle_port, work), work / "stub"))
            try:
                ctl.wait(timeout=run.timeout_s)
            except subprocess.TimeoutExpired:
                raise TimeoutError(f"the flight took over {run.timeout_s:g} s (sitl.timeout_s)") from None
        finally:
            for proc in reversed(procs):
                end_process(proc)
        summary = _last_json(work / "controller.out")
        if summary is None:
            tail = (work / "controller.err").read_text(errors="replace")[-600:]
            raise RuntimeError(f"nmpc-offboard fly exited {ctl.returncode} without a summary: {tail}")
        logs = sorted((work / "stub-log").glob("*.mcap"))
        if not logs:
            raise RuntimeError("sitl-stub wrote no flight log")
        t_s, x, _ = read_ground_truth(logs[-1])
        metrics = truth_metrics(run, summary, t_s, x)
        metrics["details_json"] = json.dumps({
            "exit_reason": summary.get("exit_reason"), "message": summary.get("message"),
            **{k: summary.get(k) for k in ("frames_rx", "frames_tx", "setpoint_resends", "overruns")},
            "link": _last_json(work / "proxy.out") if run.link is not None and run.link.faulty else None,
        }, sort_keys=True)
        return metrics


def truth_metrics(run: RunSpec, summary: dict[str, Any], t_s: np.ndarray, x: np.ndarray) -> dict[str, Any]:
    """The row's metrics: tracking on the ground truth of the flight, counts from the controller."""
    start = summary.get("flight_start_vehicle_s")
    steps = int(summary.get("steps") or 0)
    if start is None or steps == 0:
        inside = np.zeros(t_s.size, dtype=bool)
    else:
        inside = (t_s >= start) & (t_s <= start + steps * run.ts_s)
    tt, xx = t_s[inside], x[inside]
    ref = run.mission.reference().sample(tt - (start or 0.0)) if tt.size else np.zeros((0, 4))
    err = xx[:, [X, Y, Z, PSI]] - ref
    err[:, 3] = (err[:, 3] + math.pi) % (2.0 * math.pi) - math.pi
    axes = ("x", "y", "z", "psi")
    rmse = {a: float(np.sqrt(np.mean(err[:, i] ** 2))) if tt.size else None for i, a in enumerate(axes)}
    rmse_pos = float(np.sqrt(np.mean(np.sum(err[:, :3] ** 2, axis=1)))) if tt.size else None
    tilt = np.abs(xx[:, [PHI, THETA]])
    metrics = tracking_metrics(rmse, rmse_pos, err[:, :3], xx[:, Z], tilt)
    solve = summary.get("solve_ms") or {}
    completed = summary.get("exit_reason") == "completed"
    metrics.update({
        "steps": steps, "completed": completed,
        "diverged": not bool(np.all(np.isfinite(xx))) if xx.size else False,
        "rotor_bound_violations": int(summary.get("rotor_bound_violations") or 0),
        "state_bound_violations": int(np.count_nonzero(np.any(tilt > ANGLE_BOUND_RAD, axis=1))),
        "fallbacks": int(summary.get("fallbacks") or 0),
    })
    metrics.update(timing_metrics(np.zeros(0)))  # the controller reports percentiles, not steps
    metrics.update({"solve_ms_p50": solve.get("median"), "solve_ms_p99": solve.get("p99")})
    return metrics


def controller_command(run: RunSpec, port: int, work: Path) -> list[str]:
    """``nmpc-offboard fly`` in lockstep with the run's controller settings and declared faults."""
    c = run.controller
    cmd = [sys.executable, "-m", "nmpc_offboard", "fly", "--udp", f"127.0.0.1:{port}", "--lockstep", "--arm",
           "--json", "--quiet", "--target-system", "1", "--ts", repr(run.ts_s), "--horizon", str(c.horizon)]
    if c.backend is not None:
        cmd += ["--backend", c.backend]
    if c.max_tilt_rad is not None:
        cmd += ["--max-tilt", repr(c.max_tilt_rad)]
    if c.lambda_du is not None:
        cmd += ["--slew-weight", repr(c.lambda_du)]
    if run.duration_s is not None:
        cmd += ["--duration", repr(run.duration_s)]
    if run.mission.table:
        path = work / "mission.csv"
        path.write_text("t,x,y,z,psi\n" + "".join(",".join(repr(v) for v in row) + "\n"
                                                  for row in run.mission.table))
        cmd += ["--reference", str(path)]
    else:
        cmd += ["--trajectory", run.mission.name]
    for t, rotor, fraction in run.faults:
        cmd += ["--motor-fault", f"{t!r}:{rotor}:{fraction!r}"]
    return cmd


def stub_command(run: RunSpec, port: int, work: Path) -> list[str]:
    """``sitl-stub`` in lockstep with the drawn vehicle, friction, seed and faults (vehicle time)."""
    from nmpc_offboard.offboard.loop import OffboardConfig

    plant = work / "plant.toml"
    plant.write_text("".join(f"{k} = {_toml(v)}\n" for k, v in run.plant.to_dict().items()))
    # The mission's t = 0 on the vehicle's clock: 1 s of streaming, then OFFBOARD and arming,
    # one period each to be acknowledged and one to be seen (deterministic in lockstep).
    start_s = OffboardConfig().preflight_stream_s + 4 * run.ts_s
    cmd = [sys.executable, "-m", "sitl_stub", "--udp", f"127.0.0.1:{port}", "--lockstep",
           "--lockstep-period", repr(run.ts_s), "--seed", str(run.seed % SEED_MODULUS),
           "--scenario", run.scenario, "--params", str(plant),
           "--friction", ",".join(repr(k) for k in run.friction_per_s), "--log", str(work / "stub-log")]
    for t, rotor, fraction in run.faults:
        cmd += ["--motor-fault", f"{start_s + t!r}:{rotor}:{fraction!r}"]
    return cmd


def proxy_command(run: RunSpec, listen_port: int, target_port: int) -> list[str]:
    """``sitl_stub.linkproxy`` between the vehicle and the controller, seeded by the run."""
    link = run.link
    assert link is not None
    return [sys.executable, "-m", "sitl_stub.linkproxy", "--listen", f"127.0.0.1:{listen_port}",
            "--target", f"127.0.0.1:{target_port}", "--loss", repr(link.loss), "--latency",
            repr(link.latency_s), "--jitter", repr(link.jitter_s), "--duplicate", repr(link.duplicate),
            "--reorder", repr(link.reorder), "--seed", str(run.seed % SEED_MODULUS)]


def free_udp_port() -> int:
    """A loopback UDP port free right now (bound and released through the transport module)."""
    from nmpc_offboard.mavlink.transport import UdpLink

    link = UdpLink.listen(("127.0.0.1", 0))
    try:
        return int(link.local_address[1])
    finally:
        link.close()


def child_env() -> dict[str, str]:
    """This process's environment with this checkout first on the import path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(CODE_ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def _start(cmd: list[str], stem: Path) -> subprocess.Popen:
    """A child with its output in ``stem``.out/.err (files: a pipe nobody reads could fill),
    terminated by the kernel if the worker dies first: a cancelled campaign closes its workers
    with flights in the middle, and a lockstep stub would wait for setpoints for ever."""
    with open(f"{stem}.out", "w") as out, open(f"{stem}.err", "w") as err:
        return subprocess.Popen([sys.executable, "-c", DIE_WITH_PARENT, *cmd[1:]], stdout=out, stderr=err,
                                stdin=subprocess.DEVNULL, env=child_env(), cwd=str(stem.parent))


def end_process(proc: subprocess.Popen) -> None:
    """SIGTERM (the commands write their summaries on it), SIGKILL if it lingers."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _last_json(path: Path) -> dict[str, Any] | None:
    """The last line of a file that is a JSON object (the commands print one at the end)."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                return None
    return None


def _toml(value: Any) -> str:
    """A number or a list of numbers as TOML (integers stay integers: rotor_spin)."""
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value) if isinstance(value, int) and not isinstance(value, bool) else repr(float(value))
