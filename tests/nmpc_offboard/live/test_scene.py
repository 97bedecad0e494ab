"""nmpc_offboard.live: the scene's geometry and colours from the controller's records, its SDK
messages, and the committed Foxglove layout."""

from __future__ import annotations

import json
import math
import time

import foxglove
import numpy as np
import pytest

from flight_logs import topics
from flight_logs.live import LiveView
from nmpc_offboard.frames import rotation_from_euler_zyx
from nmpc_offboard.live.layout import layout_text, layout_topics
from nmpc_offboard.live.publish import SCENE_TOPIC, VehicleScene, scene_update
from nmpc_offboard.live.scene import (
    ON_BOUND_RGBA,
    PREDICTION_RGBA,
    SceneInputs,
    describe,
    on_bound,
    share_rgba,
    tilt_outline,
)
from nmpc_offboard.model import PHI, THETA, X, Z, hover_state
from nmpc_offboard.params import VehicleParams
from tests.support.foxglove_client import connect_when_up
from tests.support.processes import REPO_ROOT

P = VehicleParams(omega_max_rad_s=(400.0, 400.0, 400.0, 200.0))


def _bounds(h: int, tilt_rad: float, z_floor_m: float | None = None) -> tuple[list, list]:
    lo = [[None] * 12 for _ in range(h)]
    hi = [[None] * 12 for _ in range(h)]
    for row_lo, row_hi in zip(lo, hi, strict=True):
        row_lo[PHI], row_hi[PHI] = -tilt_rad, tilt_rad
        row_lo[THETA], row_hi[THETA] = -tilt_rad, tilt_rad
        row_lo[Z] = z_floor_m
    return lo, hi


def _by_id(entities) -> dict:
    return {e.id: e for e in entities}


def test_rotor_colours_run_blue_green_red_with_the_share_of_omega_max():
    assert share_rgba(0.0) == (0.0, 0.0, 1.0, 1.0)
    assert share_rgba(0.5) == (0.0, 1.0, 0.0, 1.0)
    assert share_rgba(1.0) == share_rgba(1.7) == (1.0, 0.0, 0.0, 1.0)
    assert share_rgba(math.nan)[:3] == (0.5, 0.5, 0.5)


def test_the_rotors_sit_at_the_arm_tips_of_the_plus_layout_coloured_by_their_own_limit():
    yaw = math.pi / 2  # facing north: rotor 1 (front) is then north of the centre
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    inputs = SceneInputs(pose=([1.0, 2.0, 3.0], q), omega_rad_s=[200.0, 200.0, 200.0, 200.0])
    vehicle = _by_id(describe(inputs, P))["vehicle"]
    rotors = [s for s in vehicle.solids if s.shape == "cylinder"]
    centres = np.array([d.centre_m for d in rotors])
    arm = P.arm_length_m
    expected = [[1.0, 2.0 + arm, 3.0], [1.0 - arm, 2.0, 3.0], [1.0, 2.0 - arm, 3.0], [1.0 + arm, 2.0, 3.0]]
    assert np.allclose(centres, expected)
    assert [d.rgba for d in rotors] == [share_rgba(0.5)] * 3 + [share_rgba(1.0)]  # rotor 4: 200 of 200
    assert [t.text for t in vehicle.labels] == ["Ω1 50%", "Ω2 50%", "Ω3 50%", "Ω4 100%"]


def test_the_predicted_path_is_the_predicted_positions_red_where_a_state_is_on_its_bound():
    h = 4
    pred = np.tile(hover_state((0.0, 0.0, 1.0)), (h + 1, 1))
    pred[:, X] = np.arange(h + 1)
    pred[2, PHI] = 0.5  # on the tilt bound at X_2
    inputs = SceneInputs(pose=([0.0, 0.0, 1.0], (1.0, 0.0, 0.0, 0.0)), predicted=pred.tolist(),
                         bounds=_bounds(h, 0.5))
    path = _by_id(describe(inputs, P))["prediction"].lines[0]
    assert [p[0] for p in path.points_m] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert all(p[2] == 1.0 for p in path.points_m)
    assert path.point_rgba == (PREDICTION_RGBA, PREDICTION_RGBA, ON_BOUND_RGBA, PREDICTION_RGBA,
                               PREDICTION_RGBA)


def test_on_bound_ignores_free_sides_and_is_relative_to_the_range():
    inf = np.inf
    lo, hi = np.array([[-0.5, -inf]]), np.array([[0.5, inf]])
    assert not on_bound(np.array([[0.0, 5.0]]), lo, hi)[0]  # a free side never touches
    assert on_bound(np.array([[0.4999, 0.0]]), lo, hi)[0] and not on_bound(np.array([[0.49, 0.0]]), lo, hi)[0]
    assert on_bound(np.array([[0.0, -3.0]]), np.array([[-inf, -2.0]]), np.array([[inf, inf]]))[0]  # beyond


def test_the_tilt_outline_is_where_the_thrust_axis_points_at_the_box_corners():
    tilt = 0.5
    outline = np.array(tilt_outline(_bounds(1, tilt)[0][0], _bounds(1, tilt)[1][0], [0, 0, 0], 0.3, 1.0))
    assert len(outline) == 24 and np.allclose(np.linalg.norm(outline, axis=1), 1.0)
    corner = rotation_from_euler_zyx(-tilt, -tilt, 0.3)[:, 2]
    assert np.allclose(outline[0], corner)
    assert tilt_outline([None] * 12, [None] * 12, [0, 0, 0], 0.0, 1.0) == ()


def test_a_floor_is_drawn_as_a_box_from_it_upwards_and_free_positions_as_none():
    inputs = SceneInputs(pose=([0.0, 0.0, 1.0], (1.0, 0.0, 0.0, 0.0)),
                         predicted=np.tile(hover_state((0.0, 0.0, 1.0)), (3, 1)).tolist(),
                         bounds=_bounds(2, 0.5, z_floor_m=0.2))
    box = _by_id(describe(inputs, P))["bounds"].solids[0]
    assert box.centre_m[2] - box.size_m[2] / 2 == pytest.approx(0.2)
    inputs.bounds = _bounds(2, 0.5)
    assert _by_id(describe(inputs, P))["bounds"].solids == ()


def _pose_payload(x: float, y: float, z: float) -> dict:
    return {"timestamp": {"sec": 0, "nsec": 0}, "frame_id": "world",
            "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}


def _record(payload: dict) -> bytes:
    return json.dumps(payload).encode()


class _Clock:
    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


def test_the_scene_decodes_the_latest_records_of_a_step_and_publishes_at_most_every_period():
    ctx = foxglove.Context()
    clock = _Clock()
    scene = VehicleScene(P, period_s=0.05, clock=clock)
    scene.start(ctx)
    pred = np.tile(hover_state((1.0, 2.0, 3.0)), (3, 1))
    scene.observe(topics.ESTIMATOR_POSE, _record(_pose_payload(1.0, 2.0, 3.0)), 10)
    scene.observe(topics.NMPC_REFERENCE, _record({"ref": [[1.0, 2.0, 3.0, 0.0]] * 3}), 10)
    plan = [[100.0, 200.0, 300.0, 50.0]]
    scene.observe(topics.NMPC_PREDICTION, _record({"x": pred.tolist(), "omega_rad_s": plan}), 10)
    scene.observe(topics.NMPC_STATE_BOUNDS, _record({"lo": _bounds(2, 0.5)[0], "hi": _bounds(2, 0.5)[1]}), 10)
    scene.observe(topics.NMPC_SOLVER_STATS, _record({"status": "ok"}), 10)
    assert scene.published == 0  # nobody subscribes: nothing is built
    inputs = scene.inputs()
    assert inputs.pose[0] == [1.0, 2.0, 3.0] and inputs.omega_rad_s == [100.0, 200.0, 300.0, 50.0]
    assert [e.id for e in describe(inputs, P)] == ["vehicle", "bounds", "reference", "prediction"]
    assert len(scene_update(describe(inputs, P), 10).encode()) > 500  # the SDK took every primitive
    with LiveView("127.0.0.1", 0, derivations=[]) as view:  # a subscriber, for the pacing
        watched = VehicleScene(P, period_s=0.05, clock=clock)
        watched.start(view.context)
        client = connect_when_up(view.port, 10, wanted={SCENE_TOPIC})
        assert client.pump(lambda c: bool(c.subscriptions), 10)
        deadline = time.monotonic() + 10
        while not watched.watched() and time.monotonic() < deadline:
            time.sleep(0.01)
        for k in range(10):  # ten steps in 0.1 s of wall time: two scenes
            clock.now_s = 100.0 + 0.01 * k
            watched.observe(topics.ESTIMATOR_POSE, _record(_pose_payload(0.0, 0.0, 0.1 * k)), k)
            watched.observe(topics.NMPC_SOLVER_STATS, _record({"status": "ok"}), k)
        assert watched.published == 2
        assert client.pump(lambda c: len(c.received(SCENE_TOPIC)) == 2, 10)
        assert [t for t, _ in client.received(SCENE_TOPIC)] == [0, 5]
        client.close()


def test_a_stub_log_gives_the_true_pose_and_rotor_speeds():
    scene = VehicleScene(P)
    scene.observe(topics.SIM_POSE, _record(_pose_payload(0.0, 0.0, 0.5)), 20)
    truth = {"x": [0.0] * 12, "omega_rad_s": [1.0, 2.0, 3.0, 4.0]}
    scene.observe(topics.SIM_GROUND_TRUTH, _record(truth), 20)
    inputs = scene.inputs()
    assert inputs.pose[0] == [0.0, 0.0, 0.5] and inputs.omega_rad_s == [1.0, 2.0, 3.0, 4.0]
    assert inputs.predicted is None and inputs.bounds is None


def test_the_committed_layout_is_the_generated_one_and_shows_the_scene_and_the_log_channels():
    committed = (REPO_ROOT / "docs" / "foxglove-layout.json").read_text(encoding="utf-8")
    regenerate = "python -m nmpc_offboard.live.layout docs/foxglove-layout.json"
    assert committed == layout_text(), f"regenerate it: {regenerate}"
    text = json.dumps(json.loads(committed))
    for topic in ("/scene", "/estimator/pose", "/nmpc/predicted_path", "/nmpc/solver_stats.solve_ms",
                  "/estimator/state.x[8]", "/nmpc/reference.ref[0][0]", "/log"):
        assert topic in text, topic
    assert layout_topics() == {"/scene", "/estimator/pose", "/sim/pose", "/nmpc/predicted_path",
                               "/estimator/state", "/nmpc/reference", "/sim/ground_truth",
                               "/nmpc/solver_stats", "/log"}
