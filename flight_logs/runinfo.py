"""The ``run`` metadata record: who wrote a log, where, when, with which library versions."""

from __future__ import annotations

import os
import platform
import socket
import sys
import time
from collections.abc import Mapping
from importlib import metadata as importlib_metadata
from typing import Any

from flight_logs.encoding import metadata_value

VERSIONED_PACKAGES = ("numpy", "casadi", "pymavlink", "mcap", "zstandard", "nmpc-offboard")

MEDIA_TYPES = {".toml": "application/toml", ".json": "application/json", ".yaml": "application/yaml",
               ".yml": "application/yaml", ".csv": "text/csv", ".txt": "text/plain"}


def package_version(name: str) -> str:
    """Installed version of distribution ``name`` (without importing it), or "not installed"."""
    try:
        return importlib_metadata.version(name)
    except importlib_metadata.PackageNotFoundError:
        return "not installed"


def run_metadata(role: str, start_time_ns: int, extra: Mapping[str, Any]) -> dict[str, str]:
    """The ``run`` record: our facts first, then the producer's keys (which may add to them)."""
    record = {
        "role": role,
        "pid": str(os.getpid()),
        "hostname": socket.gethostname(),
        "start_time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(start_time_ns / 1e9)),
        "start_time_ns": str(start_time_ns),
        "python": platform.python_version(),
        "platform": sys.platform,
        "argv": metadata_value(sys.argv),
    }
    for name in VERSIONED_PACKAGES:
        record[name.replace("-", "_")] = package_version(name)
    for key, value in extra.items():
        record[str(key)] = metadata_value(value)
    return record


def media_type_for(name: str) -> str:
    """A media type for an attachment from its file name's extension."""
    _, ext = os.path.splitext(name.lower())
    return MEDIA_TYPES.get(ext, "application/octet-stream")
