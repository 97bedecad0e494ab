"""The Foxglove layout of a flight (``docs/foxglove-layout.json``), built with ``foxglove.layouts``.

The same panels serve a live view and a log opened after the flight, since both carry the same
channels: the 3-D scene with the estimated (and, from a stub, true) pose and the predicted
path; position against the reference; attitude; the solver's time and iterations; the log.
``python -m nmpc_offboard.live.layout FILE`` writes it (the committed file is checked against
it by the tests).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import foxglove.layouts as fl

from flight_logs.topics import (
    ESTIMATOR_POSE,
    ESTIMATOR_STATE,
    FRAME_WORLD,
    LOG,
    NMPC_PREDICTED_PATH,
    NMPC_REFERENCE,
    NMPC_SOLVER_STATS,
    SIM_GROUND_TRUTH,
    SIM_POSE,
    STATE_INDEX,
)
from nmpc_offboard.live.publish import SCENE_TOPIC


def _state(topic: str, name: str, label: str, colour: str) -> fl.PlotSeries:
    return fl.PlotSeries(value=f"{topic}.x[{STATE_INDEX[name]}]", label=label, color=colour)


def _plot(title: str, series: list[fl.PlotSeries], y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, y_axis_label=y_label,
                                                          show_legend=True, legend_display="top"))


def scene_panel() -> fl.ThreeDeePanel:
    """The 3-D panel: the scene, the poses and the predicted path, in the world frame."""
    topics = {
        SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        ESTIMATOR_POSE: fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=0.3),
        SIM_POSE: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#f5f5f5"),
        NMPC_PREDICTED_PATH: fl.BaseRendererPosesTopicSettings(visible=True, type="line", line_width=0.02),
    }
    return fl.ThreeDeePanel(title="vehicle, reference, prediction, bounds",
                            config=fl.ThreeDeeConfig(topics=topics, follow_tf=FRAME_WORLD,
                                                     fixed_frame=FRAME_WORLD, follow_mode="follow-none"))


def position_panel() -> fl.PlotPanel:
    """The plot of x, y, z: reference, estimate and ground truth."""
    ref = [fl.PlotSeries(value=f"{NMPC_REFERENCE}.ref[0][{i}]", label=f"{axis} reference", color=colour,
                         line_style="dashed")
           for i, (axis, colour) in enumerate((("x", "#e6194b"), ("y", "#3cb44b"), ("z", "#4363d8")))]
    est = [_state(ESTIMATOR_STATE, a, f"{a} estimate", c)
           for a, c in (("x", "#e6194b"), ("y", "#3cb44b"), ("z", "#4363d8"))]
    truth = [_state(SIM_GROUND_TRUTH, a, f"{a} truth", c)
             for a, c in (("x", "#f58231"), ("y", "#bfef45"), ("z", "#42d4f4"))]
    return _plot("position (m)", est + ref + truth, "m")


def attitude_panel() -> fl.PlotPanel:
    """The plot of roll, pitch and yaw: estimate and ground truth."""
    return _plot("attitude (rad)", [_state(ESTIMATOR_STATE, "phi", "φ", "#e6194b"),
                                    _state(ESTIMATOR_STATE, "theta", "θ", "#3cb44b"),
                                    _state(ESTIMATOR_STATE, "psi", "ψ", "#4363d8")], "rad")


def solver_panel() -> fl.PlotPanel:
    """The plot of the NMPC's solve times and iterations."""
    return _plot("NMPC step", [fl.PlotSeries(value=f"{NMPC_SOLVER_STATS}.solve_ms", label="solve ms",
                                             color="#911eb4"),
                               fl.PlotSeries(value=f"{NMPC_SOLVER_STATS}.iterations", label="iterations",
                                             color="#808000")], "ms / iterations")


def layout() -> fl.Layout:
    """The whole layout: the scene on the left, the plots and the log on the right."""
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=position_panel()),
        fl.SplitItem(content=attitude_panel()),
        fl.SplitItem(content=solver_panel()),
        fl.SplitItem(content=fl.LogPanel(config=fl.LogConfig(topic_to_render=LOG))),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=scene_panel()),
        fl.SplitItem(proportion=2, content=right),
    ]))


def layout_text() -> str:
    """The layout as the committed file holds it: indented JSON with a final newline."""
    return json.dumps(json.loads(layout().to_json()), indent=2, ensure_ascii=False) + "\n"


def layout_topics() -> frozenset[str]:
    """The topics the layout's panels show: what Foxglove with this layout subscribes to (the
    3-D panel's topics, the plots' message paths up to the field, the log panel's topic)."""
    found: set[str] = set()

    def walk(node: object) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "topics" and isinstance(value, dict):
                    found.update(value)
                elif key in ("value", "topicToRender") and isinstance(value, str) and value.startswith("/"):
                    found.add(value.split(".", 1)[0])
                walk(value)
        elif isinstance(node, list):
            for item in node:
                walk(item)

    walk(json.loads(layout().to_json()))
    return frozenset(found)


def main(argv: Sequence[str] | None = None) -> int:
    """Write the layout file (``python -m nmpc_offboard.live.layout FILE``); exit code 0, else 2."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m nmpc_offboard.live.layout FILE", file=sys.stderr)
        return 2
    Path(args[0]).write_text(layout_text(), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
