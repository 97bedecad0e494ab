"""The stub's side of flight recording: opening and closing its log, and the ground-truth payload.

The recorder interface and the MCAP writer live in ``flight_logs`` (:class:`flight_logs.Recorder`,
:class:`flight_logs.NullRecorder` without ``--log``); this module only shapes what the stub hands
them. Topic ``/sim/ground_truth``::

    {"stamp": {"sec", "nsec"}, "x": [12 floats, state order (5a), ENU/FLU],
     "omega_rad_s": [4], "mode": str, "armed": bool, "landed": bool,
     "disturbance": [ω1, ω2, ω3 (rad/s²), wind_x, wind_y, wind_z (ENU m/s)]}
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from flight_logs.recorder import Recorder
from flight_logs.topics import SIM_GROUND_TRUTH, SIM_POSE
from nmpc_offboard.errors import ConfigFileError

# the true state, and its pose as foxglove.PoseInFrame (ENU world / FLU body)
GROUND_TRUTH_TOPIC, SIM_POSE_TOPIC = SIM_GROUND_TRUTH, SIM_POSE


def open_recorder(out_dir: str | Path, metadata: dict[str, Any], attachments: dict[str, bytes],
                  on_error: Callable[[str], None] | None = None) -> Recorder:
    """A ``flight_logs.FlightLogWriter`` for role ``stub`` in ``out_dir``; ``on_error(message)``
    is called once if writing fails later (disk full, file deleted): the vehicle flies on."""
    try:
        from flight_logs import FlightLogWriter
    except ImportError as exc:
        raise ConfigFileError(str(out_dir), f"--log needs the flight_logs package ({exc})") from None
    try:
        return FlightLogWriter.create(out_dir, role="stub", metadata=metadata, attachments=attachments,
                                      on_error=on_error)
    except OSError as exc:
        raise ConfigFileError(str(out_dir), f"cannot create the flight log ({exc})") from None


def close_recorder(recorder: Recorder) -> str | None:
    """Close the log; why it failed, or None. Never raises (the run is over, its report is due)."""
    try:
        recorder.close()
    except OSError as exc:  # flight_logs.LogWriteError is one
        return str(exc)
    return None


def stamp(t_ns: int) -> dict[str, int]:
    """A log time in integer nanoseconds as the ``{sec, nsec}`` object of the JSON channels."""
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def ground_truth_payload(t_ns: int, x: np.ndarray, omega_rad_s: np.ndarray, mode: str,
                         armed: bool, landed: bool, disturbance: list[float]) -> dict[str, Any]:
    """The ``/sim/ground_truth`` record of one instant (see the module docstring for its fields)."""
    return {
        "stamp": stamp(t_ns),
        "x": _finite_list(x),
        "omega_rad_s": _finite_list(omega_rad_s),
        "mode": mode,
        "armed": bool(armed),
        "landed": bool(landed),
        "disturbance": _finite_list(disturbance),
    }


def _finite_list(values: Any) -> list[float | None]:
    """Floats with NaN/inf as None (JSON has no NaN); one conversion, not one per element."""
    out = np.asarray(values, dtype=float).ravel().tolist()
    if all(map(math.isfinite, out)):
        return out
    return [v if math.isfinite(v) else None for v in out]
