"""The Foxglove layout for a live view or a recording of adpdock (``deploy/foxglove/adpdock-layout.json``), built
with foxglove-sdk's layout types: the 3-D scene in the chief's Hill frame beside plots of position, thrust and
the tracking error, the mode as state transitions and the event log. ``python -m deploy.foxglove.layout`` writes
the file; a test checks the committed one is what this builds."""

from __future__ import annotations

import json
import sys
from pathlib import Path

LAYOUT = Path(__file__).with_name("adpdock-layout.json")
AXES = ("x", "y", "z")


# what the layout's panels watch
TOPICS = ("/scene", "/tf", "/telemetry", "/truth/downlink", "/controller/mode", "/log")


def layout() -> dict:
    import foxglove.layouts as fl

    from services.scene.core import ROOT, SCENE_TOPIC

    def plot(title: str, path: str, label: str) -> fl.PlotPanel:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(show_legend=True, paths=[
            fl.PlotSeries(value=f"{path}[{i}]", label=f"{label} {a}") for i, a in enumerate(AXES)]))

    scene = fl.ThreeDeePanel(title="approach (Hill frame, m)", config=fl.ThreeDeeConfig(
        follow_tf=ROOT, topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    plots = fl.SplitContainer(direction="column", items=[
        # the downlink streams (the controller's telemetry, the plant's truth/downlink, 10 Hz simulated), not the
        # per-step ones: watching those costs the flight (see the bridge)
        fl.SplitItem(content=plot("position (estimate)", "/telemetry.x", "r")),
        fl.SplitItem(content=plot("thrust command", "/telemetry.u", "u")),
        fl.SplitItem(content=plot("tracking error (truth)", "/truth/downlink.e", "e")),
    ])
    mode = fl.StateTransitionsPanel(title="controller mode", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value="/controller/mode.mode", label="mode (0 STANDBY … 4 ABORT)")]))
    events = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render="/log"))
    content = fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=3, content=scene), fl.SplitItem(proportion=1, content=mode)])),
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=3, content=plots), fl.SplitItem(proportion=1, content=events)])),
    ])
    return json.loads(fl.Layout(content=content).to_json())


def main() -> int:
    LAYOUT.write_text(json.dumps(layout(), indent=1) + "\n", encoding="utf-8")
    sys.stdout.write(f"wrote {LAYOUT}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
