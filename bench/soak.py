"""Soak: fly in real time for 10 minutes through a lossy link; overruns, memory, log completeness.

``python -m sitl_stub`` (real time, ``--log``) talks to ``python -m nmpc_offboard fly --arm``
(``--log``) through :class:`sitl_stub.linkproxy.LinkProxy` with 5 % loss both ways (and the
latency/jitter you give). Every ``--sample`` seconds the resident memory of both processes and
the machine's load average are read from ``/proc``. At the end:

* deadlines: steps, overruns (the NMPC step took longer than the period), skipped periods and
  hover steps, as counts and as fractions of the steps;
* memory: RSS of both processes at the end of the warm-up (``WARMUP_S`` after the controller
  started flying) and at the end, the growth between them, the least-squares slope over the
  samples after the warm-up (MB per minute), the peak;
* logs: each MCAP file read through its index with every chunk CRC-checked and every JSON
  message decoded (``verify``), and rewritten by ``flight-log recover`` (the non-seeking reader a
  crashed file needs), both counts equal to the file's; the raw frame records equal to the
  frames each process counted (``/mavlink/rx`` = the controller's ``frames_rx`` and so on), the
  per-step topic at the control rate, the stub's telemetry at its rate; the longest gap of the
  controller's received and the stub's sent frames during the flight (a stalled process on a
  loaded machine, or a hole: the exact counts tell which);
* the loss the proxy actually applied in each direction, and the machine (nproc, load average).

Targets: overruns ≤ 1 % of steps, memory growth ≤ 10 MB, logs complete.

Usage: ``python bench/soak.py [--duration 600] [--loss 0.05] [--latency 0] [--jitter 0]
[--trajectory circle] [--out DIR] [--report FILE.md]``. Prints one JSON object and a verdict line;
``--report`` also writes them as Markdown.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from flight_logs.reader import open_log  # noqa: E402
from flight_logs.recover import recover  # noqa: E402
from nmpc_offboard.mavlink.transport import UdpLink  # noqa: E402
from sitl_stub.link_faults import LinkFaults  # noqa: E402
from sitl_stub.linkproxy import LinkProxy  # noqa: E402
from tests.support.processes import child_env, children_cpu_s, end_process  # noqa: E402

WARMUP_S = 30.0  # after the flight starts: NMPC caches, allocator arenas, log channels settle
STUB_TELEMETRY_HZ = 50.0  # ATTITUDE_QUATERNION, LOCAL_POSITION_NED (the controller asks for 50 Hz)
FLYING = "phase: flying"


def rss_mb(pid: int) -> float | None:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"VmRSS:\s+(\d+) kB", text)
    return int(m.group(1)) / 1024.0 if m else None


# ---- memory -------------------------------------------------------------------------------------------

def memory_report(samples: list[tuple[float, float]], t_warm_s: float | None) -> dict[str, Any]:
    """RSS at the end of the warm-up and at the end, growth, slope after the warm-up, peak."""
    if not samples:
        return {"samples": 0}
    after = [(t, mb) for t, mb in samples if t_warm_s is not None and t >= t_warm_s]
    out: dict[str, Any] = {"samples": len(samples), "peak_mb": round(max(mb for _, mb in samples), 2)}
    if len(after) < 2:
        return {**out, "start_mb": None, "end_mb": round(samples[-1][1], 2), "growth_mb": None}
    t = np.array([a[0] for a in after]) - after[0][0]
    mb = np.array([a[1] for a in after])
    slope = float(np.polyfit(t, mb, 1)[0]) * 60.0 if np.ptp(t) > 0 else 0.0
    every_min = [(round(float(ti)), round(float(m), 2)) for k, (ti, m) in enumerate(zip(t, mb, strict=True))
                 if k == 0 or k == len(t) - 1 or int(ti // 60) != int(t[k - 1] // 60)]
    return {**out, "start_mb": round(after[0][1], 2), "end_mb": round(after[-1][1], 2),
            "growth_mb": round(after[-1][1] - after[0][1], 2), "slope_mb_per_min": round(slope, 3),
            "span_s": round(float(t[-1]), 1), "series_s_mb": every_min}


# ---- logs ---------------------------------------------------------------------------------------------

def topic_stats(path: Path, flight_ns: tuple[int, int] | None, gap_topic: str) -> dict[str, Any]:
    """Per-topic counts, the verified count (chunk CRCs, JSON decoded) and the longest gap of
    ``gap_topic`` inside the flight window (log time, ns)."""
    counts: dict[str, int] = {}
    last_ns, gap_ns = None, 0
    with open_log(path) as log:
        total = log.message_count
        span_s = log.duration_s
        verified = 0
        for m in log.messages(log_time_order=False):  # decodes every JSON payload
            verified += 1
            counts[m.topic] = counts.get(m.topic, 0) + 1
        if flight_ns is not None and gap_topic in counts:
            for m in log.messages(gap_topic):
                if flight_ns[0] <= m.log_time_ns <= flight_ns[1]:
                    if last_ns is not None:
                        gap_ns = max(gap_ns, m.log_time_ns - last_ns)
                    last_ns = m.log_time_ns
    return {"file": path.name, "messages": total, "verified": verified, "span_s": round(span_s, 1),
            "topics": counts, "max_gap_s": round(gap_ns / 1e9, 3)}


def recovered_count(path: Path) -> int | str:
    """Messages ``flight-log recover`` salvages from the file (it must be all of them)."""
    with tempfile.TemporaryDirectory(prefix="soak-recover-") as tmp:
        try:
            return recover(path, Path(tmp) / "recovered.mcap").messages
        except Exception as exc:  # reported, not raised: the verdict says INCOMPLETE
            return f"{type(exc).__name__}: {exc}"


def check_log(path: Path, expected: dict[str, int], flight_ns: tuple[int, int] | None,
              flight_s: float, gap_topic: str) -> dict[str, Any]:
    """One log against what its process counted: ``expected`` topic → count (exact), span."""
    s = topic_stats(path, flight_ns, gap_topic)
    s["recovered"] = recovered_count(path)
    s["expected"] = {t: {"expected": n, "logged": s["topics"].get(t, 0)} for t, n in expected.items()}
    problems = []
    if s["verified"] != s["messages"]:
        problems.append(f"verified {s['verified']} of {s['messages']}")
    if s["recovered"] != s["messages"]:
        problems.append(f"recover kept {s['recovered']} of {s['messages']}")
    problems += [f"{t}: {v['logged']} logged, {v['expected']} expected" for t, v in s["expected"].items()
                 if v["logged"] != v["expected"]]
    if s["span_s"] < 0.95 * flight_s:
        problems.append(f"span {s['span_s']} s < flight {flight_s:.1f} s")
    s["gap_topic"] = gap_topic  # a gap is a stalled process as often as a hole: shown, not judged
    s["problems"] = problems
    s["complete"] = not problems
    return s


def rate_check(log: dict[str, Any], topic: str, rate_hz: float, seconds: float) -> dict[str, Any]:
    """Messages of ``topic`` against ``rate_hz`` over ``seconds`` (a rate, not an exact count)."""
    n = log["topics"].get(topic, 0)
    expected = rate_hz * seconds
    return {"topic": topic, "logged": n, "expected_about": round(expected),
            "ratio": round(n / expected, 3) if expected else None}


def flight_window_ns(ctrl_log: Path) -> tuple[int, int] | None:
    """Log times of the controller's ``phase: flying`` and of its last message."""
    with open_log(ctrl_log) as log:
        start = next((m.log_time_ns for m in log.messages("/log")
                      if str(m.payload.get("message", "")).startswith(FLYING)), None)
        return None if start is None else (start, log.end_ns)


# ---- the run ------------------------------------------------------------------------------------------

def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=600.0, help="mission seconds (default 600)")
    p.add_argument("--loss", type=float, default=0.05)
    p.add_argument("--latency", type=float, default=0.0)
    p.add_argument("--jitter", type=float, default=0.0)
    p.add_argument("--trajectory", default="circle",
                   help="default circle (flown through the lossy link with flying's defaults; "
                   "hover soaks the loop, link and logs alone)")
    p.add_argument("--output", default="rotors")
    p.add_argument("--sample", type=float, default=5.0, help="memory sampling period in s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="keep the logs here (default: a temporary directory)")
    p.add_argument("--report", default=None, help="also write the result as Markdown to this file")
    p.add_argument("--nice", type=int, default=0,
                   help="niceness of the stub and the controller (negative: more CPU than the other "
                   "jobs of a shared machine, as a real-time priority would give them; needs root)")
    return p.parse_args(argv)


def start_processes(args: argparse.Namespace, proxy: LinkProxy, port: int, out: Path):
    host, pport = proxy.listen_address
    nice = (lambda: os.nice(args.nice)) if args.nice else None
    stub = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--udp", f"{host}:{pport}", "--log",
                             str(out / "stub"), "--seed", str(args.seed)], cwd=ROOT, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=nice)
    ctrl = subprocess.Popen([sys.executable, "-m", "nmpc_offboard", "fly", "--udp", f"127.0.0.1:{port}",
                             "--arm", "--trajectory", args.trajectory, "--duration", repr(args.duration),
                             "--output", args.output, "--target-system", "1", "--log",
                             str(out / "controller"), "--json", "--quiet"], cwd=ROOT, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=nice)
    return stub, ctrl


def sample_until_done(ctrl: subprocess.Popen, stub: subprocess.Popen, period_s: float) -> dict[str, list]:
    mem: dict[str, list] = {"controller": [], "stub": [], "load": []}
    while ctrl.poll() is None:
        now = time.time()  # the wall clock: the controller's log times are on it too
        for name, proc in (("controller", ctrl), ("stub", stub)):
            mb = rss_mb(proc.pid)
            if mb is not None:
                mem[name].append((now, mb))
        mem["load"].append((now, os.getloadavg()[0]))
        with contextlib.suppress(subprocess.TimeoutExpired):
            ctrl.wait(timeout=period_s)
    return mem


def stop(proc: subprocess.Popen) -> tuple[str, str]:
    return end_process(proc, timeout_s=20.0)


def last_json(text: str) -> dict[str, Any]:
    m = re.search(r"(\{.*\})\s*$", text.strip())
    try:
        return json.loads(m.group(1)) if m else {}
    except ValueError:
        return {}


def fly(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """Run the soak; the raw material of the report."""
    probe = UdpLink.listen(("127.0.0.1", 0))
    port = probe.local_address[1]
    probe.close()
    faults = LinkFaults(loss=args.loss, latency_s=args.latency, jitter_s=args.jitter)
    t0 = time.monotonic()
    with LinkProxy(("127.0.0.1", port), faults=faults, seed=args.seed) as proxy:
        cpu0 = children_cpu_s()
        stub, ctrl = start_processes(args, proxy, port, out)
        try:
            mem = sample_until_done(ctrl, stub, args.sample)
            out_text, err_text = ctrl.communicate(timeout=30)
            ctrl_cpu_s = children_cpu_s() - cpu0
        finally:
            if ctrl.poll() is None:
                ctrl.kill()
                out_text, err_text = ctrl.communicate()
                ctrl_cpu_s = float("nan")
            _, stub_err = stop(stub)
        link = proxy.stats()
    summary = last_json("\n".join(ln for ln in out_text.splitlines() if ln.startswith("{")))
    return {"t0": t0, "wall_s": time.monotonic() - t0, "faults": faults, "mem": mem, "summary": summary,
            "ctrl_err": err_text, "stub_stats": last_json(stub_err), "link": link,
            "ctrl_cpu_s": ctrl_cpu_s}


def loss_applied(link: dict[str, dict[str, int]]) -> dict[str, Any]:
    return {d: {"received": v["received"], "lost": v["lost"],
                "fraction": round(v["lost"] / v["received"], 4) if v["received"] else None}
            for d, v in link.items()}


def analyse(args: argparse.Namespace, run: dict[str, Any], out: Path) -> dict[str, Any]:
    s, stub_stats = run["summary"], run["stub_stats"]
    steps = s.get("steps") or 0
    ctrl_files = sorted((out / "controller").glob("*.mcap"))
    stub_files = sorted((out / "stub").glob("*.mcap"))
    window = flight_window_ns(ctrl_files[0]) if ctrl_files else None
    flight_s = float(s.get("sim_s") or 0.0)
    t_warm = None if window is None else window[0] / 1e9 + WARMUP_S  # wall clock, like the samples
    ctrl_expected = {"/mavlink/rx": s.get("frames_rx", -1), "/mavlink/tx": s.get("frames_tx", -1)}
    # the stub packs frames into datagrams; its raw /mavlink/tx holds one record per datagram
    stub_expected = {"/mavlink/tx": stub_stats.get("datagrams_sent", -1)}
    logs = {"controller": [check_log(f, ctrl_expected, window, flight_s, "/mavlink/rx") for f in ctrl_files],
            "stub": [check_log(f, stub_expected, window, flight_s, "/mavlink/tx") for f in stub_files]}
    rates = []
    if logs["controller"]:
        c = logs["controller"][0]
        rates.append(rate_check(c, "/nmpc/solver_stats", 1.0 / 0.1, flight_s))
    if logs["stub"]:
        rates.append(rate_check(logs["stub"][0], "/mavlink/tx/ATTITUDE_QUATERNION", STUB_TELEMETRY_HZ,
                                logs["stub"][0]["span_s"]))
    loads = [v for _, v in run["mem"]["load"]]
    return {
        "duration_s": args.duration, "trajectory": args.trajectory, "output": args.output, "nice": args.nice,
        "wall_s": round(run["wall_s"], 1), "flight_s": round(flight_s, 1), "faults": vars(run["faults"]),
        "exit_reason": s.get("exit_reason"), "ok": s.get("ok"),
        "message": s.get("message") or run["ctrl_err"][-300:], "log_error": s.get("log_error"),
        "steps": steps, "overruns": s.get("overruns"), "skipped_ticks": s.get("skipped_ticks"),
        "hover_steps": s.get("hover_steps"), "fallbacks": s.get("fallbacks"),
        "overrun_fraction": round((s.get("overruns") or 0) / steps, 4) if steps else None,
        "late_fraction": round(((s.get("overruns") or 0) + (s.get("skipped_ticks") or 0)) / steps, 4)
        if steps else None,
        "solve_ms": s.get("solve_ms"), "rmse_pos_m": s.get("rmse_pos"),
        "estimator_alarms": s.get("estimator_alarms"), "controller_cpu_s": round(run["ctrl_cpu_s"], 1),
        "memory": {k: memory_report(run["mem"][k], t_warm) for k in ("controller", "stub")},
        "loss_applied": loss_applied(run["link"]), "link": run["link"], "logs": logs, "rates": rates,
        "machine": {"nproc": os.cpu_count(), "python": platform.python_version(),
                    "load_average": {"min": round(min(loads), 2), "mean": round(float(np.mean(loads)), 2),
                                     "max": round(max(loads), 2)} if loads else None,
                    "load_average_at_end": [round(x, 2) for x in os.getloadavg()]},
        "log_dir": str(out),
    }


def verdict(r: dict[str, Any]) -> tuple[bool, str]:
    ok_overruns = r["overrun_fraction"] is not None and r["overrun_fraction"] <= 0.01
    growths = [m.get("growth_mb") for m in r["memory"].values()]
    ok_memory = all(g is not None and g <= 10.0 for g in growths)
    logs = [x for v in r["logs"].values() for x in v]
    ok_logs = bool(r["logs"]["controller"]) and bool(r["logs"]["stub"]) and all(x["complete"] for x in logs)
    text = (f"soak: {r['duration_s']:g} s ({r['trajectory']}), exit {r['exit_reason']}, overruns "
            f"{r['overruns']}/{r['steps']} = {100 * (r['overrun_fraction'] or 0):.2f} % "
            f"({'ok' if ok_overruns else 'FAIL'}), memory growth {growths} MB "
            f"({'ok' if ok_memory else 'FAIL'}), logs {'complete' if ok_logs else 'INCOMPLETE'}; "
            f"load average {r['machine']['load_average']} on {r['machine']['nproc']} cores")
    return ok_overruns and ok_memory and ok_logs and bool(r["ok"]), text


def markdown(r: dict[str, Any], line: str) -> str:
    la = r["machine"]["load_average"] or {}
    lines = [f"# Soak: {r['duration_s']:g} s, {r['trajectory']}, {r['faults']['loss']:.0%} loss both ways",
             "", f"`{line}`", "",
             f"- machine: {r['machine']['nproc']} cores, Python {r['machine']['python']}, load average "
             f"(1 min) min {la.get('min')} / mean {la.get('mean')} / max {la.get('max')} during the run; "
             f"stub and controller at niceness {r['nice']}",
             f"- exit: {r['exit_reason']} ({r['message']}); flown {r['flight_s']} s in {r['wall_s']} s wall",
             f"- steps {r['steps']}, overruns {r['overruns']} ({r['overrun_fraction']}), skipped periods "
             f"{r['skipped_ticks']}, hover steps {r['hover_steps']}, fallbacks {r['fallbacks']}; "
             f"step time {json.dumps(r['solve_ms'])} ms; controller CPU {r['controller_cpu_s']} s",
             "- loss applied: " + ", ".join(f"{d} {v['lost']}/{v['received']} ({v['fraction']})"
                                          for d, v in r["loss_applied"].items()),
             ""]
    lines += ["| process | RSS after warm-up (MB) | at end | growth | slope (MB/min) | peak |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {k} | {m.get('start_mb')} | {m.get('end_mb')} | {m.get('growth_mb')} | "
              f"{m.get('slope_mb_per_min')} | {m.get('peak_mb')} |" for k, m in r["memory"].items()]
    lines += ["", "RSS after the warm-up (s after it, MB), about once a minute: "
              + "; ".join(f"{k} {m.get('series_s_mb')}" for k, m in r["memory"].items())]
    lines += ["", "| log | messages | verified | recovered | span (s) | longest gap in flight (s) | checks |",
              "|---|---|---|---|---|---|---|"]
    for k, v in r["logs"].items():
        for x in v:
            checks = "; ".join(x["problems"]) or "complete: " + ", ".join(
                f"{t} {e['logged']} = {e['expected']}" for t, e in x["expected"].items())
            lines.append(f"| {k} `{x['file']}` | {x['messages']} | {x['verified']} | {x['recovered']} | "
                         f"{x['span_s']} | {x['max_gap_s']} ({x['gap_topic']}) | {checks} |")
    lines += ["", "Rates: " + "; ".join(f"{q['topic']} {q['logged']} (about {q['expected_about']} "
                                         f"expected, ratio {q['ratio']})" for q in r["rates"]), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="soak-"))
    run = fly(args, out)
    result = analyse(args, run, out)
    print(json.dumps(result, indent=1))
    ok, line = verdict(result)
    print(line)
    if args.report:
        Path(args.report).write_text(markdown(result, line))
    if args.out is None and all(x["complete"] for v in result["logs"].values() for x in v):
        shutil.rmtree(out, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
