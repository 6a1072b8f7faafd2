"""The Foxglove layout shipped in ``docs/foxglove-layout.json``, built with ``foxglove.layouts``.

One layout for the live stream (``server.live``) and for session recordings, which carry the
same topics (``server.session``):

- a 3D panel in the world frame: the console's cloud and tracked rope (tracker
  :data:`~server.live.CONSOLE_TRACKER`), the arms (meshes on ``/cell/arms``, posed by the link
  frames of ``/cell/tf``), the warped grid and the warped waypoints of each arm;
- the camera's colour image;
- a plot of the chosen step's similarity eta (eq. 11) beside the task's threshold;
- the raw planner decisions (every scenario's similarity, the step chosen, needs_recovery).

Regenerate the file with ``python -m server.foxglove_layout > docs/foxglove-layout.json``; add
``--frame NAME`` when the stream names its world frame otherwise (``--foxglove-frame``), and
``--tracker ID`` to show another tracker (a service's trackers have their own ids).
"""

from __future__ import annotations

import argparse
import json
import sys

import foxglove.layouts as fl

from .live import CONSOLE_TRACKER
from .session import CAMERA_IMAGE, CELL_ARMS, DECISION, GRID, tracker_topic, waypoints_topic
from .topics import WORLD

ARMS = ("left", "right")
ROPE_HEX = "#e6331a"
GRID_HEX = "#3380e6cc"
CLOUD_HEX = "#9aa0a6"
WAYPOINT_HEX = {"left": ("#1b9e77", "#66c2a5"), "right": ("#d95f02", "#fc8d62")}


def scene_topics(tracker: str = CONSOLE_TRACKER) -> dict[str, fl.BaseRendererTopicSettings]:
    """The 3D panel's topics and how each is drawn."""
    topics: dict[str, fl.BaseRendererTopicSettings] = {
        tracker_topic(tracker, "cloud"): fl.BaseRendererPointCloudTopicSettings(
            visible=True, point_size=3.0, color_mode="flat", flat_color=CLOUD_HEX
        ),
        tracker_topic(tracker, "rope"): fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        CELL_ARMS: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        GRID: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
    }
    for arm in ARMS:
        topics[waypoints_topic(arm)] = fl.BaseRendererPosesTopicSettings(
            visible=True, type="line", line_width=0.01, gradient=WAYPOINT_HEX[arm]
        )
    return topics


def layout(*, frame: str = WORLD, tracker: str = CONSOLE_TRACKER) -> fl.Layout:
    """The layout for a stream whose world frame is ``frame``, showing tracker ``tracker``."""
    scene = fl.ThreeDeePanel(
        title="Cell",
        config=fl.ThreeDeeConfig(
            follow_tf=frame,
            fixed_frame=frame,
            follow_mode="follow-none",
            topics=scene_topics(tracker),
            camera_state=fl.ThreeDeeCameraState(
                distance=2.4, perspective=True, phi=55.0, theta_offset=-90.0, target_offset=(0.45, 0.0, 0.0)
            ),
            scene=fl.BaseRendererSceneSettings(
                transforms=fl.BaseRendererTransforms(visible=False, show_label=False)
            ),
            layers={"grid": fl.BaseRendererGridLayerSettings(visible=True)},
        ),
    )
    image = fl.ImagePanel(
        title="Camera", config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=CAMERA_IMAGE))
    )
    similarity = fl.PlotPanel(
        title="Similarity of the chosen step (eta, eq. 11)",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=f"{DECISION}.similarity", label="eta of the chosen step", show_line=True),
                fl.PlotSeries(value=f"{DECISION}.threshold", label="threshold", line_style="dashed"),
            ],
            min_y_value=0.0,
            max_y_value=1.0,
            show_legend=True,
        ),
    )
    decisions = fl.RawMessagesPanel(
        title="Planner decisions", config=fl.RawMessagesConfig(topic_path=DECISION, expansion="all")
    )
    side = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(proportion=1.2, content=image),
            fl.SplitItem(proportion=1.0, content=similarity),
            fl.SplitItem(proportion=1.0, content=decisions),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[fl.SplitItem(proportion=2.0, content=scene), fl.SplitItem(proportion=1.0, content=side)],
        )
    )


def pretty(built: fl.Layout) -> str:
    """The layout's JSON as shipped: indented, one key per line, a final newline."""
    return json.dumps(json.loads(built.to_json()), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Print RopeCPD's Foxglove layout (JSON).")
    parser.add_argument("--frame", default=WORLD, help="the stream's world frame")
    parser.add_argument("--tracker", default=CONSOLE_TRACKER, help="the tracker id to show")
    args = parser.parse_args(argv)
    sys.stdout.write(pretty(layout(frame=args.frame, tracker=args.tracker)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
