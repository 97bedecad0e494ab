"""Child processes of the tests and benchmarks: this checkout's environment, free loopback ports,
the SITL stub as a process, and ending what was started."""

from __future__ import annotations

import contextlib
import os
import resource
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def child_env(**extra: str) -> dict[str, str]:
    """Environment for ``python -m ...`` children: this checkout first on the import path,
    MAVLink 2 (as the CLIs set it), then ``extra``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]).rstrip(
        os.pathsep)
    env["MAVLINK20"] = "1"
    env.update(extra)
    return env


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (e.g. for a live view's server)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def end_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> tuple[str, str]:
    """End a child: SIGTERM (the CLIs hand back and write their summaries on it), SIGKILL if it
    is still there after ``timeout_s``; returns its remaining (stdout, stderr)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


@contextlib.contextmanager
def stub(*args: str) -> Iterator[subprocess.Popen]:
    """``python -m sitl_stub ARGS`` as a child process, always ended."""
    proc = subprocess.Popen([sys.executable, "-m", "sitl_stub", *args], cwd=REPO_ROOT, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        end_process(proc)


def children_cpu_s() -> float:
    """User + system CPU seconds of the ended, waited-for children of this process."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime
