"""Channel names and payload conventions of the flight logs (DESIGN.md §7).

Producers (the controller, the bridge, the SITL stub) import these constants rather than
spelling topics themselves, and readers (``flight-log plot``, replay) rely on the payloads below.
Every JSON payload carries ``"stamp": {"sec": int, "nsec": int}`` (the message's log time; the
recorder adds it when missing). NaN and infinity are written as ``null``. Positions are in the
paper's ENU world frame (x east, y north, z up), angles in rad, rotor speeds in rad/s.

Raw MAVLink
    ``/mavlink/rx``, ``/mavlink/tx`` (message encoding ``mavlink``, no schema): the exact bytes of
    one UDP datagram each, ``rx`` = received by the logging process, ``tx`` = sent by it.
Decoded MAVLink
    ``/mavlink/rx/<MSG>``, ``/mavlink/tx/<MSG>`` (``json``, schema ``mavlink.<MSG>`` derived from
    the field types): pymavlink's ``msg.to_dict()`` plus ``stamp``. Setpoints therefore appear on
    e.g. ``/mavlink/tx/HIL_ACTUATOR_CONTROLS`` (``controls[i-1] = Ω_i/Ω_max``),
    ``/mavlink/tx/SET_ATTITUDE_TARGET`` and ``/mavlink/tx/SET_ACTUATOR_CONTROL_TARGET``.
``/estimator/state`` (controller)
    ``{"stamp", "x": [12 floats, state order (5a)], "P_diag": [12 floats]}``.
``/estimator/pose`` (controller)
    ``foxglove.PoseInFrame`` of the estimate, frame :data:`FRAME_WORLD`.
``/nmpc/reference`` (controller)
    ``{"stamp", "ref": [[x_m, y_m, z_m, psi_rad], ...]}`` over the horizon, ``ref[0]`` = now.
``/nmpc/prediction`` (controller)
    ``{"stamp", "dt_s", "x": [[12 floats] × (H_p+1)], "omega_rad_s": [[4 floats] × H_p]}``.
``/nmpc/predicted_path`` (controller)
    ``foxglove.PosesInFrame`` of the predicted positions, frame :data:`FRAME_WORLD`.
``/nmpc/solver_stats`` (controller)
    ``{"stamp", "status": str, "solve_ms": float, "iterations": int}``.
``/nmpc/state_bounds`` (controller)
    ``{"stamp", "lo": [[12 floats] × H_p], "hi": [[12 floats] × H_p]}``: the bounds on the
    predicted states X_1..X_H the NMPC is posed with (interval-tightened when set), ``null``
    where a side is free; written at the first step, when they change and once a second.
``/sim/ground_truth`` (stub)
    ``{"stamp", "x": [12 floats, order (5a)], "omega_rad_s": [4 floats], "mode": str, ...}``.
``/sim/pose`` (stub)
    ``foxglove.PoseInFrame`` of the true pose, frame :data:`FRAME_WORLD`.
``/log``
    ``foxglove.Log`` lines.

Metadata record ``run``: ``role``, ``pid``, ``hostname``, ``start_time`` (ISO 8601 UTC),
``start_time_ns``, the versions of python/numpy/casadi/pymavlink/mcap/zstandard/flight_logs, plus
the producer's keys (non-string values JSON-encoded). ``omega_max_rad_s`` there (a number or a list
of 4) lets ``flight-log plot`` scale normalised rotor commands to rad/s.
"""

from __future__ import annotations

MAVLINK_RX = "/mavlink/rx"
MAVLINK_TX = "/mavlink/tx"
MAVLINK_ENCODING = "mavlink"
DIRECTIONS = ("rx", "tx")

ESTIMATOR_STATE = "/estimator/state"
ESTIMATOR_POSE = "/estimator/pose"
NMPC_REFERENCE = "/nmpc/reference"
NMPC_PREDICTION = "/nmpc/prediction"
NMPC_PREDICTED_PATH = "/nmpc/predicted_path"
NMPC_SOLVER_STATS = "/nmpc/solver_stats"
NMPC_STATE_BOUNDS = "/nmpc/state_bounds"
SIM_GROUND_TRUTH = "/sim/ground_truth"
SIM_POSE = "/sim/pose"
LOG = "/log"
LINK_STATS = "/link/stats"  # controller, once a second: rejected frames, ignored messages

FRAME_WORLD = "world"
RUN_METADATA = "run"
ROLE_CONTROLLER = "controller"
ROLE_STUB = "stub"

# The paper's state order (5a): z comes before x and y.
STATE_FIELDS = ("phi", "dphi", "theta", "dtheta", "psi", "dpsi", "z", "dz", "x", "dx", "y", "dy")
STATE_INDEX = {name: i for i, name in enumerate(STATE_FIELDS)}
STATE_SIZE = len(STATE_FIELDS)

# Setpoint messages of DESIGN.md §6, as decoded topics of the controller's log.
SETPOINT_MESSAGES = ("HIL_ACTUATOR_CONTROLS", "SET_ATTITUDE_TARGET", "SET_ACTUATOR_CONTROL_TARGET")


def mavlink_topic(direction: str) -> str:
    """Topic of the raw frames for ``direction`` ("rx" or "tx")."""
    return f"/mavlink/{direction}"


def mavlink_decoded_topic(direction: str, msg_name: str) -> str:
    """Topic of the decoded JSON of ``msg_name`` (e.g. "HEARTBEAT") for ``direction``."""
    return f"/mavlink/{direction}/{msg_name}"
