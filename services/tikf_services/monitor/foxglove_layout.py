"""The Foxglove layout of a session (``deploy/foxglove-layout.json`` is the one of session ``demo``).

Its panels' configurations are built with the official SDK's layout API (``foxglove.layouts``) and arranged in the
file format of Foxglove's "Import layout" (the one "Export layout" writes: ``configById`` and a binary ``layout``
tree): the 3D view of both tools — the truth, estimate and zoh poses as axes (their orientation), the estimates'
covariance — in frame ``world``; plots of x, y and z of truth / estimate / zoh of both instruments (metres), of the
position error of the estimate and of zoh (millimetres, with the estimate's 2σ radius), of the orientation error
(degrees: estimate, zoh, dr) and of each instrument's jaw (degrees: truth, estimate, zoh, dr); the log of trial
events and alarms."""

from __future__ import annotations

import json

import foxglove.layouts as fl

from tikf_services.monitor.foxglove_view import FRAME, topic

SIDES = ("right", "left")
# per instrument: the right one in full colours, the left one in their light shades
COLORS = {"right": {"truth": "#2ca02c", "estimate": "#1f77b4", "zoh": "#d62728", "dr": "#9467bd", "sigma": "#7f7f7f"},
          "left": {"truth": "#98df8a", "estimate": "#aec7e8", "zoh": "#ff9896", "dr": "#c5b0d5", "sigma": "#c7c7c7"}}
STYLE = {"truth": ("solid", 3.0), "estimate": ("solid", 1.5), "zoh": ("dashed", 1.5), "dr": ("dotted", 1.5),
         "sigma": ("dotted", 1.0)}
POSES = ("truth", "estimate", "zoh")


def _series(session: str, side: str, name: str, path: str, label: str) -> fl.PlotSeries:
    style, width = STYLE[name]
    return fl.PlotSeries(value=f"{topic(session, f'{side}/{path}')}", label=label, color=COLORS[side][name],
                         line_style=style, line_size=width, timestamp_method="receiveTime", enabled=True)


def _plot(title: str, paths: list, **kw) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=paths, show_legend=True, legend_display="floating", show_x_axis_labels=True, show_y_axis_labels=True,
        is_synced=True, x_axis_val="timestamp", **kw))


def _position_plot(session: str, axis: str) -> fl.PlotPanel:
    return _plot(f"{axis} (m)", [_series(session, side, n, f"{n}/pose.pose.position.{axis}", f"{side} {n} {axis}")
                                 for side in SIDES for n in POSES])


PANEL_TYPES = {"ThreeDee": "3D", "Plot": "Plot", "Log": "RosOut"}  # the SDK's panel types -> the file format's


def panels(session: str = "demo") -> dict[str, fl.BasePanel]:
    """The panels of ``session``'s layout by id (see :mod:`foxglove_view` for the topics)."""
    poses = {topic(session, f"{side}/{n}/pose"): fl.BaseRendererPoseTopicSettings(
        visible=True, type="axis", axis_scale=0.01 if n == "truth" else 0.007, color=COLORS[side][n])
        for side in SIDES for n in POSES}
    odometry = {topic(session, f"{side}/estimate/odometry"): fl.BaseRendererPoseTopicSettings(
        visible=True, type="arrow", arrow_scale=(0.01, 0.002, 0.002), color=COLORS[side]["estimate"],
        show_covariance=True, covariance_color=f"{COLORS[side]['estimate']}55") for side in SIDES}
    three_d = fl.ThreeDeePanel(title="both tools: truth, estimate, zoh", config=fl.ThreeDeeConfig(
        follow_tf=FRAME, fixed_frame=FRAME, camera_state=fl.ThreeDeeCameraState(distance=0.3, perspective=True),
        topics={**poses, **odometry}))
    error = _plot("position error (mm)", [
        p for side in SIDES for p in (_series(session, side, "estimate", "error.estimate_mm", f"{side} estimate"),
                                      _series(session, side, "zoh", "error.zoh_mm", f"{side} zoh"),
                                      _series(session, side, "sigma", "error.estimate_2sigma_mm", f"{side} 2σ"))],
        min_y_value=0)
    orientation = _plot("orientation error (°)", [
        p for side in SIDES for p in (
            _series(session, side, "estimate", "error.orientation_deg", f"{side} estimate"),
            _series(session, side, "zoh", "error.zoh_orientation_deg", f"{side} zoh"),
            _series(session, side, "dr", "error.dr_orientation_deg", f"{side} dr"),
            _series(session, side, "sigma", "error.orientation_2sigma_deg", f"{side} 2σ"))], min_y_value=0)
    jaws = {f"Plot!tikfjaw{side}": _plot(f"{side} jaw (°)", [
        _series(session, side, n, f"jaw.{field}", f"{side} {n}") for n, field in (
            ("truth", "truth_deg"), ("estimate", "estimate_deg"), ("zoh", "zoh_deg"), ("dr", "dr_deg"))])
        for side in SIDES}
    logs = fl.LogPanel(title="trial events and alarms", config=fl.LogConfig(topic_to_render=topic(session, "log")))
    return {"3D!tikf": three_d, "RosOut!tikf": logs, **{f"Plot!tikf{a}": _position_plot(session, a) for a in "xyz"},
            "Plot!tikferror": error, "Plot!tikforientation": orientation, **jaws}


def _split(first, second, direction: str, first_percent: float) -> dict:
    return {"first": first, "second": second, "direction": direction, "splitPercentage": first_percent}


def layout(session: str = "demo") -> dict:
    """The layout file's document: the 3D view above the log on the left; x / y / z / position error plots in the
    middle; the orientation error and each instrument's jaw on the right."""
    config_by_id = {}
    for pid, panel in panels(session).items():
        doc = json.loads(panel.to_json())
        if PANEL_TYPES[doc["panelType"]] != pid.split("!")[0]:
            raise ValueError(f"panel {pid}: the SDK calls it {doc['panelType']}")
        config_by_id[pid] = {**doc["config"], "title": doc.get("title")}
    position = _split("Plot!tikfx", _split("Plot!tikfy", _split("Plot!tikfz", "Plot!tikferror", "column", 50),
                                           "column", 100 / 3), "column", 25)
    pose = _split("Plot!tikforientation", _split("Plot!tikfjawright", "Plot!tikfjawleft", "column", 50), "column",
                  100 / 3)
    return {"configById": config_by_id, "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
            "playbackConfig": {"speed": 1},
            "layout": _split(_split("3D!tikf", "RosOut!tikf", "column", 75), _split(position, pose, "row", 50), "row",
                             40)}


def layout_json(session: str = "demo") -> str:
    """The layout as indented JSON (what ``deploy/foxglove-layout.json`` holds for session ``demo``)."""
    return json.dumps(layout(session), indent=1, ensure_ascii=False) + "\n"
