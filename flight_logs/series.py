"""Time series pulled out of flight logs for plotting and comparison (NumPy arrays, ns times).

Each function returns ``(t_ns, values)`` with ``t_ns`` an int64 array of log times and ``values``
a float array with NaN where the log had null, or ``None`` if the log lacks the topic.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import numpy as np

from flight_logs import topics
from flight_logs.reader import FlightLog

Series = tuple[np.ndarray, np.ndarray]


def _array(rows: Sequence[Sequence[float | None]], width: int) -> np.ndarray:
    out = np.full((len(rows), width), np.nan)
    for i, row in enumerate(rows):
        vals = [np.nan if v is None else float(v) for v in list(row)[:width]]
        out[i, : len(vals)] = vals
    return out


def field_series(log: FlightLog, topic: str, key: str, width: int, row: int | None = None) -> Series | None:
    """``payload[key]`` (or ``payload[key][row]`` for a matrix) of every message on ``topic``."""
    pairs = log.payloads(topic)
    if not pairs:
        return None
    t_ns = np.array([t for t, _ in pairs], dtype=np.int64)
    rows = []
    for _, payload in pairs:
        value = payload.get(key) if isinstance(payload, dict) else None
        if row is not None:
            value = value[row] if isinstance(value, list) and len(value) > row else None
        rows.append(value if isinstance(value, list) else [])
    return t_ns, _array(rows, width)


def estimate(log: FlightLog) -> Series | None:
    """The controller's state estimate, order (5a)."""
    return field_series(log, topics.ESTIMATOR_STATE, "x", topics.STATE_SIZE)


def ground_truth(log: FlightLog) -> Series | None:
    """The stub's true state, order (5a)."""
    return field_series(log, topics.SIM_GROUND_TRUTH, "x", topics.STATE_SIZE)


def true_rotor_speeds(log: FlightLog) -> Series | None:
    """The stub's rotor speeds Ω1..Ω4 in rad/s."""
    return field_series(log, topics.SIM_GROUND_TRUTH, "omega_rad_s", 4)


def reference_now(log: FlightLog) -> Series | None:
    """The first row of each reference horizon: [x, y, z, ψ] wanted at that step."""
    return field_series(log, topics.NMPC_REFERENCE, "ref", 4, row=0)


def commanded_rotor_speeds(log: FlightLog) -> Series | None:
    """The rotor speeds the controller applied, in rad/s: the first input of each NMPC
    prediction, else HIL_ACTUATOR_CONTROLS × Ω_max (Ω_max from the ``run`` metadata)."""
    predicted = field_series(log, topics.NMPC_PREDICTION, "omega_rad_s", 4, row=0)
    if predicted is not None and np.isfinite(predicted[1]).any():
        return predicted
    for direction in ("tx", "rx"):
        hil = field_series(log, topics.mavlink_decoded_topic(direction, "HIL_ACTUATOR_CONTROLS"),
                           "controls", 4)
        if hil is not None:
            return hil[0], hil[1] * omega_max_rad_s(log)
    return None


def omega_max_rad_s(log: FlightLog) -> np.ndarray:
    """Ω_max per rotor from the ``run`` metadata; NaN (so the command plots as unknown) if absent."""
    text = log.metadata().get(topics.RUN_METADATA, {}).get("omega_max_rad_s")
    try:
        value = np.broadcast_to(np.asarray(json.loads(text), dtype=float), (4,))
    except (TypeError, ValueError):
        return np.full(4, np.nan)
    return np.array(value)


def solve_times_ms(log: FlightLog) -> Series | None:
    """NMPC solve time per step in ms."""
    pairs = log.payloads(topics.NMPC_SOLVER_STATS)
    if not pairs:
        return None
    t_ns = np.array([t for t, _ in pairs], dtype=np.int64)
    ms = [p.get("solve_ms") if isinstance(p, dict) else None for _, p in pairs]
    return t_ns, np.array([np.nan if v is None else float(v) for v in ms])


def role(log: FlightLog) -> str:
    """``controller`` / ``stub`` from the ``run`` metadata, else guessed from the topics."""
    declared = log.metadata().get(topics.RUN_METADATA, {}).get("role")
    if declared:
        return declared
    return topics.ROLE_STUB if topics.SIM_GROUND_TRUTH in log.topics() else topics.ROLE_CONTROLLER
