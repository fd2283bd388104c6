"""The recording's channels: topics and their JSON schemas (Foxglove's well-known ones where
they fit: ``foxglove.SceneUpdate`` and ``foxglove.PosesInFrame`` for the team, the rest
``fdir.*``). The same channels are served live by ``fdir up --foxglove``.

The per-step arrays (what replay and score need, bit for bit) are one attachment of the
file (cli/record/recording.py), not channels; the human-readable channels
(poses, residual norms, states) are decimated to :data:`DISPLAY_HZ` (team) and
:data:`ROBOT_HZ` (robots), the estimates to :data:`ESTIMATE_HZ`: a 160 s run of five robots
is then about 5,600 readable messages (every figure is drawn from the exact arrays).
"""

from __future__ import annotations

import json
from typing import Any

from fdir.netem.emulator import LINK_STATS_FIELDS

DISPLAY_HZ = 5.0  # the team channels (scene, poses, desired)
ROBOT_HZ = 2.0  # each robot's residuals and state
ESTIMATE_HZ = 1.0  # each robot's estimate and its error (the arrays keep x_hat at 10 Hz)
FRAME = "world"
PROFILE = "fdir"

T_SCENE = "/fdir/team/scene"
T_POSES = "/fdir/team/poses"
T_DESIRED = "/fdir/team/desired"
T_EVENTS = "/fdir/events"
T_FAULTS = "/fdir/faults"
T_NETWORK = "/fdir/network"
T_LINKS = "/fdir/links"


def t_residuals(i: int) -> str:
    return f"/fdir/robot/{i}/residuals"


def t_state(i: int) -> str:
    return f"/fdir/robot/{i}/state"


def t_estimate(i: int) -> str:
    return f"/fdir/robot/{i}/estimate"


def _num() -> dict[str, Any]:
    return {"type": "number"}


def _obj(title: str | None = None, **props: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": props}
    if title:
        out["title"] = title
    return out


def _arr(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


_TIME = _obj(None, sec={"type": "integer", "minimum": 0}, nsec={"type": "integer", "minimum": 0})
_VEC3 = _obj(None, x=_num(), y=_num(), z=_num())
_QUAT = _obj(None, x=_num(), y=_num(), z=_num(), w=_num())
_POSE = _obj(None, position=_VEC3, orientation=_QUAT)
_COLOR = _obj(None, r=_num(), g=_num(), b=_num(), a=_num())

POSES_IN_FRAME = _obj("foxglove.PosesInFrame", timestamp=_TIME, frame_id={"type": "string"},
                      poses=_arr(_POSE))

_SPHERE = _obj(None, pose=_POSE, size=_VEC3, color=_COLOR)
_CUBE = _obj(None, pose=_POSE, size=_VEC3, color=_COLOR)
_LINE = _obj(None, type={"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
             pose=_POSE, thickness=_num(), scale_invariant={"type": "boolean"},
             points=_arr(_VEC3), color=_COLOR, colors=_arr(_COLOR),
             indices=_arr({"type": "integer"}))
_TEXT = _obj(None, pose=_POSE, billboard={"type": "boolean"}, font_size=_num(),
             scale_invariant={"type": "boolean"}, color=_COLOR, text={"type": "string"})
_ENTITY = _obj(
    None, timestamp=_TIME, frame_id={"type": "string"}, id={"type": "string"},
    lifetime=_TIME, frame_locked={"type": "boolean"},
    metadata=_arr(_obj(None, key={"type": "string"}, value={"type": "string"})),
    arrows=_arr({"type": "object"}), cubes=_arr(_CUBE), spheres=_arr(_SPHERE),
    cylinders=_arr({"type": "object"}), lines=_arr(_LINE), triangles=_arr({"type": "object"}),
    texts=_arr(_TEXT), models=_arr({"type": "object"}),
)
SCENE_UPDATE = _obj(
    "foxglove.SceneUpdate",
    deletions=_arr(_obj(None, timestamp=_TIME, type={"type": "integer"}, id={"type": "string"})),
    entities=_arr(_ENTITY),
)

_IDS = _arr({"type": "integer"})
_NUMS = _arr(_num())

RESIDUALS = _obj(
    "fdir.Residuals", t=_num(), robot={"type": "integer"}, robots=_IDS,
    norm=_NUMS, threshold=_NUMS, ratio=_NUMS,
)
ROBOT_STATE = _obj(
    "fdir.RobotState", t=_num(), robot={"type": "integer"}, x=_NUMS, x_m=_NUMS, u=_NUMS,
    phi=_NUMS, phi_hat=_NUMS, members=_IDS,
    members_text={"type": "string", "description": "the members as one value, e.g. '1 2 3 4' "
                  "(Foxglove's State Transitions panel shows scalars only, not arrays)"},
)
ROBOT_STATE["description"] = (
    "Live (fdir up --foxglove) only t, robot, members and members_text: a live robot's "
    "Status carries no x, x_m, u or phi.")


def members_text(members: tuple[int, ...] | list[int]) -> str:
    """A team as one string value (the ``members_text`` field)."""
    return " ".join(str(m) for m in members)
ESTIMATE = _obj(
    "fdir.Estimate", t=_num(), robot={"type": "integer"}, robots=_IDS,
    x_hat=_arr(_NUMS), error=_NUMS,
)
EVENT = _obj(
    "fdir.Event", t=_num(), kind={"type": "string", "enum": ["isolate", "resize", "local_fault"]},
    by={"type": "integer"}, subject={"type": "integer"}, members=_IDS,
)
FAULT = _obj(
    "fdir.Fault", t=_num(), robot={"type": "integer"}, kind={"type": "string"},
    label={"type": "string"}, t_start=_num(), t_end={"type": ["number", "null"]},
    expect={"type": "string"},
)
NETWORK = _obj("fdir.Network", t=_num(), config={"type": "object"})
#: Per link "j>i", its counters (fdir.netem.emulator.LinkStats; a live team's Status carries
#: STATUS_LINK_FIELDS of them): ``tail_drops`` are the copies a full queue dropped (``limit``).
LINKS = _obj("fdir.LinkCounters", t=_num(), links={
    "type": "object", "additionalProperties": _obj(
        None, **{name: {"type": "integer"} for name in LINK_STATS_FIELDS})})


def schema_bytes(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


def stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}
