"""Soak: fly in real time for 10 minutes through a lossy link; overruns, memory, log completeness.

``python -m sitl_stub`` (real time, ``--log``) talks to ``python -m nmpc_offboard fly --arm``
(``--log``) through :class:`sitl_stub.linkproxy.LinkProxy` with 5 % loss both ways (and the
latency/jitter you give). Every ``--sample`` seconds the resident memory of both processes is
read from ``/proc``. At the end: the controller's summary (steps, deadline overruns, hover
fallbacks, solve times), the memory growth after the warm-up, and both MCAP logs are opened and
every chunk verified (message counts, time span versus the flight).

Targets of issue 8: overruns ≤ 1 % of steps, memory growth ≤ 10 MB, logs complete.

Usage: ``python bench/soak.py [--duration 600] [--loss 0.05] [--latency 0] [--jitter 0]
[--trajectory circle] [--out DIR]``. Prints one JSON object and a verdict line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from flight_logs.reader import open_log  # noqa: E402
from nmpc_offboard.transport import UdpLink  # noqa: E402
from sitl_stub.linkproxy import LinkFaults, LinkProxy  # noqa: E402

WARMUP_S = 30.0


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["MAVLINK20"] = "1"
    return env


def rss_mb(pid: int) -> float | None:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"VmRSS:\s+(\d+) kB", text)
    return int(m.group(1)) / 1024.0 if m else None


def check_log(path: Path, flight_s: float) -> dict:
    with open_log(path) as log:
        verified = log.verify()
        return {"file": path.name, "messages": log.message_count, "verified": verified,
                "span_s": round(log.duration_s, 1), "covers_flight": log.duration_s >= 0.95 * flight_s,
                "topics": len(log.topics())}


def growth(samples: list[tuple[float, float]], t_start: float) -> float | None:
    after = [mb for t, mb in samples if t - t_start >= WARMUP_S]
    return round(after[-1] - after[0], 2) if len(after) >= 2 else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=600.0, help="mission seconds (default 600)")
    p.add_argument("--loss", type=float, default=0.05)
    p.add_argument("--latency", type=float, default=0.0)
    p.add_argument("--jitter", type=float, default=0.0)
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--output", default="rotors")
    p.add_argument("--sample", type=float, default=5.0, help="memory sampling period in s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="keep the logs here (default: a temporary directory)")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="soak-"))
    ctrl_log, stub_log = out / "controller", out / "stub"
    probe = UdpLink.listen(("127.0.0.1", 0))
    port = probe.local_address[1]
    probe.close()
    faults = LinkFaults(loss=args.loss, latency_s=args.latency, jitter_s=args.jitter)
    mem: dict[str, list[tuple[float, float]]] = {"controller": [], "stub": []}
    t0 = time.monotonic()
    with LinkProxy(("127.0.0.1", port), faults=faults, seed=args.seed) as proxy:
        host, pport = proxy.listen_address
        stub = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--udp", f"{host}:{pport}", "--log",
                                 str(stub_log), "--seed", str(args.seed)], cwd=ROOT, env=child_env(),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ctrl = subprocess.Popen([sys.executable, "-m", "nmpc_offboard", "fly", "--udp", f"127.0.0.1:{port}",
                                 "--arm", "--trajectory", args.trajectory, "--duration", repr(args.duration),
                                 "--output", args.output, "--target-system", "1", "--log", str(ctrl_log),
                                 "--json", "--quiet"], cwd=ROOT, env=child_env(),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            while ctrl.poll() is None:
                now = time.monotonic()
                for name, proc in (("controller", ctrl), ("stub", stub)):
                    mb = rss_mb(proc.pid)
                    if mb is not None:
                        mem[name].append((now, mb))
                with contextlib.suppress(subprocess.TimeoutExpired):
                    ctrl.wait(timeout=args.sample)
            out_text, err_text = ctrl.communicate(timeout=30)
        finally:
            if ctrl.poll() is None:
                ctrl.kill()
                ctrl.communicate()
            if stub.poll() is None:
                stub.send_signal(signal.SIGTERM)
            try:
                stub.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                stub.kill()
                stub.communicate()
        link_stats = proxy.stats()
    wall_s = time.monotonic() - t0
    lines = [ln for ln in out_text.splitlines() if ln.startswith("{")]
    s = json.loads(lines[-1]) if lines else {}
    steps, overruns = s.get("steps") or 0, s.get("overruns") or 0
    ticks = steps + (s.get("hover_steps") or 0)
    logs = {"controller": [check_log(f, args.duration) for f in sorted(ctrl_log.glob("*.mcap"))],
            "stub": [check_log(f, args.duration) for f in sorted(stub_log.glob("*.mcap"))]}
    result = {
        "duration_s": args.duration, "wall_s": round(wall_s, 1), "faults": vars(faults),
        "exit_reason": s.get("exit_reason"), "message": s.get("message") or err_text[-300:],
        "steps": steps, "hover_steps": s.get("hover_steps"), "overruns": overruns,
        "overrun_fraction": round(overruns / steps, 4) if steps else None,
        "expected_ticks": round(args.duration / 0.1), "ticks": ticks,
        "solve_ms": s.get("solve_ms"), "rmse_pos_m": s.get("rmse_pos"),
        "estimator_alarms": s.get("estimator_alarms"),
        "memory_mb": {k: {"start": v[0][1] if v else None, "end": v[-1][1] if v else None,
                          "growth_after_warmup": growth(v, t0)} for k, v in mem.items()},
        "link": link_stats, "logs": logs, "log_dir": str(out),
    }
    print(json.dumps(result, indent=1))
    ok_overruns = result["overrun_fraction"] is not None and result["overrun_fraction"] <= 0.01
    growths = [m["growth_after_warmup"] for m in result["memory_mb"].values()]
    ok_memory = all(g is not None and g <= 10.0 for g in growths)
    ok_logs = all(x["covers_flight"] and x["verified"] == x["messages"] for v in logs.values() for x in v) \
        and all(logs.values())
    print(f"soak: {args.duration:g} s, exit {result['exit_reason']}, overruns {overruns}/{steps} "
          f"({'ok' if ok_overruns else 'FAIL'}), memory growth {growths} MB "
          f"({'ok' if ok_memory else 'FAIL'}), logs {'complete' if ok_logs else 'INCOMPLETE'}")
    if args.out is None and ok_logs:
        shutil.rmtree(out, ignore_errors=True)
    return 0 if (ok_overruns and ok_memory and ok_logs and s.get("ok")) else 1


if __name__ == "__main__":
    sys.exit(main())
