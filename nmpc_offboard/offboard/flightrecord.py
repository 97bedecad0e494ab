"""What an offboard flight records: counters and tracking statistics, and the MCAP channels.

:class:`FlightRecord` accumulates one entry per control step (estimate, reference, command,
solve time) and the link counters, and turns them into the summary object (the fields of
``simulate --json``, measured against the estimate: the controller does not know the truth).
:class:`TickRecorder` writes the estimate, reference, prediction, state bounds and solver
statistics and the raw and decoded frames to a ``flight_logs`` recorder (DESIGN.md §7), at once
or, deferred, when the loop says (:meth:`TickRecorder.flush`).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from typing import Any

import numpy as np

from flight_logs.deferred import DeferredWrites, share_writing, write_while_idle
from flight_logs.topics import (  # the channel layout of DESIGN.md §7
    ESTIMATOR_POSE,
    ESTIMATOR_STATE,
    FRAME_WORLD,
    LINK_STATS,
    NMPC_PREDICTED_PATH,
    NMPC_PREDICTION,
    NMPC_REFERENCE,
    NMPC_SOLVER_STATS,
    NMPC_STATE_BOUNDS,
)
from nmpc_offboard.control.interface import ControlResult
from nmpc_offboard.estimation.config import Estimate
from nmpc_offboard.frames import quaternions_wxyz_from_euler_zyx, wrap_to_pi
from nmpc_offboard.model import NX, PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.params import VehicleParams

_BOUND_TOL_RAD_S = 1e-6


def _stats_ms(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None, "p99": None, "max": None}
    a = np.asarray(values, dtype=float)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(np.max(a))}


class FlightRecord:
    """Per-step tracking data and link counters of one flight.

    The per-step series grow with the flight, so they are packed C doubles (``array('d')``, 8
    bytes a value; the 4-vectors flattened, 4 values a step): a list of small NumPy arrays took
    about 540 bytes a step, 0.3 MB a minute at 10 Hz, the bulk of the controller's memory growth
    in the soak. Read them with ``np.asarray(...).reshape(-1, 4)``.
    """

    def __init__(self, params: VehicleParams):
        self.params = params
        self.times_s = array("d")  # mission time of each step
        self.vehicle_times_s = array("d")  # control instant on the vehicle's clock
        self.references = array("d")  # ref row 0 [x, y, z, ψ], 4 values a step
        self.commanded = array("d")  # the controller's rotor speeds Ω1..Ω4, 4 values a step
        self.statuses: list[str] = []  # SolveStatus values (shared strings: 8 bytes a step)
        self.flight_start_vehicle_s: float | None = None
        self.errors = array("d")  # [ex, ey, ez, eψ] estimate − reference, 4 values a step
        self.solve_ms = array("d")
        self.steps = 0
        self.overruns = 0
        self.fallbacks = 0
        self.hover_steps = 0
        self.skipped_ticks = 0  # real time: periods missed entirely (the loop was too late)
        self.estimator_alarms = 0
        self.rotor_bound_violations = 0
        self.state_bound_violations = 0
        # Datagrams (a vehicle may pack several MAVLink frames into one, as PX4 and the stub do);
        # the JSON keys keep their first name, frames_rx/frames_tx, for scripts that read them.
        self.frames_rx = 0
        self.frames_tx = 0
        self.setpoint_resends = 0  # real time: copies of the period's setpoint (loss tolerance)
        self.ignored_messages = 0
        self.send_errors = 0
        self.last_send_error = ""
        self.last_error_m = math.nan
        self.last_solve_ms = math.nan

    def add_step(self, t_s: float, estimate: Estimate, ref_now: np.ndarray, result: ControlResult,
                 step_ms: float, overrun: bool) -> None:
        x = estimate.state
        self.vehicle_times_s.append(float(estimate.t_s))
        self.references.extend(np.asarray(ref_now, dtype=float).reshape(4).tolist())
        self.commanded.extend(np.asarray(result.omega_rad_s, dtype=float).reshape(4).tolist())
        self.statuses.append(result.status.value)
        err = np.array([x[X] - ref_now[0], x[Y] - ref_now[1], x[Z] - ref_now[2],
                        wrap_to_pi(float(x[PSI] - ref_now[3]))], dtype=float)
        self.times_s.append(float(t_s))
        self.errors.extend(err.tolist())
        self.solve_ms.append(float(step_ms))
        self.steps += 1
        self.overruns += int(overrun)
        self.fallbacks += int(result.status.is_fallback)
        omega = np.asarray(result.omega_rad_s, dtype=float)
        p = self.params
        if not (np.all(np.isfinite(omega)) and np.all(omega >= p.omega_min - _BOUND_TOL_RAD_S)
                and np.all(omega <= p.omega_max + _BOUND_TOL_RAD_S)):
            self.rotor_bound_violations += 1
        if abs(x[PHI]) > math.pi / 2 or abs(x[THETA]) > math.pi / 2:
            self.state_bound_violations += 1
        self.last_error_m = float(np.linalg.norm(err[:3]))
        self.last_solve_ms = step_ms

    def summary(self, controller: str) -> dict[str, Any]:
        """The ``simulate --json`` fields (tracking measured on the estimate) plus link counters."""
        e = np.asarray(self.errors, dtype=float).reshape(-1, 4)
        axes = ("x", "y", "z", "psi")
        if len(e):
            rmse = {a: float(np.sqrt(np.mean(e[:, i] ** 2))) for i, a in enumerate(axes)}
            max_abs = {a: float(np.max(np.abs(e[:, i]))) for i, a in enumerate(axes)}
            rmse_pos = float(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, axis=1))))
        else:
            rmse = dict.fromkeys(axes)
            max_abs = dict.fromkeys(axes)
            rmse_pos = None
        return {
            "controller": controller,
            "tracking_source": "estimate",
            "steps": self.steps,
            "rmse": rmse,
            "rmse_pos": rmse_pos,
            "max_abs_error": max_abs,
            "rotor_bound_violations": self.rotor_bound_violations,
            "state_bound_violations": self.state_bound_violations,
            "fallbacks": self.fallbacks,
            "solve_ms": _stats_ms(self.solve_ms),
            "overruns": self.overruns,
            "overrun_fraction": self.overruns / self.steps if self.steps else 0.0,
            "hover_steps": self.hover_steps,
            "skipped_ticks": self.skipped_ticks,
            "estimator_alarms": self.estimator_alarms,
            "frames_rx": self.frames_rx,
            "frames_tx": self.frames_tx,
            "setpoint_resends": self.setpoint_resends,
            "ignored_messages": self.ignored_messages,
            "send_errors": self.send_errors,
            "flight_start_vehicle_s": self.flight_start_vehicle_s,
        }


def _stamp(log_ns: int) -> dict[str, int]:
    return {"sec": int(log_ns // 1_000_000_000), "nsec": int(log_ns % 1_000_000_000)}


def _finite_list(values: Any) -> list:
    """Nested lists of floats with NaN/inf as None (JSON has no NaN, DESIGN.md §7)."""
    a = np.asarray(values, dtype=float)
    if np.isfinite(a).all():  # the usual case, ~30× faster than the element-wise walk below
        return a.tolist()
    if a.ndim == 0:
        v = float(a)
        return v if math.isfinite(v) else None  # type: ignore[return-value]
    return [_finite_list(row) for row in a]


def _pose_quaternions(states: np.ndarray) -> np.ndarray:
    """The attitude quaternions (N×4, wxyz) of N states (N×12) for the Foxglove poses."""
    return quaternions_wxyz_from_euler_zyx(states[:, [PHI, THETA, PSI]])


# Deferred records kept at most before they are written anyway (a flood between two flushes).
MAX_DEFERRED_RECORDS = 512
# The state bounds are written when they change and at least this often (log time), so a
# viewer that joins a flight late gets them too.
STATE_BOUNDS_REPEAT_NS = 1_000_000_000


class TickRecorder:
    """Writes the loop's exchanges and numerics to a ``flight_logs`` recorder.

    With ``defer`` each call only notes its arguments (log time included, taken by the caller
    when the event happens) and :meth:`flush` writes them, in call order: the lockstep loop
    flushes right after it has sent the setpoint, so building and encoding the records runs
    while the vehicle computes its step instead of before. The file gets the same
    records in the same order with the same log times; only the writer's publish (wall) times
    are later, by at most one period, so real time (where a replay releases the received frames
    at their publish times) records at once. At most ``MAX_DEFERRED_RECORDS`` wait.
    """

    def __init__(self, recorder: Any, defer: bool = False):
        self.recorder = recorder
        self.errors = 0
        self._deferred = DeferredWrites(defer, MAX_DEFERRED_RECORDS, self._count_error)
        self._note = self._deferred.note
        self._bounds: tuple[Any, Any, int] | None = None  # (lo, hi, log time) last written
        self._share_writing()

    @property
    def defer(self) -> bool:
        """Whether records wait for :meth:`flush` (the lockstep loop) or are written at once."""
        return self._deferred.enabled

    @defer.setter
    def defer(self, value: bool) -> None:
        self._deferred.enabled = bool(value)
        self._share_writing()

    def _share_writing(self) -> None:
        """A deferring loop also writes the file in its waits (:meth:`write_idle`): the
        recorder's writer thread then leaves it the recent records (``owner_delay_s``)."""
        self._guard(share_writing, self.recorder, self.defer)

    def write_idle(self) -> int:
        """Write a few queued records to the file now (the loop has nothing else to do); how
        many (0: none waiting, or a recorder that writes on its own)."""
        try:
            return write_while_idle(self.recorder)
        except Exception:  # the log must never stop the control loop
            self.errors += 1
            return 0

    @property
    def pending(self) -> int:
        """Deferred records not yet written."""
        return len(self._deferred)

    def flush(self) -> None:
        """Write the deferred records (a failing one is counted in ``errors``, the rest go on)."""
        self._deferred.flush()

    def _count_error(self, _exc: Exception) -> None:
        self.errors += 1

    @property
    def failure(self) -> str | None:
        """Why the recorder stopped writing (disk full, file deleted, ...), None while it works.

        ``FlightLogWriter.error``; a recorder without it (none, a test double) never fails."""
        try:
            error = getattr(self.recorder, "error", None)
        except Exception:  # asking must not stop the control loop either
            return None
        return None if error is None else str(error)

    def _guard(self, fn: Any, *args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except Exception:  # the log must never stop the control loop
            self.errors += 1

    def rx(self, data: bytes, messages: list[Any], log_ns: int) -> None:
        self._note(self._rx, data, messages, log_ns)

    def _rx(self, data: bytes, messages: list[Any], log_ns: int) -> None:
        if len(messages) == 1:
            m = messages[0]
            self._guard(self.recorder.write_mavlink, "rx", data, log_ns, m.to_dict(), m.name)
            return
        self._guard(self.recorder.write_mavlink, "rx", data, log_ns, None, None)
        for m in messages:
            self._guard(self.recorder.write_json, f"/mavlink/rx/{m.name}", m.to_dict(), log_ns)

    def tx(self, frame: bytes, msg: Any, log_ns: int) -> None:
        self._note(self._tx, frame, msg, log_ns)

    def _tx(self, frame: bytes, msg: Any, log_ns: int) -> None:
        decoded = msg.to_dict() if hasattr(msg, "to_dict") else None
        name = msg.get_type() if hasattr(msg, "get_type") else None
        if decoded is not None:
            decoded.pop("mavpackettype", None)
        self._guard(self.recorder.write_mavlink, "tx", frame, log_ns, decoded, name)

    def link_stats(self, counters: dict[str, int], log_ns: int) -> None:
        self._note(self._link_stats, counters, log_ns)

    def _link_stats(self, counters: dict[str, int], log_ns: int) -> None:
        self._guard(self.recorder.write_json, LINK_STATS, {"stamp": _stamp(log_ns), **counters}, log_ns)

    def log(self, level: str, message: str, log_ns: int) -> None:
        self._note(self._log, level, message, log_ns)

    def _log(self, level: str, message: str, log_ns: int) -> None:
        self._guard(self.recorder.write_log, level, message, "nmpc_offboard", log_ns)

    def step(self, log_ns: int, estimate: Estimate, ref: np.ndarray, result: ControlResult,
             dt_s: float, command: Any) -> None:
        """The tick's estimate, reference, prediction, state bounds and solver statistics (4-7
        records)."""
        self._note(self._step, log_ns, estimate, ref, result, dt_s, command)

    def _step(self, log_ns: int, estimate: Estimate, ref: np.ndarray, result: ControlResult,
              dt_s: float, command: Any) -> None:
        stamp = _stamp(log_ns)
        x = estimate.state
        p_diag = estimate.covariance_diagonal
        w = self.recorder.write_json
        self._guard(w, ESTIMATOR_STATE, {"stamp": stamp, "x": _finite_list(x),
                                         "P_diag": _finite_list(p_diag)}, log_ns)
        pred = result.predicted_states
        # The estimate's attitude and the predicted path's in one vectorised call.
        states = np.asarray(x if pred is None else np.vstack([x, pred]), dtype=float).reshape(-1, NX)
        quats = _pose_quaternions(states)
        self._guard(self.recorder.write_pose, ESTIMATOR_POSE, [float(x[X]), float(x[Y]), float(x[Z])],
                    quats[0].tolist(), FRAME_WORLD, log_ns)
        self._guard(w, NMPC_REFERENCE, {"stamp": stamp, "ref": _finite_list(ref)}, log_ns)
        if pred is not None:
            plan = result.omega_plan_rad_s
            omega_plan = plan if plan is not None else [list(map(float, result.omega_rad_s))]
            self._guard(w, NMPC_PREDICTION, {"stamp": stamp, "dt_s": dt_s, "x": _finite_list(pred),
                                             "omega_rad_s": _finite_list(omega_plan)}, log_ns)
            self._guard(self.recorder.write_poses, NMPC_PREDICTED_PATH, states[1:, [X, Y, Z]], quats[1:],
                        FRAME_WORLD, log_ns)
        bounds = getattr(result, "state_bounds", None)
        if bounds is not None:
            self._state_bounds(log_ns, *bounds)
        self._guard(w, NMPC_SOLVER_STATS, {"stamp": stamp, "status": result.status.value,
                                           "solve_ms": float(result.solve_ms),
                                           "iterations": int(result.iterations),
                                           "command": command.kind}, log_ns)

    def _state_bounds(self, log_ns: int, lo: np.ndarray, hi: np.ndarray) -> None:
        """``/nmpc/state_bounds`` when the controller's bounds are new (new arrays, see
        :attr:`ControlResult.state_bounds`) or STATE_BOUNDS_REPEAT_NS after the last."""
        last = self._bounds
        if last is not None and lo is last[0] and hi is last[1] and log_ns - last[2] < STATE_BOUNDS_REPEAT_NS:
            return
        self._bounds = (lo, hi, log_ns)
        self._guard(self.recorder.write_json, NMPC_STATE_BOUNDS,
                    {"stamp": _stamp(log_ns), "lo": _finite_list(lo), "hi": _finite_list(hi)}, log_ns)
