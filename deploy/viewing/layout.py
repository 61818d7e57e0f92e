"""The Foxglove layout shipped as ``docs/foxglove-layout.json``: a 3D panel, plots and the event log.

Built with the Foxglove SDK's layout types from the scene's own topic names, so it cannot name a topic
the scene does not publish; ``tests/test_scene.py`` checks the committed file equals :func:`layout_json`.
Regenerate with ``python -m swarmshape.deploy.viewing.layout > docs/foxglove-layout.json``.
"""

from __future__ import annotations

import json

import foxglove.layouts as fl

from .scene import (
    FRAME,
    TOPIC_ESTIMATES,
    TOPIC_GRAPH,
    TOPIC_LOG,
    TOPIC_METRICS,
    TOPIC_ROBOTS,
    TOPIC_SHAPES,
    TOPIC_TRAILS,
)

# (plot title, [(message path, legend label)]): paths into /scene/metrics
PLOTS = [
    ("tracking error (m)", [(f"{TOPIC_METRICS}.tracking_error_centre_m", "centre |zeta - Phi|"),
                            (f"{TOPIC_METRICS}.estimator_error.centre_m", "worst estimate, centre")]),
    ("spread and orientation error", [(f"{TOPIC_METRICS}.tracking_error.s1", "s1 (m^2)"),
                                      (f"{TOPIC_METRICS}.tracking_error.s2", "s2 (m^2)"),
                                      (f"{TOPIC_METRICS}.tracking_error.theta", "theta (rad)")]),
    ("invariant |mean gamma - mean z|", [(f"{TOPIC_METRICS}.invariant", "invariant")]),
    ("loop", [(f"{TOPIC_METRICS}.jitter_p99_ms", "jitter p99 (ms)"), (f"{TOPIC_METRICS}.skipped", "ticks skipped"),
              (f"{TOPIC_METRICS}.drops", "dropped"), (f"{TOPIC_METRICS}.links.down", "links down")]),
]


def layout() -> fl.Layout:
    topics = {t: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
              for t in (TOPIC_ROBOTS, TOPIC_TRAILS, TOPIC_SHAPES, TOPIC_ESTIMATES, TOPIC_GRAPH)}
    three_d = fl.ThreeDeePanel(title="swarm", config=fl.ThreeDeeConfig(
        follow_tf=FRAME, topics=topics,
        camera_state=fl.ThreeDeeCameraState(distance=40.0, perspective=False, phi=0.0, theta_offset=0.0,
                                            target=(0.0, 0.0, 0.0))))
    plots = [fl.SplitItem(content=fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=path, label=label, timestamp_method="receiveTime") for path, label in series],
        show_legend=True))) for title, series in PLOTS]
    log = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=TOPIC_LOG))
    left = fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=3, content=three_d),
                                                        fl.SplitItem(proportion=1, content=log)])
    right = fl.SplitContainer(direction="column", items=plots)
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[fl.SplitItem(proportion=3, content=left),
                                                                       fl.SplitItem(proportion=2, content=right)]))


def layout_json() -> str:
    """The layout as indented JSON, as committed."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
