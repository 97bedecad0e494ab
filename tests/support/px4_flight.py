"""Flights on PX4 SIH scored on the simulator's true state, in the mission's own frame.

A flight on PX4 is judged by what the vehicle did, not by what an estimator believed: SIH's
HIL_STATE_QUATERNION (the display link, 19410+I) is the true state. Its ``time_usec`` is 0 on
this build, so :class:`TruthRecorder` stamps every sample with the host's wall clock
(``time.time_ns()``) as it arrives, in a background thread, for the whole flight. Whoever flies
(``nmpc-offboard`` as a child process, or PX4's own position control,
:mod:`tests.support.px4_position`) reports the same few marks (:class:`FlightMarks`): the wall
time at which mission time t = 0 began, how long the take-off climb before the mission proper
lasted, and the start frame it placed the mission in.

The truth has its own local frame (about SIH's position at the first sample), which is not
PX4's EKF frame (another origin, a height offset of a few tenths of a metre): the frame a
controller reports cannot be used on the truth. :func:`truth_start_frame` therefore takes the
start frame from the truth itself at flight start, as the controller took its own from its
estimate at that moment (position, heading; :class:`nmpc_offboard.placement.StartFrame`), and
:func:`tracking_errors` maps the truth into the mission frame and compares it with the same
:class:`~nmpc_offboard.reference.Reference` the flight flew (:func:`mission_reference`: the
built-in mission behind a take-off of the reported length). The reported frame still gives one
check: its heading against the truth's.

:func:`fly_nmpc_offboard` is the whole chain for a flight test:

    with Px4Sitl() as px4:
        outcome = fly_nmpc_offboard(px4, ["--arm", "--params", PARAMS, "--trajectory", "hover"],
                                    timeout_s=60.0)
    assert outcome.require_errors().after_takeoff.rmse_pos_m < 0.3, outcome.describe()
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from nmpc_offboard.frames import wrap_to_pi
from nmpc_offboard.model import NX, PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.placement import StartFrame, with_takeoff
from nmpc_offboard.reference import Reference, load_reference_csv, reference_from_name
from tests.support.processes import REPO_ROOT, child_env, end_process
from tests.support.px4_sitl import HOST, GeodeticOrigin, Px4Sitl, truth_state

NS_PER_S = 1_000_000_000
# The truth at flight start is interpolated between samples (25 Hz: 40 ms apart); a first sample
# later than this after the start means the recorder missed the start.
START_COVER_S = 0.2
# The summary fields a flight must report to be scored (``nmpc-offboard --json`` and
# :mod:`tests.support.px4_position` write them).
MARK_FIELDS = ("flight_start_wall_ns", "takeoff_s", "start_frame", "reference")


class FlightScoreError(ValueError):
    """A flight cannot be scored: a missing or malformed summary field, no truth at the start."""


# ---- what a flight reports -----------------------------------------------------------------

@dataclass(frozen=True)
class FlightMarks:
    """The marks a flight's summary carries for scoring.

    Attributes
    ----------
    flight_start_wall_ns : host wall clock (``time.time_ns()``) when mission time t = 0 began.
    takeoff_s : the climb before the mission proper (s; 0 when the mission starts on the ground).
    start_frame : the frame the flight placed the mission in, in the autopilot's local ENU frame
        (its estimate, not the truth's frame).
    reference : the name of the reference the flight flew (as it reports it).
    """

    flight_start_wall_ns: int
    takeoff_s: float
    start_frame: StartFrame
    reference: str

    @classmethod
    def from_summary(cls, summary: Mapping[str, Any] | None) -> FlightMarks:
        """The marks of a ``--json`` summary; :class:`FlightScoreError` naming what is missing."""
        if not isinstance(summary, Mapping):
            raise FlightScoreError(f"no flight summary to score (got {type(summary).__name__})")
        missing = [k for k in MARK_FIELDS if summary.get(k) is None]
        if missing:
            raise FlightScoreError(
                f"the flight summary lacks {', '.join(missing)} (needed to score it on the truth: "
                f"{', '.join(MARK_FIELDS)}); it has {', '.join(sorted(summary)) or 'nothing'}")
        frame = summary["start_frame"]
        try:
            start = StartFrame(tuple(frame["origin_enu_m"]), float(frame["heading_rad"]))
            start_ns, takeoff_s = int(summary["flight_start_wall_ns"]), float(summary["takeoff_s"])
        except (KeyError, TypeError, ValueError) as exc:
            raise FlightScoreError(f"malformed flight marks {({k: summary[k] for k in MARK_FIELDS})!r}: "
                                   f"{exc}") from None
        if not (math.isfinite(takeoff_s) and takeoff_s >= 0.0):
            raise FlightScoreError(f"takeoff_s {takeoff_s!r}: expected a finite number >= 0 (s)")
        return cls(start_ns, takeoff_s, start, str(summary["reference"]))

    def as_summary(self) -> dict[str, Any]:
        """The marks as summary fields (the inverse of :meth:`from_summary`)."""
        return {"flight_start_wall_ns": self.flight_start_wall_ns, "takeoff_s": self.takeoff_s,
                "start_frame": {"origin_enu_m": list(self.start_frame.origin_enu_m),
                                "heading_rad": self.start_frame.heading_rad},
                "reference": self.reference}


def mission_reference(trajectory: str | Reference, takeoff_s: float) -> Reference:
    """The reference a flight flew, in the mission frame: the built-in ``trajectory`` (a name of
    :data:`nmpc_offboard.reference.REFERENCE_NAMES`, or a Reference) behind the take-off of
    :func:`~nmpc_offboard.placement.with_takeoff` lasting ``takeoff_s``.

    The flight reports the climb's length, not its speed: the climb is rebuilt with the speed
    that gives that length (the default one when it matches), so both sides score against the
    same profile. A take-off reported for a mission that starts on the ground is an error.
    """
    base = reference_from_name(trajectory) if isinstance(trajectory, str) else trajectory
    if takeoff_s == 0.0:
        return base
    mission = with_takeoff(base)
    if abs((mission.duration_s - base.duration_s) - takeoff_s) > 1e-6:
        first = base.sample([0.0])[0]
        distance_m = float(np.linalg.norm(first[:3]))
        mission = with_takeoff(base, climb_speed_m_s=max(distance_m, 1e-9) / takeoff_s,
                               min_duration_s=takeoff_s)
    if abs((mission.duration_s - base.duration_s) - takeoff_s) > 1e-6:
        raise FlightScoreError(f"takeoff_s {takeoff_s:g} reported, but {base.name!r} starts on the "
                               "ground and takes no climb before it")
    return mission


# ---- the truth ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class TruthTrace:
    """True states with their arrival times: ``wall_ns`` (N,) int, ``states`` (N, 12) (5a)."""

    wall_ns: np.ndarray
    states: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.wall_ns, dtype=np.int64).reshape(-1)
        x = np.asarray(self.states, dtype=float).reshape(t.size, NX)
        if t.size > 1 and np.any(np.diff(t) < 0):
            raise ValueError("truth samples must be in arrival order")
        object.__setattr__(self, "wall_ns", t)
        object.__setattr__(self, "states", x)

    def __len__(self) -> int:
        return int(self.wall_ns.size)

    def at(self, wall_ns: int, columns: Sequence[int]) -> np.ndarray:
        """``columns`` of the state at ``wall_ns``, linear between the neighbouring samples."""
        return self.sample(np.array([wall_ns], dtype=np.int64), columns)[0]

    def sample(self, wall_ns: np.ndarray, columns: Sequence[int]) -> np.ndarray:
        """(N, len(columns)) of the state at the times ``wall_ns`` (held beyond the ends)."""
        t0 = int(self.wall_ns[0])
        t = (self.wall_ns - t0).astype(float)
        tq = (np.asarray(wall_ns, dtype=np.int64) - t0).astype(float)
        return np.column_stack([np.interp(tq, t, self.states[:, c]) for c in columns])


class TruthRecorder:
    """SIH's ground truth recorded in a background thread for as long as it runs.

    Binds ``HOST:port`` (PX4's display link, ``Px4Ports.display_listen``) at construction, so no
    sample is lost between start-up and the flight. Each HIL_STATE_QUATERNION is stamped with
    ``time.time_ns()`` right after its datagram is read (one datagram at a time: the link also
    carries HIL_ACTUATOR_CONTROLS at 124 Hz, and a stamp per batch would smear the times),
    positions relative to the first sample's point (:class:`GeodeticOrigin`), heading unwrapped
    sample to sample. A context manager: the thread and the socket end on exit.
    """

    def __init__(self, port: int, origin: GeodeticOrigin | None = None):
        self.origin = origin
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((HOST, port))
        self._sock.settimeout(0.1)  # how fast stop() is heard
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self._lock = threading.Lock()
        self._stamps: list[int] = []
        self._states: list[np.ndarray] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"truth-{port}", daemon=True)

    def __enter__(self) -> TruthRecorder:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> TruthTrace:
        """End the thread (bounded) and close the socket; the samples so far."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._sock.close()
        return self.trace()

    def trace(self) -> TruthTrace:
        """A snapshot of the samples so far (the recorder keeps running)."""
        with self._lock:
            stamps, states = list(self._stamps), list(self._states)
        return TruthTrace(np.array(stamps, dtype=np.int64), np.array(states).reshape(-1, NX))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(65535)
            except TimeoutError:
                continue
            except OSError:  # closed under us
                return
            stamp = time.time_ns()
            for m in self._mav.parse_buffer(data) or []:
                if m.get_type() == "HIL_STATE_QUATERNION":
                    self._add(stamp, m)

    def _add(self, stamp_ns: int, msg: Any) -> None:
        if self.origin is None:
            self.origin = GeodeticOrigin.of(msg)
        yaw_ref = self._states[-1][PSI] if self._states else 0.0
        state = truth_state(msg, self.origin, yaw_ref)
        with self._lock:
            self._stamps.append(stamp_ns)
            self._states.append(state)


# ---- scoring -----------------------------------------------------------------------------------

def truth_start_frame(truth: TruthTrace, start_wall_ns: int) -> StartFrame:
    """The start frame of the truth at ``start_wall_ns``: where the vehicle truly stood and
    faced when the flight began (the mission's origin and x axis)."""
    if len(truth) == 0:
        raise FlightScoreError("no ground truth was recorded")
    first_s = (int(truth.wall_ns[0]) - start_wall_ns) / NS_PER_S
    last_s = (int(truth.wall_ns[-1]) - start_wall_ns) / NS_PER_S
    if first_s > START_COVER_S or last_s < -START_COVER_S:
        raise FlightScoreError(f"the ground truth covers {first_s:+.2f} .. {last_s:+.2f} s around the "
                               "flight start: the start itself is not in it")
    x, y, z, psi = truth.at(start_wall_ns, (X, Y, Z, PSI))
    return StartFrame((x, y, z), psi)


@dataclass(frozen=True)
class ErrorStats:
    """True-state tracking error over one time window (mission frame).

    Attributes
    ----------
    samples : truth samples in the window; ``duration_s`` mission time they span.
    rmse_pos_m : RMSE of the 3-D position error (m); ``rmse_x_m``, ``rmse_y_m``, ``rmse_z_m`` per
        axis of the mission frame (x along the initial heading, z up).
    rmse_psi_rad : RMSE of the heading error, taken modulo 2π.
    max_error_m : the largest 3-D position error.
    max_tilt_rad : the largest |roll| or |pitch| (the definition of the simulations' summaries).
    max_gap_s : the longest wait between truth samples (25 Hz nominal): a large one means the
        figures rest on little.
    """

    samples: int
    duration_s: float
    rmse_pos_m: float
    rmse_x_m: float
    rmse_y_m: float
    rmse_z_m: float
    rmse_psi_rad: float
    max_error_m: float
    max_tilt_rad: float
    max_gap_s: float

    @classmethod
    def of(cls, t_s: np.ndarray, error: np.ndarray, tilt_rad: np.ndarray) -> ErrorStats:
        """Statistics of errors (N, 4: x, y, z, ψ) at mission times ``t_s`` (NaN when N = 0)."""
        if t_s.size == 0:
            return cls(0, 0.0, *([math.nan] * 8))
        rms = np.sqrt(np.mean(error**2, axis=0))
        norm = np.linalg.norm(error[:, :3], axis=1)
        gap = float(np.max(np.diff(t_s))) if t_s.size > 1 else 0.0
        return cls(int(t_s.size), float(t_s[-1] - t_s[0]), float(np.sqrt(np.mean(norm**2))),
                   float(rms[0]), float(rms[1]), float(rms[2]), float(rms[3]), float(np.max(norm)),
                   float(np.max(tilt_rad)), gap)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN as None)."""
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class TrackingErrors:
    """A flight's true-state tracking error.

    Attributes
    ----------
    after_takeoff : over ``takeoff_s ≤ t ≤ end_s`` (the mission proper); ``total`` over
        ``0 ≤ t ≤ end_s``, climb included.
    truth_start : the truth's start frame (its own local frame).
    heading_offset_rad : the flight's reported start heading minus the truth's (wrapped): how
        wrongly the mission was turned.
    takeoff_s, end_s : the windows' bounds in mission time.
    t_s, error, tilt_rad : per sample in ``0 ≤ t ≤ end_s``: mission time, error (x, y, z, ψ of
        the mission frame) and tilt, for :meth:`between`.
    """

    after_takeoff: ErrorStats
    total: ErrorStats
    truth_start: StartFrame
    heading_offset_rad: float
    takeoff_s: float
    end_s: float
    t_s: np.ndarray = field(repr=False)
    error: np.ndarray = field(repr=False)
    tilt_rad: np.ndarray = field(repr=False)

    def between(self, t_from_s: float, t_to_s: float = math.inf) -> ErrorStats:
        """The statistics over ``t_from_s ≤ t ≤ t_to_s`` (mission time), e.g. once settled."""
        inside = (self.t_s >= t_from_s) & (self.t_s <= t_to_s)
        return ErrorStats.of(self.t_s[inside], self.error[inside], self.tilt_rad[inside])

    def as_dict(self) -> dict[str, Any]:
        return {"after_takeoff": self.after_takeoff.as_dict(), "total": self.total.as_dict(),
                "truth_start": {"origin_m": list(self.truth_start.origin_enu_m),
                                "heading_rad": self.truth_start.heading_rad},
                "heading_offset_rad": self.heading_offset_rad, "takeoff_s": self.takeoff_s,
                "end_s": self.end_s}


def tracking_errors(truth: TruthTrace, mission: Reference, marks: FlightMarks, speed_factor: float = 1.0,
                    end_s: float | None = None) -> TrackingErrors:
    """The true-state error of a flight against ``mission`` (mission frame, take-off included).

    Truth sample times become mission times as ``(wall_ns − flight_start_wall_ns) · speed_factor``
    (PX4_SIM_SPEED_FACTOR: simulated seconds per wall second, held only while the host keeps
    up). The windows end at ``end_s`` (default: the mission's end; give the time actually flown
    when a flight ended early).
    """
    start = truth_start_frame(truth, marks.flight_start_wall_ns)
    end = mission.duration_s if end_s is None else float(end_s)
    t = (truth.wall_ns - marks.flight_start_wall_ns).astype(float) / NS_PER_S * float(speed_factor)
    inside = (t >= 0.0) & (t <= end)
    t, states = t[inside], truth.states[inside]
    rows = start.to_mission(states[:, [X, Y, Z, PSI]])
    error = rows - mission.sample(t)
    error[:, 3] = wrap_to_pi(error[:, 3])  # heading error modulo 2π (erratum 9)
    tilt = np.max(np.abs(states[:, [PHI, THETA]]), axis=1) if t.size else np.zeros(0)
    after = t >= marks.takeoff_s
    return TrackingErrors(
        after_takeoff=ErrorStats.of(t[after], error[after], tilt[after]),
        total=ErrorStats.of(t, error, tilt),
        truth_start=start,
        heading_offset_rad=wrap_to_pi(marks.start_frame.heading_rad - start.heading_rad),
        takeoff_s=marks.takeoff_s, end_s=end, t_s=t, error=error, tilt_rad=tilt)


def estimator_error(truth: TruthTrace, estimate: TruthTrace, marks: FlightMarks, t_from_s: float = 0.0,
                    t_to_s: float = math.inf) -> ErrorStats:
    """How far the autopilot's estimate was from the truth, both in their own start frames
    (so the estimator's offset at the start is not counted, its drift after it is), at the
    truth's times ``t_from_s ≤ t ≤ t_to_s`` (mission time): the part of a controller's true
    error that no controller flying on that estimate can remove."""
    start_truth = truth_start_frame(truth, marks.flight_start_wall_ns)
    start_estimate = truth_start_frame(estimate, marks.flight_start_wall_ns)
    t = (truth.wall_ns - marks.flight_start_wall_ns).astype(float) / NS_PER_S
    inside = (t >= t_from_s) & (t <= t_to_s) & (truth.wall_ns <= estimate.wall_ns[-1])
    columns = (X, Y, Z, PSI)
    believed = start_estimate.to_mission(estimate.sample(truth.wall_ns[inside], columns))
    error = believed - start_truth.to_mission(truth.states[inside][:, columns])
    error[:, 3] = wrap_to_pi(error[:, 3])
    tilt = np.max(np.abs(truth.states[inside][:, [PHI, THETA]]), axis=1)
    return ErrorStats.of(t[inside], error, tilt)


def score_flight(summary: Mapping[str, Any] | None, truth: TruthTrace, trajectory: str | Reference,
                 speed_factor: float = 1.0) -> TrackingErrors:
    """:func:`tracking_errors` of a flight from its summary (any flyer's: :data:`MARK_FIELDS`,
    and ``sim_s``, the mission time flown, which ends the windows when it is shorter than the
    mission); :class:`FlightScoreError` when it cannot be scored."""
    marks = FlightMarks.from_summary(summary)
    mission = mission_reference(trajectory, marks.takeoff_s)
    assert summary is not None
    flown = summary.get("sim_s")
    end = None
    if isinstance(flown, (int, float)) and math.isfinite(flown) and flown < mission.duration_s:
        end = float(flown)
    return tracking_errors(truth, mission, marks, speed_factor, end)


# ---- one flight of nmpc-offboard ----------------------------------------------------------------

@dataclass
class FlightOutcome:
    """How one flight on PX4 went, whoever flew it.

    Attributes
    ----------
    summary : the flyer's summary (``nmpc-offboard --json``'s object; None when it printed none).
    rc : the flyer's exit code (None: it had to be ended after the timeout).
    stderr : the flyer's stderr (the whole of it).
    truth : the ground truth recorded during the flight.
    errors : the true-state tracking error, or None with ``problem`` saying why it could not be
        computed.
    wall_s : host time the flight took; ``console`` PX4's console at its end.
    estimate, estimate_errors : the autopilot's own estimate (its local frame) and the same
        scoring on it, when the flyer recorded it (PX4's position control does): what the
        controller believed it flew.
    estimator : the estimate against the truth after take-off (:func:`estimator_error`): the
        estimator's share of ``errors``.
    """

    summary: dict[str, Any] | None
    rc: int | None
    stderr: str
    truth: TruthTrace
    errors: TrackingErrors | None
    problem: str | None = None
    wall_s: float = math.nan
    console: str = field(default="", repr=False)
    estimate: TruthTrace | None = field(default=None, repr=False)
    estimate_errors: TrackingErrors | None = None
    estimator: ErrorStats | None = None

    @property
    def exit_reason(self) -> str:
        """The flyer's own exit reason, or what went wrong around it."""
        if self.summary is not None and self.summary.get("exit_reason"):
            return str(self.summary["exit_reason"])
        return "timeout" if self.rc is None else f"no summary (exit code {self.rc})"

    def describe(self, lines: int = 15) -> str:
        """A failure message: exit reason, the problem, the ends of stderr and PX4's console."""
        message = (self.summary or {}).get("message", "")
        tail = "\n".join(self.stderr.splitlines()[-lines:])
        console = "\n".join(self.console.splitlines()[-lines:])
        return (f"exit {self.rc}, {self.exit_reason}: {message}; scoring: {self.problem or 'ok'}; "
                f"{len(self.truth)} truth samples\n--- stderr ---\n{tail}\n--- PX4 console ---\n{console}")

    def require_errors(self) -> TrackingErrors:
        """The tracking errors, or an AssertionError with :meth:`describe` (for tests)."""
        if self.errors is None:
            raise AssertionError(self.describe())
        return self.errors


def option_value(args: Sequence[str], name: str) -> str | None:
    """The value of ``--name VALUE`` or ``--name=VALUE`` in a command line (None: absent)."""
    for i, a in enumerate(args):
        if a == name and i + 1 < len(args):
            return args[i + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return None


def trajectory_of(args: Sequence[str]) -> str | Reference:
    """The mission of an ``nmpc-offboard`` command line: its ``--reference FILE.csv``, its
    ``--trajectory NAME``, or the default (paper)."""
    csv_path = option_value(args, "--reference")
    if csv_path is not None:
        return load_reference_csv(REPO_ROOT / csv_path)
    return option_value(args, "--trajectory") or "paper"


def nmpc_offboard_command(port: int, args: Sequence[str]) -> list[str]:
    """``python -m nmpc_offboard --udp 127.0.0.1:PORT ARGS --json --quiet`` (this checkout's
    code through :func:`child_env`, not whatever ``nmpc-offboard`` is on the PATH)."""
    extra = [a for a in ("--json", "--quiet") if a not in args]
    return [sys.executable, "-m", "nmpc_offboard", "--udp", f"{HOST}:{port}", *args, *extra]


def last_json_line(stdout: str) -> dict[str, Any] | None:
    """The JSON object ``--json`` prints (its last non-empty line), or None."""
    for line in reversed(stdout.splitlines()):
        if line.strip():
            with contextlib.suppress(ValueError):
                value = json.loads(line)
                return value if isinstance(value, dict) else None
            return None
    return None


def fly_nmpc_offboard(px4: Px4Sitl, args: Sequence[str], timeout_s: float,
                      trajectory: str | Reference | None = None, speed_factor: float = 1.0) -> FlightOutcome:
    """Fly ``nmpc-offboard ARGS`` against ``px4`` (booted, not yet flown) and score it on the truth.

    Waits until PX4 accepts arming (:meth:`Px4Sitl.wait_ready`), hands PX4's offboard port to
    the controller (:meth:`Px4Sitl.release_link`), records the
    truth for the whole run, and ends the controller after ``timeout_s`` (SIGTERM, so it hands
    the vehicle back and prints its summary; SIGKILL 10 s later). ``trajectory`` defaults to the
    ``--trajectory`` in ``args``; ``speed_factor`` is PX4_SIM_SPEED_FACTOR, if PX4 was started
    with one (mission time = wall time × factor). Raises only when PX4 never gets ready
    (AssertionError); a flight that went wrong is an outcome that says what happened (``rc``,
    ``exit_reason``, ``problem``).
    """
    px4.wait_ready()  # the controller arms as soon as it hears PX4: not before it can
    port = px4.release_link()
    mission = trajectory if trajectory is not None else trajectory_of(args)
    started = time.monotonic()
    with TruthRecorder(px4.ports.display_listen) as recorder:
        proc = subprocess.Popen(nmpc_offboard_command(port, args), cwd=REPO_ROOT, env=child_env(),
                                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            stdout, stderr = proc.communicate(timeout=timeout_s)
            rc: int | None = proc.returncode
        except subprocess.TimeoutExpired:
            stdout, stderr = end_process(proc)
            rc = None
        finally:
            if proc.poll() is None:
                end_process(proc)
        truth = recorder.stop()
    summary = last_json_line(stdout)
    return finish_outcome(summary, rc, stderr, truth, mission, speed_factor,
                          time.monotonic() - started, px4.console())


def finish_outcome(summary: dict[str, Any] | None, rc: int | None, stderr: str, truth: TruthTrace,
                   trajectory: str | Reference, speed_factor: float, wall_s: float,
                   console: str = "", estimate: TruthTrace | None = None) -> FlightOutcome:
    """A :class:`FlightOutcome` scored by :func:`score_flight` (the problem recorded, not raised);
    ``estimate``, when given, is scored the same way."""
    errors, problem, estimate_errors = None, None, None
    try:
        errors = score_flight(summary, truth, trajectory, speed_factor)
    except FlightScoreError as exc:
        problem = str(exc)
    estimator = None
    if estimate is not None and errors is not None and len(estimate) > 0:
        with contextlib.suppress(FlightScoreError):
            estimate_errors = score_flight(summary, estimate, trajectory, speed_factor)
            estimator = estimator_error(truth, estimate, FlightMarks.from_summary(summary),
                                        errors.takeoff_s, errors.end_s)
    return FlightOutcome(summary, rc, stderr, truth, errors, problem, wall_s, console, estimate,
                         estimate_errors, estimator)


__all__ = ["MARK_FIELDS", "ErrorStats", "FlightMarks", "FlightOutcome", "FlightScoreError",
           "TrackingErrors", "TruthRecorder", "TruthTrace", "estimator_error", "finish_outcome",
           "fly_nmpc_offboard", "mission_reference", "score_flight", "tracking_errors", "truth_start_frame"]
