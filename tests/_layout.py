"""The shipped Foxglove layout, read the way Foxglove reads it: its panels, and every topic and
message path they reference (for tests/test_record.py and tests/test_record_foxglove.py).

What Foxglove expects is taken from Foxglove Studio's own types (foxglove/studio,
packages/studio-base/src/panels/*/types.ts and the 3D panel's settings): an imported layout is
``{configById, layout, globalVariables, userNodes, playbackConfig}``; ``layout`` is a mosaic
tree of panel ids (``"Type!name"``) or ``{first, second, direction}``; a Plot's or State
Transitions' path is ``{value, timestampMethod, ...}`` with ``value`` a message path
(``/topic.field[index]``). State Transitions draws only scalar values (number, boolean,
string: its messagesToDatasets skips anything else), Plot only numbers, and the 3D panel
hides a PosesInFrame topic unless the layout makes it visible.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from importlib import resources
from typing import Any

PANEL_TYPES = {"3D", "Plot", "StateTransitions", "RawMessages"}
TIMESTAMP_METHODS = {"receiveTime", "headerStamp"}
PLOT_X_AXIS = {"timestamp", "index", "custom", "currentCustom"}
LAYOUT_KEYS = {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"}
#: What the 3D panel draws from a topic, by schema name.
THREE_D_SCHEMAS = {"foxglove.SceneUpdate", "foxglove.PosesInFrame"}

_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[-?\d+\])*)$")


@dataclass(frozen=True)
class Ref:
    """One topic a panel uses, with the field path it reads (None: the whole message)."""

    panel: str
    topic: str
    path: tuple[str | int, ...] | None  # field names and array indices
    wants: str  # "number" (Plot), "scalar" (State Transitions), "message" (3D, Raw Messages)


def load_layout() -> dict[str, Any]:
    text = (resources.files("fdir.cli.record") / "foxglove_layout.json").read_text("utf-8")
    layout: dict[str, Any] = json.loads(text)
    return layout


def _tree_panels(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict) and node.get("direction") in ("row", "column"), node
    return _tree_panels(node["first"]) + _tree_panels(node["second"])


def parse_message_path(value: str) -> tuple[str, tuple[str | int, ...]]:
    """``/a/b.c[2].d`` -> (``/a/b``, ("c", 2, "d")); a topic name holds no '.'."""
    topic, _, rest = value.partition(".")
    assert topic.startswith("/") and rest, value
    out: list[str | int] = []
    for seg in rest.split("."):
        m = _SEGMENT.match(seg)
        assert m, f"{value}: {seg!r} is not a field[index] segment"
        out.append(m.group(1))
        out.extend(int(i) for i in re.findall(r"\[(-?\d+)\]", m.group(2)))
    return topic, tuple(out)


def layout_refs(layout: dict[str, Any]) -> list[Ref]:
    """Check the layout's structure as Foxglove's types have it; every reference it makes."""
    assert set(layout) == LAYOUT_KEYS, set(layout) ^ LAYOUT_KEYS
    configs = layout["configById"]
    panels = _tree_panels(layout["layout"])
    assert sorted(panels) == sorted(configs), (panels, list(configs))
    refs: list[Ref] = []
    for pid, cfg in configs.items():
        kind = pid.split("!", 1)[0]
        assert kind in PANEL_TYPES and "!" in pid, pid
        if kind in ("Plot", "StateTransitions"):
            assert isinstance(cfg["isSynced"], bool), pid
            if kind == "Plot":
                assert cfg["xAxisVal"] in PLOT_X_AXIS and isinstance(cfg["showLegend"], bool)
            assert cfg["paths"], pid
            for p in cfg["paths"]:
                assert p["timestampMethod"] in TIMESTAMP_METHODS, (pid, p)
                assert p.get("enabled", True) is True, (pid, p)
                topic, path = parse_message_path(p["value"])
                refs.append(Ref(pid, topic, path, "number" if kind == "Plot" else "scalar"))
        elif kind == "RawMessages":
            refs.append(Ref(pid, cfg["topicPath"], None, "message"))
        else:  # 3D
            assert isinstance(cfg["followTf"], str)
            for topic, tcfg in cfg["topics"].items():
                if tcfg.get("visible", False):
                    refs.append(Ref(pid, topic, None, "message"))
    return refs


def schema_at(schema: dict[str, Any], path: tuple[str | int, ...]) -> dict[str, Any]:
    """The JSON schema of the field at ``path`` (AssertionError if the schema has none)."""
    node = schema
    for seg in path:
        if isinstance(seg, int):
            assert node.get("type") == "array", (path, node)
            node = node["items"]
        else:
            assert node.get("type") == "object" and seg in node["properties"], (path, seg)
            node = node["properties"][seg]
    return node


def value_at(msg: Any, path: tuple[str | int, ...]) -> Any:
    for seg in path:
        msg = msg[seg]
    return msg


def check_value(ref: Ref, schema: dict[str, Any], msg: dict[str, Any]) -> None:
    """``msg`` (a decoded message of ``ref.topic``) gives the panel what it draws."""
    if ref.path is None:
        return
    field = schema_at(schema, ref.path)
    value = value_at(msg, ref.path)
    if ref.wants == "number":
        assert field.get("type") in ("number", "integer"), (ref, field)
        assert isinstance(value, int | float) and not isinstance(value, bool), (ref, value)
    else:
        assert field.get("type") in ("number", "integer", "string", "boolean"), (ref, field)
        assert isinstance(value, int | float | str | bool), (ref, value)
