"""Helpers of the wire tests: the schema as the reference of the tick kinds' hand decoders,
and a message of every kind."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from fdir.netem import keys
from fdir.netem import wire as w
from fdir.netem.errors import WireError
from fdir.netem.wire import KINDS, Limits, Message
from fdir.netem.wire.codec import schema_decoder


def by_schema(o: list[Any], lim: Limits) -> Message:
    """The unpacked array through pydantic's strict validation of the model (what every
    kind but the tick's is decoded by)."""
    return schema_decoder(KINDS[o[1]])(o, lim)


def outcome(decoder: Callable[[list[Any], Limits], Message], o: list[Any], lim: Limits
            ) -> Message | str:
    """The message ``decoder`` makes of ``o``, or the reason it refuses it."""
    try:
        return decoder(o, lim)
    except WireError as exc:
        return exc.reason


def every_kind(team: str = "w") -> list[tuple[str | None, Message]]:
    """One message of every kind (robot ids 1..5, dimension 2), each with the key it is
    checked against (None for ProcInfo: a reply, which its asker decodes without one)."""
    y = np.arange(10.0).reshape(5, 2) / 3
    ids = (1, 2, 3, 4, 5)
    return [
        (keys.yhat(team, 2), w.YHat(
            sender=2, seq=41, stamp=0.41, step=41, members=ids, y_hat=y,
            verdicts=((3, (1, 2), (2,)),), heard=(0.4, 0.41, 0.39, 0.4, 0.38), links=(1, 3))),
        (keys.meas(team, 4), w.Measurement(
            seq=3, stamp=0.03, step=3, robot=4, x_m=[0.5, -1.0])),
        (keys.measurements(team), w.Measurements(seq=3, stamp=0.03, step=3, ids=ids, x_m=y)),
        (keys.input_(team, 3), w.Input(sender=3, seq=3, stamp=0.03, step=3, u=[0.1, -0.2])),
        (keys.truth(team), w.Truth(
            seq=3, stamp=0.03, step=3, ids=ids, x=y, phi=np.zeros((5, 2)))),
        (keys.fault(team), w.FaultCommand(
            action="inject", robot=5, stamp=1.7e9,
            fault={"kind": "bias", "t_start": 6.0, "value": [0.1, 0.0]})),
        (keys.fault(team), w.FaultAck(ok=True, message="robot 5: bias from t = 6 s")),
        (keys.net_cmd(team), w.NetCommand(
            changes={"delay": 0.02, "loss": 0.05}, links=("1>2",), stamp=1.7e9)),
        (keys.status(team, 1), w.Status(
            sender=1, seq=50, stamp=10.0, step=1000, robot=1, members=(1, 2, 4, 5),
            isolated=(3,), ratio=[0.1, 0.2, 0.05, 0.3],
            counters={"t": 10.0, "holding": False, "2>1.sent": 999},
            isolations=((3, 9.5),), resizes=((3, 9.6),))),
        (keys.control(team), w.Control(action="start", epoch=1.7e9)),
        (keys.event(team, 1), w.Event(
            sender=1, seq=7, stamp=9.5, kind="isolate", subject=3, t=9.5, members=ids,
            cause="residual")),
        (keys.report(team, 1), w.Report(
            sender=1, stamp=20.0, steps=2, members=(1, 2, 4, 5), isolations=((3, 9.5),),
            resizes=((3, 9.6),), causes=("residual",), notes=(("cut", 4.0, (2, 3)),),
            neighbours=(2, 5), phi_hat=np.ones((2, 2)), lateness=(0.001, 0.004, 0.01),
            rejected={"not_finite": 1}, links={"2>1.sent": 2000})),
        (keys.plant_report(team), w.PlantReport(
            stamp=20.0, ids=(1, 2), x=np.ones((3, 4)), phi=np.zeros((2, 4)))),
        (keys.proc(team, "robot", 2), w.ProcCommand(action="readmit", robot=3, t=12.5)),
        (None, w.ProcInfo(
            sender=2, role="robot", robot=2, pid=4242, host="lab-2", mode="realtime",
            robots=(1, 2, 3), dim=2, dt=0.01, status_hz=5.0, t=3.2, members=(1, 2, 3),
            network="{}", epoch=1.7e9, position=(0.5, -0.25))),
    ]


def plain(msg: Message) -> dict[str, Any]:
    """``msg`` as plain data, as msgpack gives it back: tuples as lists, arrays as nested
    lists of floats (what docs/examples/listen.py prints)."""
    def lists(v: object) -> object:
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, tuple | list):
            return [lists(x) for x in v]
        if isinstance(v, dict):
            return {k: lists(x) for k, x in v.items()}
        return v

    out: dict[str, Any] = {"type": type(msg).__name__}
    out.update({name: lists(getattr(msg, name)) for name in type(msg).model_fields
                if name != "version"})
    return out
