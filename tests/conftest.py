"""Shared test helpers: the repository root and an environment for child processes."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


def child_env(**extra: str) -> dict[str, str]:
    """Environment for ``python -m ...`` children: this checkout first on the import path."""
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


@pytest.fixture
def python_exe() -> str:
    return sys.executable


@contextlib.contextmanager
def stub(*args: str) -> Iterator[subprocess.Popen]:
    """``python -m sitl_stub ARGS`` as a child process, always ended (SIGTERM, then SIGKILL)."""
    proc = subprocess.Popen([sys.executable, "-m", "sitl_stub", *args], cwd=REPO_ROOT, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield proc
    finally:
        end_process(proc)


def end_process(proc: subprocess.Popen) -> None:
    """End a child process: SIGTERM, then SIGKILL if it is still there after 10 s."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
