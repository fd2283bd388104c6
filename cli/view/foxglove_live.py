"""`fdir up --foxglove PORT`: the team's channels, live, over the Foxglove WebSocket protocol.

A :class:`FoxgloveBridge` follows a team over any Zenoh session on its router (the one `fdir
up` holds) and logs, on the recording's topics and schemas (cli/record/schema.py):

- from the plant's Truth (``truth_hz``): ``/fdir/team/poses``, ``/fdir/team/desired``,
  ``/fdir/team/scene`` (with each robot's heading when the body has one, and with a radio
  each link coloured by its loss, as the robots' latest Status gives it);
- from each robot's Status (``status_hz``): ``/fdir/robot/<i>/residuals`` (the norms are the
  status's residual/threshold ratios times the thresholds (28) the bridge computes from the
  run's spec), ``/fdir/robot/<i>/state`` (its members only: a Status carries no x, u, phi),
  and ``/fdir/links``;
- from each robot's Events: ``/fdir/events``.

The server is foxglove-sdk's (on 127.0.0.1 only). Zenoh callbacks only build a small dict and
hand it to the SDK's channel, which queues it for the clients: nothing blocks them.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any, Protocol

import foxglove
import numpy as np
from fdir.agents.formation import CentroidPath
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.record import schema as sch
from fdir.cli.record.recording import _Out, team_messages
from fdir.netem import keys
from fdir.netem.wire import Event, Message, Status, Truth
from fdir.netem.zenoh_transport import ZenohTransport
from mcap.writer import CompressionType, Writer


class FoxgloveError(RuntimeError):
    """The Foxglove server could not start (e.g. its port is taken)."""


class LiveSink(Protocol):
    """Where the tap's messages go (any thread may call ``log``)."""

    def log(self, topic: str, schema: dict[str, Any], t_ns: int, data: bytes) -> None: ...

    def close(self) -> None: ...


class FoxgloveSink:
    """foxglove-sdk's WebSocket server on ``host:port`` (0: any free port)."""

    def __init__(self, name: str, port: int, host: str = "127.0.0.1") -> None:
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port,
                                                context=self._ctx)
        except Exception as exc:  # the SDK raises its own error type for a taken port
            raise FoxgloveError(f"cannot serve Foxglove on {host}:{port}: {exc}") from None
        self.port = self.server.port
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()

    def channel(self, topic: str, schema: dict[str, Any]) -> foxglove.Channel:
        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                ch = foxglove.Channel(topic, schema=schema, context=self._ctx)
                self._channels[topic] = ch
            return ch

    def log(self, topic: str, schema: dict[str, Any], t_ns: int, data: bytes) -> None:
        self.channel(topic, schema).log(data, log_time=t_ns)

    def close(self) -> None:
        self.server.stop()


class McapSink:
    """An MCAP file of the live channels (``fdir record``): what a team showed, not what
    each robot used (score and replay need ``--record``)."""

    def __init__(self, path: Path, meta: dict[str, Any]) -> None:
        self.path = path
        self._tmp = path.with_name(path.name + ".part")
        self._f = open(self._tmp, "wb")  # noqa: SIM115 (closed in close())
        self._w = Writer(self._f, compression=CompressionType.ZSTD)
        self._w.start(profile=sch.PROFILE, library="fdir")
        self._out = _Out(self._w)
        self._meta = meta
        self._lock = threading.Lock()
        self.count = 0

    def log(self, topic: str, schema: dict[str, Any], t_ns: int, data: bytes) -> None:
        with self._lock:
            if self._f.closed:
                return
            self._out.put_raw(topic, schema, t_ns, data)
            self.count += 1

    def close(self) -> None:
        with self._lock:
            if self._f.closed:
                return
            self._w.add_metadata("fdir.run", {"run": json.dumps(self._meta)})
            self._w.finish()  # type: ignore[no-untyped-call]
            self._f.close()
            self._tmp.replace(self.path)


class FoxgloveBridge:
    """Follows a team over Zenoh and logs its channels to a :class:`LiveSink`."""

    def __init__(self, transport: ZenohTransport, spec: RunSpec, sink: LiveSink) -> None:
        sc = spec.scenario
        self.spec = spec
        self.ids = sc.ids
        self.dt = sc.dt
        self._path = CentroidPath(sc.path, sc.dim)
        self._formation = sc.formation
        self._dim = sc.dim
        th = spec.resolved_thresholds()
        self._mu = {i: (np.array([th[i].constant[k] for k in self.ids]),
                        np.array([th[i].transient.get(k, 0.0) for k in self.ids]),
                        th[i].decay) for i in self.ids}
        self._lock = threading.Lock()
        self._team: tuple[int, ...] = self.ids
        self._members: dict[int, tuple[int, ...]] = {i: self.ids for i in self.ids}
        self._isolated_at: dict[int, float] = {}
        self._edges = sc.topology().edges
        self._loss: dict[tuple[int, int], float] = {}  # a radio: each link's loss now
        self._epoch_ns: int | None = None
        self.sink = sink
        if isinstance(sink, FoxgloveSink):  # advertise every channel from the start
            for topic, schema in [(sch.T_POSES, sch.POSES_IN_FRAME), (sch.T_DESIRED,
                                  sch.POSES_IN_FRAME), (sch.T_SCENE, sch.SCENE_UPDATE),
                                  (sch.T_EVENTS, sch.EVENT), (sch.T_LINKS, sch.LINKS)]:
                sink.channel(topic, schema)
            for i in self.ids:
                sink.channel(sch.t_residuals(i), sch.RESIDUALS)
                sink.channel(sch.t_state(i), sch.ROBOT_STATE)
        self._schemas: dict[str, dict[str, Any]] = {
            sch.T_POSES: sch.POSES_IN_FRAME, sch.T_DESIRED: sch.POSES_IN_FRAME,
            sch.T_SCENE: sch.SCENE_UPDATE, sch.T_EVENTS: sch.EVENT, sch.T_LINKS: sch.LINKS,
            **{sch.t_residuals(i): sch.RESIDUALS for i in self.ids},
            **{sch.t_state(i): sch.ROBOT_STATE for i in self.ids},
        }
        team = spec.team
        self._subs = [
            transport.subscribe(keys.truth(team), self._on_truth),
            transport.subscribe(keys.all_robots(team, keys.Channel.STATUS), self._on_status),
            transport.subscribe(keys.all_robots(team, keys.Channel.EVENT), self._on_event),
        ]

    def _ns(self, t: float) -> int:
        if self._epoch_ns is None:
            self._epoch_ns = time.time_ns() - round(t * 1e9)
        return self._epoch_ns + round(t * 1e9)

    def _log(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        self.sink.log(topic, self._schemas[topic], self._ns(t),
                      json.dumps(msg, separators=(",", ":")).encode())

    # ---- zenoh-thread callbacks
    def _on_truth(self, _key: str, msg: Message) -> None:
        if not isinstance(msg, Truth) or tuple(msg.ids) != self.ids:
            return
        t = msg.step * self.dt
        x = np.asarray(msg.x, dtype=np.float64).reshape(len(self.ids), self._dim)
        with self._lock:
            team, iso = self._team, dict(self._isolated_at)
            loss = dict(self._loss)
        desired = self._path(t)[0] + self._formation.offsets(len(team), self._dim)
        t_ns = self._ns(t)
        heading = np.asarray(msg.heading) if len(msg.heading) == len(self.ids) else None
        links = [(a, b, loss[(a, b)]) for a, b in self._edges if (a, b) in loss] or None
        for topic, schema, data in team_messages(t_ns, self.ids, x, desired, team, iso, t,
                                                 heading, links):
            self.sink.log(topic, schema, t_ns, data)

    def _on_status(self, _key: str, msg: Message) -> None:
        if not isinstance(msg, Status) or msg.robot not in self._mu:
            return
        t_raw = msg.counters.get("t")
        t = float(t_raw) if isinstance(t_raw, int | float) else msg.step * self.dt
        c, a, decay = self._mu[msg.robot]
        mu_all = c + a * math.exp(-decay * t)
        col = {r: p for p, r in enumerate(self.ids)}
        norm: list[float | None] = [None] * len(self.ids)
        thr: list[float | None] = [None] * len(self.ids)
        ratio: list[float | None] = [None] * len(self.ids)
        for q, k in enumerate(msg.members):
            p = col.get(k)
            if p is None or q >= len(msg.ratio):
                continue
            rv = float(msg.ratio[q])
            ratio[p], thr[p], norm[p] = rv, float(mu_all[p]), rv * float(mu_all[p])
        with self._lock:
            self._members[msg.robot] = tuple(msg.members)
            healthy = [i for i in self.ids if i not in self._isolated_at]
            ref = min(healthy) if healthy else self.ids[0]
            self._team = self._members.get(ref, self.ids)
        self._log(sch.t_residuals(msg.robot), t, {
            "t": t, "robot": msg.robot, "robots": list(self.ids), "norm": norm,
            "threshold": thr, "ratio": ratio})
        self._log(sch.t_state(msg.robot), t, {  # what a Status says of the robot's state
            "t": t, "robot": msg.robot, "members": list(msg.members),
            "members_text": sch.members_text(list(msg.members))})
        links = {k: v for k, v in msg.counters.items() if ">" in k}
        if links:
            self._log(sch.T_LINKS, t, {"t": t, "links": links})
        for name, v in links.items():
            link, _, field = name.rpartition(".")
            src, _, dst = link.partition(">")
            if field == "loss" and isinstance(v, int | float) and src.isdigit() and dst.isdigit():
                lo, hi = sorted((int(src), int(dst)))
                with self._lock:
                    self._loss[(lo, hi)] = float(v)

    def _on_event(self, _key: str, msg: Message) -> None:
        if not isinstance(msg, Event):
            return
        if msg.kind == "isolate":
            with self._lock:
                self._isolated_at[msg.subject] = min(msg.t, self._isolated_at.get(
                    msg.subject, math.inf))
        self._log(sch.T_EVENTS, msg.t, {"t": msg.t, "kind": msg.kind, "by": msg.sender,
                                        "subject": msg.subject, "members": list(msg.members)})

    def close(self) -> None:
        for s in self._subs:
            s.close()
        self.sink.close()
