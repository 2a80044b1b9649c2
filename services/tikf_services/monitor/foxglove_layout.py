"""The Foxglove layout of a session (``deploy/foxglove-layout.json`` is the one of session ``demo``).

Its panels' configurations are built with the official SDK's layout API (``foxglove.layouts``) and arranged in the
file format of Foxglove's "Import layout" (the one "Export layout" writes: ``configById`` and a binary ``layout``
tree): the 3D view of the truth, estimate and zoh poses (with the estimate's covariance) in frame ``world``; plots
of x, y and z of truth / estimate / zoh (metres) and of the error of the estimate and of zoh (millimetres, with the
estimate's 2σ radius); the log of trial events and alarms."""

from __future__ import annotations

import json

import foxglove.layouts as fl

from tikf_services.monitor.foxglove_view import FRAME, topic

COLORS = {"truth": "#2ca02c", "estimate": "#1f77b4", "zoh": "#d62728"}
STYLE = {"truth": ("solid", 3.0), "estimate": ("solid", 1.5), "zoh": ("dashed", 1.5)}


def _series(session: str, name: str, path: str, label: str) -> fl.PlotSeries:
    style, width = STYLE.get(name, ("solid", 1.5))
    return fl.PlotSeries(value=f"{topic(session, path)}", label=label, color=COLORS.get(name), line_style=style,
                         line_size=width, timestamp_method="receiveTime", enabled=True)


def _position_plot(session: str, axis: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=f"{axis} (m)", config=fl.PlotConfig(
        paths=[_series(session, n, f"{n}/pose.pose.position.{axis}", f"{n} {axis}") for n in COLORS],
        show_legend=True, legend_display="floating", show_x_axis_labels=True, show_y_axis_labels=True,
        is_synced=True, x_axis_val="timestamp"))


PANEL_TYPES = {"ThreeDee": "3D", "Plot": "Plot", "Log": "RosOut"}  # the SDK's panel types -> the file format's


def panels(session: str = "demo") -> dict[str, fl.BasePanel]:
    """The panels of ``session``'s layout by id (see :mod:`foxglove_view` for the topics)."""
    pose = {n: fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=0.01, color=c)
            for n, c in COLORS.items()}
    three_d = fl.ThreeDeePanel(title="instrument: truth, estimate, zoh", config=fl.ThreeDeeConfig(
        follow_tf=FRAME, fixed_frame=FRAME,
        camera_state=fl.ThreeDeeCameraState(distance=0.3, perspective=True),
        topics={**{topic(session, f"{n}/pose"): s for n, s in pose.items()},
                topic(session, "estimate/odometry"): fl.BaseRendererPoseTopicSettings(
                    visible=True, type="arrow", arrow_scale=(0.01, 0.002, 0.002), color=COLORS["estimate"],
                    show_covariance=True, covariance_color="#1f77b455")}))
    error = fl.PlotPanel(title="error (mm)", config=fl.PlotConfig(
        paths=[_series(session, "estimate", "error.estimate_mm", "estimate error"),
               _series(session, "zoh", "error.zoh_mm", "zoh error"),
               _series(session, "sigma", "error.estimate_2sigma_mm", "estimate 2σ")],
        show_legend=True, legend_display="floating", show_x_axis_labels=True, show_y_axis_labels=True,
        is_synced=True, x_axis_val="timestamp", min_y_value=0))
    logs = fl.LogPanel(title="trial events and alarms", config=fl.LogConfig(topic_to_render=topic(session, "log")))
    return {"3D!tikf": three_d, "RosOut!tikf": logs, **{f"Plot!tikf{a}": _position_plot(session, a) for a in "xyz"},
            "Plot!tikferror": error}


def _split(first, second, direction: str, first_percent: float) -> dict:
    return {"first": first, "second": second, "direction": direction, "splitPercentage": first_percent}


def layout(session: str = "demo") -> dict:
    """The layout file's document: the 3D view above the log on the left, x / y / z / error plots on the right."""
    config_by_id = {}
    for pid, panel in panels(session).items():
        doc = json.loads(panel.to_json())
        if PANEL_TYPES[doc["panelType"]] != pid.split("!")[0]:
            raise ValueError(f"panel {pid}: the SDK calls it {doc['panelType']}")
        config_by_id[pid] = {**doc["config"], "title": doc.get("title")}
    plots = _split("Plot!tikfx", _split("Plot!tikfy", _split("Plot!tikfz", "Plot!tikferror", "column", 50),
                                        "column", 100 / 3), "column", 25)
    return {"configById": config_by_id, "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
            "playbackConfig": {"speed": 1}, "layout": _split(_split("3D!tikf", "RosOut!tikf", "column", 75), plots,
                                                             "row", 50)}


def layout_json(session: str = "demo") -> str:
    """The layout as indented JSON (what ``deploy/foxglove-layout.json`` holds for session ``demo``)."""
    return json.dumps(layout(session), indent=1, ensure_ascii=False) + "\n"
