"""The stub's ground-truth payload: JSON-ready lists, non-finite values as null."""

from __future__ import annotations

import math

import numpy as np

from sitl_stub.recording import ground_truth_payload


def test_ground_truth_payload_is_plain_floats_with_nan_as_none() -> None:
    x = np.arange(12, dtype=float)
    x[3] = np.nan
    p = ground_truth_payload(1_500_000_000, x, np.array([1.0, 2.0, np.inf, 4.0]), "OFFBOARD",
                             np.True_, False, [0.0, -0.5, 0.0, 1.0, 2.0, 3.0])
    assert p["stamp"] == {"sec": 1, "nsec": 500_000_000}
    assert p["x"] == [0.0, 1.0, 2.0, None] + [float(v) for v in range(4, 12)]
    assert p["omega_rad_s"] == [1.0, 2.0, None, 4.0]
    assert p["disturbance"] == [0.0, -0.5, 0.0, 1.0, 2.0, 3.0]
    assert all(type(v) is float for v in p["disturbance"] + p["x"][:3])
    assert p["armed"] is True and p["landed"] is False and p["mode"] == "OFFBOARD"
    assert not any(isinstance(v, float) and not math.isfinite(v) for v in p["x"] + p["omega_rad_s"])
