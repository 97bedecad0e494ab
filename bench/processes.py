"""Child processes of the bench scripts: their environment, their end, their CPU time."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def child_env() -> dict[str, str]:
    """This checkout's packages first on the path, MAVLink 2 (as the CLIs set it)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["MAVLINK20"] = "1"
    return env


def stop_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> tuple[str, str]:
    """SIGTERM (the CLIs hand back and write their summaries on it), SIGKILL after the timeout;
    the process's remaining output."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def children_cpu_s() -> float:
    """User + system CPU seconds of the ended, waited-for children of this process."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime
