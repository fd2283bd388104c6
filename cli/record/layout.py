"""The Foxglove layout for a team's channels (``fdir layout``).

Foxglove imports a layout as ``{configById, layout, globalVariables, userNodes,
playbackConfig}``: ``configById`` maps each panel id (``"Type!name"``) to its settings,
``layout`` arranges the ids in a tree of splits. The panels here:

- ``3D!team``: the team's scene (``foxglove.SceneUpdate``: robots, desired formation, labels)
  and its poses (``foxglove.PosesInFrame``, drawn as arrows: Foxglove hides a poses topic
  unless the layout makes it visible);
- ``Plot!faulty`` / ``Plot!healthy``: residual / threshold about the faulty robot and about a
  healthy one, as every robot computes it (``/fdir/robot/<i>/residuals.ratio[p]``, p the
  robot's position in ``robots``: every robot's message lists the whole team, null for a
  non-member);
- ``StateTransitions!members``: each robot's members (``members_text``: the panel draws
  scalars only);
- ``RawMessages!events``: isolations, resizes and noticed faults.

The shipped file (``foxglove_layout.json``) is this layout for the paper's experiment
(robot 5 faulty, robot 3 healthy); ``fdir layout SCENARIO`` makes it for another team.
"""

from __future__ import annotations

from typing import Any

from fdir.cli.record import schema as sch

#: matplotlib's tab10, as the figures colour robots 1..10 (cli/report/figures.py).
COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf"]


def _colour(i: int) -> str:
    return COLOURS[(i - 1) % len(COLOURS)]


def _ratio_plot(ids: tuple[int, ...], about: int, title: str) -> dict[str, Any]:
    p = ids.index(about)
    return {
        "title": title,
        "paths": [{"value": f"{sch.t_residuals(i)}.ratio[{p}]", "enabled": True,
                   "timestampMethod": "receiveTime", "label": f"robot {i}",
                   "color": _colour(i)} for i in ids],
        "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True,
        "legendDisplay": "floating", "showPlotValuesInLegend": False, "isSynced": True,
        "xAxisVal": "timestamp", "sidebarDimension": 240,
    }


def foxglove_layout(ids: tuple[int, ...], faulty: int | None, healthy: int) -> dict[str, Any]:
    """The layout for robots ``ids``: the residual plots about ``faulty`` (none: no such
    plot) and about ``healthy``."""
    three_d = {
        "layers": {"grid": {"layerId": "foxglove.Grid", "visible": True, "frameLocked": True,
                            "label": "Grid", "instanceId": "grid", "size": 4, "divisions": 40,
                            "position": [1, 0, 0], "color": "#24804080", "lineWidth": 1}},
        "cameraState": {"distance": 4.5, "perspective": False, "phi": 0, "thetaOffset": 90,
                        "targetOffset": [1.5, 0, 0], "target": [0, 0, 0],
                        "targetOrientation": [0, 0, 0, 1], "fovy": 45, "near": 0.5,
                        "far": 5000},
        "followMode": "follow-none", "followTf": sch.FRAME, "scene": {"enableStats": False},
        "transforms": {}, "publish": {"type": "point"}, "imageMode": {},
        "topics": {sch.T_SCENE: {"visible": True},
                   sch.T_POSES: {"visible": True, "type": "arrow"},
                   sch.T_DESIRED: {"visible": False}},
    }
    configs: dict[str, Any] = {"3D!team": three_d}
    plots: Any
    healthy_plot = _ratio_plot(ids, healthy, f"residual / threshold about robot {healthy} "
                               "(healthy)")
    if faulty is not None:
        configs["Plot!faulty"] = _ratio_plot(
            ids, faulty, f"residual / threshold about robot {faulty}, as each robot computes "
            "it (over 1: past the threshold)")
        configs["Plot!healthy"] = healthy_plot
        plots = {"first": "Plot!faulty", "second": "Plot!healthy", "direction": "column"}
    else:
        configs["Plot!healthy"] = healthy_plot
        plots = "Plot!healthy"
    configs["StateTransitions!members"] = {
        "paths": [{"value": f"{sch.t_state(i)}.members_text", "timestampMethod": "receiveTime",
                   "label": f"robot {i} members"} for i in ids],
        "isSynced": True,
    }
    configs["RawMessages!events"] = {
        "topicPath": sch.T_EVENTS, "diffEnabled": False, "diffMethod": "custom",
        "diffTopicPath": "", "showFullMessageForDiff": False, "expansion": "all",
    }
    return {
        "configById": configs,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "first": "3D!team",
            "second": {
                "first": plots,
                "second": {"first": "StateTransitions!members", "second": "RawMessages!events",
                           "direction": "column"},
                "direction": "column", "splitPercentage": 66,
            },
            "direction": "row", "splitPercentage": 50,
        },
    }


def robots_to_show(ids: tuple[int, ...], faults: list[tuple[int, str]]) -> tuple[int | None, int]:
    """The faulty and the healthy robot the figures show (cli/report/figures.py): the first
    robot whose fault is to be isolated, else the first faulty one; robot 3 if healthy (the
    paper's Fig. 6), else the first healthy one. ``faults``: (robot, expect) in order."""
    iso = [r for r, expect in faults if expect == "isolate"]
    faulty = iso[0] if iso else (faults[0][0] if faults else None)
    bad = {r for r, _ in faults}
    ok = [i for i in ids if i not in bad]
    healthy = 3 if 3 in ok else (ok[0] if ok else ids[0])
    return faulty, healthy
