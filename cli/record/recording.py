"""A run's recording: one object in memory (:class:`Recording`), one MCAP file on disk.

``write_mcap(path, rec)`` writes it with foxglove-sdk's MCAP writer (lz4 chunks, indexed,
every channel with its JSON schema); ``read_mcap(path)`` gives it back as arrays, bit for bit
(``fdir score``, ``fdir replay``, ``fdir plot``); ``read_channels(path)`` gives any channel as
arrays per field (the small reading API for users' own analysis).
"""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import foxglove
import numpy as np
import orjson
from fdir.agents.brain import Isolation, Note, Resize, Thresholds
from fdir.agents.formation import CentroidPath
from fdir.cli.engine.result import RunResult
from fdir.cli.engine.trace import RobotTrace, RunTrace
from fdir.cli.record import schema as sch
from fdir.cli.scenario.build import Streams, thresholds_from_table
from fdir.cli.scenario.model import Scenario, validate_scenario
from fdir.netem.radio import RadioChannel
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from mcap.reader import make_reader
from mcap.writer import Writer
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
AnyArray = NDArray[Any]
FORMAT_VERSION = 2  # 2: the arrays as fdir/arrays.bin (pack_arrays); 1: as fdir/arrays.npz
READS_FORMATS = (1, 2)


class RecordingError(ValueError):
    """A file that is not an fdir recording, or one that is damaged or incomplete."""


@dataclass
class Recording:
    scenario: Scenario
    mode: str
    seed: int
    thresholds: tuple[tuple[float, ...], ...]
    thresholds_source: str
    x: FloatArray  # (steps + 1, N, n) truth
    phi: FloatArray  # (steps, N, n) the plant's fault after step k
    robots: dict[int, RobotTrace]
    isolations: list[Isolation]
    resizes: list[Resize]
    final_members: dict[int, tuple[int, ...]]
    team_members: list[tuple[float, tuple[int, ...]]]
    links: dict[str, dict[str, int]]
    wall_s: float
    lateness: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    link_samples: list[tuple[float, dict[str, dict[str, int]]]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)
    network: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    summary: dict[str, Any] | None = None
    epoch_ns: int = 0
    complete: bool = True  # False: a run stopped early or a part was missing (see notes)
    notes: list[str] = field(default_factory=list)
    brain_notes: list[Note] = field(default_factory=list)  # the run's Notes (RunResult.notes)
    final_neighbours: dict[int, tuple[int, ...]] = field(default_factory=dict)
    stopped_at: float | None = None
    heading: FloatArray | None = None  # (steps + 1, N) true headings, a body with one

    @property
    def ids(self) -> tuple[int, ...]:
        return self.scenario.ids

    @property
    def dt(self) -> float:
        return self.scenario.dt

    @property
    def steps(self) -> int:
        return int(self.phi.shape[0])

    def thresholds_by_robot(self) -> dict[int, Thresholds]:
        sc = self.scenario
        out = thresholds_from_table(sc, sc.topology(), self.thresholds)
        return {i: Thresholds(t.constant, t.transient, t.decay, self.thresholds_source)
                for i, t in out.items()}

    def threshold_series(self, robot: int, times: FloatArray) -> FloatArray:
        """mu_k(t) of (28) for robot ``robot`` about every team member, (len(times), N)."""
        th = self.thresholds_by_robot()[robot]
        c = np.array([th.constant[k] for k in self.ids])
        a = np.array([th.transient.get(k, 0.0) for k in self.ids])
        out: FloatArray = c[None, :] + a[None, :] * np.exp(-th.decay * times)[:, None]
        return out

    def team_at(self, t: float) -> tuple[int, ...]:
        team = self.team_members[0][1]
        for when, members in self.team_members:
            if when <= t + 1e-9:
                team = members
        return team

    def to_result(self) -> RunResult:
        """The RunResult the run's summary was made from (for ``fdir score``)."""
        sc = self.scenario
        comp = {
            f.robot: f.t_start + 5.0
            for f in sc.faults
            if sc.expect(f) == "compensate" and f.kind != "sensor_bias"
        }
        row = {r: p for p, r in enumerate(self.ids)}
        phi_err = {}
        for r, t_from in comp.items():
            est = self.robots[r].phi_hat
            m = min(len(est), self.steps)
            phi_err[r] = (t_from, est[:m] - self.phi[:m, row[r]])
        return RunResult(
            scenario=sc, seed=self.seed, ids=self.ids,
            times=np.arange(self.x.shape[0], dtype=np.float64) * sc.dt, x=self.x,
            isolations=list(self.isolations), resizes=list(self.resizes),
            final_members=dict(self.final_members), phi_err=phi_err,
            team_members=list(self.team_members), wall_s=self.wall_s,
            link_counters=self.links, thresholds_source=self.thresholds_source,
            lateness=dict(self.lateness), notes=list(self.brain_notes),
            final_neighbours=dict(self.final_neighbours), stopped_at=self.stopped_at,
        )


def table_of(thresholds: dict[int, Thresholds], ids: tuple[int, ...]) -> tuple[
        tuple[float, ...], ...]:
    return tuple(tuple(thresholds[i].constant[k] for k in ids) for i in ids)


def scenario_faults(sc: Scenario) -> list[dict[str, Any]]:
    return [
        {"t": f.t_start, "robot": f.robot, "kind": f.kind.value, "label": f.label,
         "t_start": f.t_start, "t_end": f.t_end, "expect": sc.expect(f)}
        for f in sc.faults
    ]  # the same rows as cli/record/parts.py's fault_rows


def from_inprocess(sc: Scenario, res: RunResult, trace: RunTrace,
                   thresholds: dict[int, Thresholds]) -> Recording:
    return Recording(
        scenario=sc, mode="inprocess", seed=res.seed, thresholds=table_of(thresholds, res.ids),
        thresholds_source=res.thresholds_source, x=res.x, phi=trace.phi,
        robots={i: t.trimmed() for i, t in trace.robots.items()},
        isolations=list(res.isolations), resizes=list(res.resizes),
        final_members=dict(res.final_members), team_members=list(res.team_members),
        links=res.link_counters, wall_s=res.wall_s, lateness=dict(res.lateness),
        link_samples=list(trace.links), faults=scenario_faults(sc),
        network=[(0.0, sc.network.model_dump(mode="json"))], epoch_ns=time.time_ns(),
        brain_notes=list(res.notes), final_neighbours=dict(res.final_neighbours),
        stopped_at=res.stopped_at, heading=res.heading,
    )


# ------------------------------------------------------------------------------- writing
ARRAYS = "fdir/arrays.bin"  # format 2 (ARRAYS_MEDIA below)
ARRAYS_NPZ = "fdir/arrays.npz"  # format 1, the same arrays as a .npz (still read)
ARRAYS_MEDIA = "application/x-fdir-arrays"
_INT32 = np.iinfo(np.int32)


def _arrays(rec: Recording) -> bytearray:
    arrays: dict[str, AnyArray] = {"x": rec.x, "phi": rec.phi}
    if rec.heading is not None:
        arrays["heading"] = rec.heading
    for i, tr in rec.robots.items():
        for name, a in tr.to_npz().items():
            arrays[f"robot{i}/{name}"] = a
    return pack_arrays(arrays)


def pack_arrays(arrays: dict[str, AnyArray]) -> bytearray:
    """Named arrays as one buffer (the ``fdir/arrays.bin`` attachment), made with one copy
    of each array: an unsigned 64-bit little-endian header length L, L bytes of JSON
    (``{"arrays": [[name, stored dtype, shape, offset, dtype], ...]}``, space-padded to a
    multiple of 8), then each array's bytes in C order, little-endian, at ``offset`` from
    the end of the header (a multiple of 8, so every array can be read in place).

    An int64 array whose values all fit in int32 is stored as int32 (the inbox steps: a
    tenth of the file) and read back as int64. Floats are stored as they are (exact)."""
    entries: list[tuple[str, AnyArray, np.dtype[Any], int]] = []
    head: list[list[Any]] = []
    off = 0
    for name, a in arrays.items():
        a = np.asarray(a)
        if a.dtype.kind not in "biuf":
            raise ValueError(f"array {name!r}: dtype {a.dtype} cannot be stored")
        stored = a.dtype.newbyteorder("<")
        if (a.dtype == np.int64 and a.size and _INT32.min <= int(a.min())
                and int(a.max()) <= _INT32.max):
            stored = np.dtype("<i4")
        entries.append((name, a, stored, off))
        head.append([name, stored.str, list(a.shape), off, a.dtype.newbyteorder("<").str])
        off += -(-a.size * stored.itemsize // 8) * 8
    header = json.dumps({"arrays": head}, separators=(",", ":")).encode()
    hlen = -(-len(header) // 8) * 8
    base = 8 + hlen
    buf = bytearray(base + off)
    buf[:8] = hlen.to_bytes(8, "little")
    buf[8:base] = header.ljust(hlen)
    for _name, a, stored, o in entries:
        if a.size:
            np.frombuffer(buf, dtype=stored, count=a.size, offset=base + o).reshape(
                a.shape)[...] = a
    return buf


def unpack_arrays(data: bytes | bytearray) -> dict[str, AnyArray]:
    """The arrays of :func:`pack_arrays` (writable, each in its own dtype)."""
    buf = bytearray(data)  # one copy: the arrays below are views of it, writable
    if len(buf) < 8:
        raise ValueError(f"{len(buf)} bytes, too short for the header")
    hlen = int.from_bytes(buf[:8], "little")
    base = 8 + hlen
    if base > len(buf):
        raise ValueError(f"a header of {hlen} bytes in {len(buf)}")
    head = json.loads(bytes(buf[8:base]))
    out: dict[str, AnyArray] = {}
    for name, stored, shape, off, dtype in head["arrays"]:
        if not all(isinstance(v, int) and v >= 0 for v in [*shape, off]):
            raise ValueError(f"array {name!r}: shape {shape}, offset {off}")
        count = math.prod(shape)
        if count:
            a = np.frombuffer(buf, dtype=stored, count=count, offset=base + off).reshape(shape)
        else:
            a = np.empty(shape, dtype=stored)
        out[str(name)] = a if a.dtype == np.dtype(dtype) else a.astype(dtype)
    return out


def _unarrays(data: bytes, packed: bool = True) -> tuple[
        FloatArray, FloatArray, dict[int, RobotTrace], FloatArray | None]:
    """x, phi, every robot's trace and the headings (None: the body has none) from the
    attachment (``packed``: ``fdir/arrays.bin``, else a format-1 ``fdir/arrays.npz``)."""
    if packed:
        z: Mapping[str, AnyArray] = unpack_arrays(data)
    else:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            z = {name: npz[name] for name in npz.files}
    x = np.asarray(z["x"], dtype=np.float64)
    phi = np.asarray(z["phi"], dtype=np.float64)
    heading = np.asarray(z["heading"], dtype=np.float64) if "heading" in z else None
    per: dict[int, dict[str, AnyArray]] = {}
    for name in z:
        if name.startswith("robot"):
            head, field_name = name.split("/", 1)
            per.setdefault(int(head[5:]), {})[field_name] = z[name]
    return x, phi, {i: RobotTrace.from_npz(d) for i, d in sorted(per.items())}, heading


def _vec3(v: Iterable[float]) -> dict[str, float]:
    xs = [float(a) for a in v][:3]
    xs += [0.0] * (3 - len(xs))
    return {"x": xs[0], "y": xs[1], "z": xs[2]}


_IDENT = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _pose(v: Iterable[float]) -> dict[str, Any]:
    return {"position": _vec3(v), "orientation": _IDENT}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _nums(a: AnyArray) -> list[float | None]:
    out: list[float | None] = a.tolist()
    if not np.isfinite(a).all():  # JSON has no NaN: a non-member's entry is null
        out = [v if v is not None and math.isfinite(v) else None for v in out]
    return out


HEALTHY = _color(0.12, 0.47, 0.71)
FAULTY = _color(0.84, 0.15, 0.16)
EXCLUDED = _color(0.5, 0.5, 0.5, 0.6)
DESIRED = _color(0.17, 0.63, 0.17, 0.5)


Log = Callable[[bytes, int], None]  # (message data, log time in ns)


class _Sink(Protocol):
    """Where the readable channels go: :class:`_SdkOut` (``write_mcap``) or :class:`_Out`
    (the mcap library's writer, for ``fdir record``)."""

    def logger(self, topic: str, schema: dict[str, Any]) -> Log: ...

    def put(self, topic: str, schema: dict[str, Any], t_ns: int, msg: dict[str, Any]) -> None:
        ...

    def put_raw(self, topic: str, schema: dict[str, Any], t_ns: int, data: bytes) -> None: ...


class _Out:
    """The mcap library's :class:`Writer` (pure Python: ``fdir record``'s live channels)."""

    def __init__(self, w: Writer) -> None:
        self.w = w
        self.ids: dict[str, int] = {}
        self.schemas: dict[str, int] = {}
        self.seq: dict[int, int] = {}

    def channel(self, topic: str, schema: dict[str, Any]) -> int:
        ch = self.ids.get(topic)
        if ch is None:
            name = schema["title"]
            sid = self.schemas.get(name)
            if sid is None:
                sid = self.w.register_schema(name, "jsonschema", sch.schema_bytes(schema))
                self.schemas[name] = sid
            ch = self.w.register_channel(topic, "json", sid)
            self.ids[topic] = ch
        return ch

    def logger(self, topic: str, schema: dict[str, Any]) -> Log:
        def log(data: bytes, t_ns: int) -> None:
            self.put_raw(topic, schema, t_ns, data)
        return log

    def put(self, topic: str, schema: dict[str, Any], t_ns: int, msg: dict[str, Any]) -> None:
        self.put_raw(topic, schema, t_ns, orjson.dumps(msg, option=_ORJSON))

    def put_raw(self, topic: str, schema: dict[str, Any], t_ns: int, data: bytes) -> None:
        ch = self.channel(topic, schema)
        n = self.seq.get(ch, 0)
        self.seq[ch] = n + 1
        self.w.add_message(ch, t_ns, data, t_ns, n)


class _SdkOut:
    """foxglove-sdk's MCAP writer (Rust): a message costs one call into it, about a third of
    the mcap library's pure-Python ``add_message`` (measured Dec 13: 6,400 messages in 15 ms
    against 32 ms), and the 16 MB attachment is written without the library's three copies
    (15 against 32 to 53 ms). Its own :class:`foxglove.Context`: no other sink (a live
    server in the same process) sees these channels. Each channel numbers its messages
    from 1 (``sequence``), and publish time = log time, as before."""

    def __init__(self, w: foxglove.MCAPWriter, ctx: foxglove.Context) -> None:
        self.w = w
        self.ctx = ctx
        self.schemas: dict[str, foxglove.Schema] = {}
        self.logs: dict[str, Log] = {}
        self.channels: list[foxglove.Channel] = []

    def logger(self, topic: str, schema: dict[str, Any]) -> Log:
        log = self.logs.get(topic)
        if log is None:
            name = schema["title"]
            sdk_schema = self.schemas.get(name)
            if sdk_schema is None:
                sdk_schema = self.schemas[name] = foxglove.Schema(
                    name=name, encoding="jsonschema", data=sch.schema_bytes(schema))
            ch = foxglove.Channel(topic, schema=sdk_schema, message_encoding="json",
                                  context=self.ctx)
            self.channels.append(ch)
            log = self.logs[topic] = ch.base.log
        return log

    def put(self, topic: str, schema: dict[str, Any], t_ns: int, msg: dict[str, Any]) -> None:
        self.logger(topic, schema)(orjson.dumps(msg, option=_ORJSON), t_ns)

    def put_raw(self, topic: str, schema: dict[str, Any], t_ns: int, data: bytes) -> None:
        self.logger(topic, schema)(data, t_ns)

    def close(self) -> None:
        for ch in self.channels:
            ch.close()


_ENC = json.JSONEncoder(separators=(",", ":"))  # json.dumps(..., separators=...) without
# building an encoder per call
# orjson for whole messages: keys as json writes them (an int key becomes a string), numpy
# numbers too, NaN as null (json would write NaN, which is not JSON).
_ORJSON = orjson.OPT_NON_STR_KEYS | orjson.OPT_SERIALIZE_NUMPY


def _json_numbers(a: AnyArray) -> str:
    """``a`` as JSON arrays of numbers (nested like ``a``), NaN and infinities as null, each
    number the shortest text that reads back as the same float64 (orjson: about 15 times
    faster than ``json`` for the per-row numbers, which dominate writing a recording)."""
    return orjson.dumps(np.ascontiguousarray(a, dtype=np.float64),
                        option=orjson.OPT_SERIALIZE_NUMPY).decode()


def _rows_inner(a: AnyArray) -> list[str]:
    """Each row of ``a`` (any shape past the first axis, flattened) as the inside of a JSON
    array (``1.0,2.5``); NaN and infinities become null. One encoder call for the array."""
    n = a.shape[0]
    if not n:
        return []
    flat = a.reshape(n, -1)
    if not flat.shape[1]:
        return [""] * n
    return _json_numbers(flat)[2:-2].split("],[")


def _rows_json(a: AnyArray) -> list[str]:
    """Each row of ``a`` (any shape past the first axis) as a JSON array; NaN becomes null."""
    return [f"[{r}]" for r in _rows_inner(a)]


def _nested_rows(a: AnyArray) -> list[str]:
    """Each ``a[k]`` of a (rows, m, n) array as nested JSON arrays, NaN as null."""
    rows, m, n = a.shape
    if not rows:
        return []
    if not m or not n:
        return [_ENC.encode(v) for v in a.tolist()]
    return [f"[[{r}]]" for r in _json_numbers(a)[3:-3].split("]],[[")]


def _meta(rec: Recording) -> dict[str, Any]:
    return {
        "format": FORMAT_VERSION,
        "scenario": rec.scenario.model_dump(mode="json"),
        "mode": rec.mode, "seed": rec.seed,
        "thresholds": [list(r) for r in rec.thresholds],
        "thresholds_source": rec.thresholds_source,
        "isolations": [[d.by, d.robot, d.t, d.cause] for d in rec.isolations],
        "brain_notes": [[n.by, n.kind, list(n.robots), n.t] for n in rec.brain_notes],
        "final_neighbours": {str(i): list(v) for i, v in rec.final_neighbours.items()},
        "stopped_at": rec.stopped_at,
        "resizes": [[z.by, z.removed, z.t, list(z.members)] for z in rec.resizes],
        "final_members": {str(i): list(m) for i, m in rec.final_members.items()},
        "team_members": [[t, list(m)] for t, m in rec.team_members],
        "links": rec.links, "wall_s": rec.wall_s,
        "lateness": {str(i): list(v) for i, v in rec.lateness.items()},
        "summary": rec.summary, "epoch_ns": rec.epoch_ns, "steps": rec.steps,
        "complete": rec.complete, "notes": rec.notes,
    }


def write_mcap(path: Path | str, rec: Recording, display_hz: float = sch.DISPLAY_HZ) -> None:
    """Write ``rec`` as one MCAP file (written to a temporary name, then moved)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    # lz4 chunks: the readable channels are 5.3 MB of JSON; zstd made them 0.15 MB but
    # cost 5 to 10 ms more CPU per recording than lz4 (0.7 MB; none: 5 ms less than
    # lz4, for 5.3 MB). The arrays' attachment is not compressed.
    ctx = foxglove.Context()
    w = foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx, writer_options=MCAPWriteOptions(
        compression=MCAPCompression.Lz4, profile=sch.PROFILE))
    out = _SdkOut(w, ctx)
    try:
        _write_all(out, rec, display_hz)
        w.write_metadata("fdir.run", {"run": json.dumps(_meta(rec))})
    finally:
        out.close()
        w.close()
    tmp.replace(path)


def _write_all(out: _SdkOut, rec: Recording, display_hz: float) -> None:
    dt = rec.dt
    e0 = rec.epoch_ns

    def ns(t: float) -> int:
        return e0 + round(t * 1e9)

    steps = rec.steps
    # The per-step arrays, exact (score and replay need them bit for bit): one attachment,
    # uncompressed (pack_arrays: little-endian float64 / int32 / int64), not a channel:
    # Foxglove has no use for them and a JSON message per step would cost more than the
    # run itself. (Not a .npz: its zip layer cost a quarter of writing the file.)
    # The SDK takes a bytearray as it is (no copy of ~16 MB; a memoryview it would iterate).
    out.w.attach(log_time=ns(0.0), create_time=rec.epoch_ns, name=ARRAYS,
                 media_type=ARRAYS_MEDIA, data=_arrays(rec))  # type: ignore[arg-type]
    # Events, faults, network, links.
    for d in rec.isolations:
        out.put(sch.T_EVENTS, sch.EVENT, ns(d.t), {"t": d.t, "kind": "isolate", "by": d.by,
                                              "subject": d.robot, "members": []})
    for z in rec.resizes:
        out.put(sch.T_EVENTS, sch.EVENT, ns(z.t), {"t": z.t, "kind": "resize", "by": z.by,
                                              "subject": z.removed, "members": list(z.members)})
    for i, tr in rec.robots.items():
        if tr.t_fault is not None:
            out.put(sch.T_EVENTS, sch.EVENT, ns(tr.t_fault), {
                "t": tr.t_fault, "kind": "local_fault", "by": i, "subject": i, "members": []})
    for f in rec.faults:
        out.put(sch.T_FAULTS, sch.FAULT, ns(float(f["t"])), f)
    for t, cfg in rec.network:
        out.put(sch.T_NETWORK, sch.NETWORK, ns(t), {"t": t, "config": cfg})
    for t, links in rec.link_samples:
        out.put(sch.T_LINKS, sch.LINKS, ns(t), {"t": t, "links": links})
    out.put(sch.T_LINKS, sch.LINKS, ns(steps * dt), {"t": steps * dt, "links": rec.links})
    _write_display(out, rec, display_hz, ns)


_Q = '"orientation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}'


def _p3(v: list[float]) -> str:
    x = v[0]
    y = v[1] if len(v) > 1 else 0.0
    z = v[2] if len(v) > 2 else 0.0
    return f'{{"x":{x!r},"y":{y!r},"z":{z!r}}}'


def _p3_rows(a: FloatArray) -> list[str]:
    """``_p3`` of every row of ``a`` (rows, n), the numbers formatted in one call."""
    rows, dim = a.shape
    if not rows:
        return []
    nums = _json_numbers(a.ravel())[1:-1].split(",")
    zero = ["0.0"] * rows
    xs = nums[0::dim]
    ys = nums[1::dim] if dim > 1 else zero
    zs = nums[2::dim] if dim > 2 else zero
    return [f'{{"x":{x},"y":{y},"z":{z}}}' for x, y, z in zip(xs, ys, zs, strict=True)]


def _pose_json(v: list[float]) -> str:
    return f'{{"position":{_p3(v)},{_Q}}}'


def _color_json(c: dict[str, float]) -> str:
    return f'{{"r":{c["r"]!r},"g":{c["g"]!r},"b":{c["b"]!r},"a":{c["a"]!r}}}'


_COLOURS = {"healthy": _color_json(HEALTHY), "faulty": _color_json(FAULTY),
            "excluded": _color_json(EXCLUDED), "desired": _color_json(DESIRED),
            "text": _color_json(_color(0, 0, 0))}
_SIZE_ROBOT = '{"x":0.08,"y":0.08,"z":0.08}'
_SIZE_SLOT = '{"x":0.04,"y":0.04,"z":0.04}'
LABEL_OFFSET = 0.07  # m: a robot's id is drawn this far from it on every axis


def team_messages(
    t_ns: int, ids: tuple[int, ...], x: FloatArray, desired: FloatArray, team: tuple[int, ...],
    isolated_at: dict[int, float], t: float, heading: FloatArray | None = None,
    links: list[tuple[int, int, float]] | None = None,
) -> list[tuple[str, dict[str, Any], bytes]]:
    """The team's readable messages at one instant, as JSON: true poses, desired poses, the
    3D scene (robots coloured healthy / isolated / excluded, their ids, the desired polygon;
    with ``heading`` an arrow along each robot's heading, with ``links`` (a, b, loss) each
    link coloured by its loss, :func:`loss_colour`). Written as text templates: these are
    the most numerous large messages of a recording."""
    extra = scene_extras(ids, x, heading, links)
    return _team_json(t_ns, ids, _p3_rows(x), _p3_rows(desired), _p3_rows(x + LABEL_OFFSET),
                      team, isolated_at, t, extra)


def loss_colour(loss: float) -> dict[str, float]:
    """A link's colour by its loss: green (none), yellow (half), red (all)."""
    p = min(1.0, max(0.0, loss))
    return _color(min(1.0, 2.0 * p), min(1.0, 2.0 * (1.0 - p)), 0.0)


def scene_extras(ids: tuple[int, ...], x: FloatArray, heading: FloatArray | None,
                 links: list[tuple[int, int, float]] | None) -> tuple[str, str]:
    """The scene's heading arrows and loss-coloured link lines as JSON list items
    (``arrows``, ``lines``), "" where there are none."""
    arrows: list[str] = []
    if heading is not None:
        colour = _COLOURS["text"]
        for r, (px, py, *_rest), th in zip(ids, x.tolist(), heading.tolist(), strict=True):
            del r
            q = f'"orientation":{{"x":0.0,"y":0.0,"z":{math.sin(th / 2)!r},"w":{math.cos(th / 2)!r}}}'
            arrows.append(f'{{"pose":{{"position":{_p3([px, py])},{q}}},"shaft_length":0.06,'
                          f'"shaft_diameter":0.012,"head_length":0.03,"head_diameter":0.03,'
                          f'"color":{colour}}}')
    lines: list[str] = []
    if links:
        row = {r: p for p, r in enumerate(ids)}
        xl = x.tolist()
        for a, b, loss in links:
            pts = f"{_p3(xl[row[a]])},{_p3(xl[row[b]])}"
            lines.append(f'{{"type":0,"pose":{_ORIGIN_POSE},"thickness":3.0,'
                         f'"scale_invariant":true,"points":[{pts}],'
                         f'"color":{_color_json(loss_colour(loss))},"colors":[],"indices":[]}}')
    return ",".join(arrows), ",".join(lines)


def _team_json(
    t_ns: int, ids: tuple[int, ...], xs: list[str], ds: list[str], labels: list[str],
    team: tuple[int, ...], isolated_at: dict[int, float], t: float,
    extra: tuple[str, str] = ("", ""),
) -> list[tuple[str, dict[str, Any], bytes]]:
    """:func:`team_messages` from the positions already formatted (``_p3`` strings);
    ``extra``: :func:`scene_extras`'s arrows and link lines."""
    stamp = sch.stamp(t_ns)
    ts = f'{{"sec":{stamp["sec"]},"nsec":{stamp["nsec"]}}}'
    poses_l = [f'{{"position":{v},{_Q}}}' for v in xs]
    dposes_l = [f'{{"position":{v},{_Q}}}' for v in ds]
    spheres, texts = [], []
    for r, pose, label in zip(ids, poses_l, labels, strict=True):
        colour = ("excluded" if r not in team else
                  "faulty" if isolated_at.get(r, math.inf) <= t else "healthy")
        spheres.append(f'{{"pose":{pose},"size":{_SIZE_ROBOT},"color":{_COLOURS[colour]}}}')
        texts.append(f'{{"pose":{{"position":{label},{_Q}}},"billboard":true,"font_size":14.0,'
                     f'"scale_invariant":true,"color":{_COLOURS["text"]},"text":"{r}"}}')
    desired_colour = _COLOURS["desired"]
    cubes = ",".join(f'{{"pose":{v},"size":{_SIZE_SLOT},"color":{desired_colour}}}'
                     for v in dposes_l)
    points = ",".join(ds)
    line = (f'{{"type":1,"pose":{_ORIGIN_POSE},"thickness":2.0,'
            f'"scale_invariant":true,"points":[{points}],"color":{desired_colour},'
            '"colors":[],"indices":[]}')
    arrows, links = extra
    lines = f"{line},{links}" if links else line
    entity = (f'{{"timestamp":{ts},"frame_id":"{sch.FRAME}","id":"team",'
              '"lifetime":{"sec":0,"nsec":0},"frame_locked":false,"metadata":[],'
              f'"arrows":[{arrows}],'
              f'"cubes":[{cubes}],"spheres":[{",".join(spheres)}],"cylinders":[],'
              f'"lines":[{lines}],"triangles":[],"texts":[{",".join(texts)}],"models":[]}}')
    head = f'{{"timestamp":{ts},"frame_id":"{sch.FRAME}","poses":['
    return [
        (sch.T_POSES, sch.POSES_IN_FRAME, (head + ",".join(poses_l) + "]}").encode()),
        (sch.T_DESIRED, sch.POSES_IN_FRAME, (head + ",".join(dposes_l) + "]}").encode()),
        (sch.T_SCENE, sch.SCENE_UPDATE, f'{{"deletions":[],"entities":[{entity}]}}'.encode()),
    ]


_ORIGIN_POSE = _pose_json([0.0, 0.0, 0.0])


def radio_series(rec: Recording, ks: list[int]) -> tuple[
        list[tuple[int, int]], FloatArray, FloatArray] | None:
    """With a radio: the topology's links, and each one's distance (m) and loss (the PER)
    at the steps ``ks`` (K, links), from the recorded true positions (the radio is a
    function of them and the run's seed: the run's own values); None without one."""
    sc = rec.scenario
    if sc.network.radio is None:
        return None
    ch = RadioChannel(sc.network.radio, Streams.from_seed(rec.seed).net_seed)
    edges = list(sc.topology().edges)
    dist = np.full((len(ks), len(edges)), np.nan)
    loss = np.full((len(ks), len(edges)), np.nan)
    for q, k in enumerate(ks):
        ch.positions.update(k, rec.ids, rec.x[k])
        for e, (a, b) in enumerate(edges):
            st = ch.state(a, b)
            if st is not None:
                dist[q, e], loss[q, e] = st
    return edges, dist, loss


def _link_losses(rec: Recording, ks: list[int]) -> list[list[tuple[int, int, float]]]:
    """:func:`radio_series`'s losses as the scene's (a, b, loss) per step; [] without one."""
    series = radio_series(rec, ks)
    if series is None:
        return []
    edges, _dist, loss = series
    return [[(a, b, float(loss[q, e])) for e, (a, b) in enumerate(edges)]
            for q in range(len(ks))]


def _write_display(out: _Sink, rec: Recording, display_hz: float, ns: Any) -> None:
    """The readable channels, decimated: what Foxglove shows (and ``read_channels`` gives).

    Numbers are formatted a whole array at a time (one JSON encoder call per array, split
    into rows), and each message is a text template of those pieces."""
    sc, ids, dt = rec.scenario, rec.ids, rec.dt
    every = max(1, round(1.0 / (display_hz * dt)))
    ks = np.arange(0, rec.steps, every)
    if not len(ks):
        return
    path = CentroidPath(sc.path, sc.dim)
    col = {r: p for p, r in enumerate(ids)}
    isolated_at: dict[int, float] = {}
    for d in rec.isolations:
        isolated_at[d.robot] = min(d.t, isolated_at.get(d.robot, math.inf))
    n_rob, dim = len(ids), sc.dim
    kl = ks.tolist()
    teams = [rec.team_at(k * dt) for k in kl]
    offsets: dict[int, FloatArray] = {}
    desired = np.empty((len(kl), n_rob, dim))
    for q, (k, team) in enumerate(zip(kl, teams, strict=True)):
        off = offsets.get(len(team))
        if off is None:
            off = offsets[len(team)] = sc.formation.offsets(len(team), dim)
        desired[q, : len(team)] = path(k * dt)[0] + off
    xk = rec.x[ks]
    xs = _p3_rows(xk.reshape(-1, dim))
    labels = _p3_rows((xk + LABEL_OFFSET).reshape(-1, dim))
    ds = _p3_rows(desired.reshape(-1, dim))
    losses = _link_losses(rec, kl)
    for q, (k, team) in enumerate(zip(kl, teams, strict=True)):
        t = k * dt
        t_ns = ns(t)
        a, b = q * n_rob, (q + 1) * n_rob
        heading = rec.heading[k] if rec.heading is not None else None
        extra = (scene_extras(ids, xk[q], heading, losses[q])
                 if heading is not None or losses else ("", ""))
        for topic, schema, data in _team_json(t_ns, ids, xs[a:b], ds[a:a + len(team)],
                                              labels[a:b], team, isolated_at, t, extra):
            out.put_raw(topic, schema, t_ns, data)
    # Per robot: every field of every tick as ready JSON fragments.
    ids_json = _ENC.encode(list(ids))
    members_json: dict[tuple[int, ...], str] = {}
    rstride = max(1, round(1.0 / (sch.ROBOT_HZ * dt)))
    ticks: list[tuple[str, int, str]] = []  # per tick: t as JSON, its log time, the members
    for k in range(0, rec.steps, rstride):  # the same for every robot: made once
        t = k * dt
        team = rec.team_at(t)
        members = members_json.get(team)
        if members is None:
            members = members_json[team] = (f'{_ENC.encode(list(team))},"members_text":'
                                             f'{_ENC.encode(sch.members_text(team))}')
        ticks.append((repr(t), ns(t), members))
    for i, tr in rec.robots.items():
        p = col[i]
        kk = np.arange(0, min(tr.count, rec.steps), rstride)
        if not len(kk):
            continue
        r = tr.residual[kk]
        norm = np.sqrt((r * r).sum(axis=2))
        m = rec.threshold_series(i, kk.astype(np.float64) * dt)
        n0, n1, n2 = (_rows_inner(a) for a in (norm, m, norm / m))
        s0, s1, s2, s3, s4 = (_rows_inner(a) for a in (
            rec.x[kk, p], tr.x_m[kk], tr.u[kk], rec.phi[kk, p], tr.phi_hat[kk]))
        t_res, t_state = sch.t_residuals(i), sch.t_state(i)
        res_head, state_head = f',"robot":{i},"robots":{ids_json},"norm":[', f',"robot":{i},"x":['
        log_res, log_state = out.logger(t_res, sch.RESIDUALS), out.logger(t_state,
                                                                           sch.ROBOT_STATE)
        for n in range(len(kk)):
            t_json, t_ns, members = ticks[n]
            log_res((
                f'{{"t":{t_json}{res_head}{n0[n]}],"threshold":[{n1[n]}],"ratio":[{n2[n]}]}}'
            ).encode(), t_ns)
            log_state((
                f'{{"t":{t_json}{state_head}{s0[n]}],"x_m":[{s1[n]}],"u":[{s2[n]}],'
                f'"phi":[{s3[n]}],"phi_hat":[{s4[n]}],"members":{members}}}').encode(), t_ns)
    est_stride = max(1, round(1.0 / (sch.ESTIMATE_HZ * dt)))
    for i, tr in rec.robots.items():
        stride = max(1, est_stride // tr.est_every)
        qs = np.arange(0, tr.x_hat.shape[0], stride)
        qs = qs[(qs * tr.est_every < tr.count) & (qs * tr.est_every < rec.x.shape[0])]
        if not len(qs):
            continue
        kk = qs * tr.est_every
        xh = tr.x_hat[qs]
        err = np.sqrt(((xh - rec.x[kk]) ** 2).sum(axis=2))
        es = _rows_inner(err)
        # x_hat is (members, n) in the JSON: nested rows; a non-member's numbers are null.
        xrows = _nested_rows(xh)
        log_est = out.logger(sch.t_estimate(i), sch.ESTIMATE)
        for n, k in enumerate(kk.tolist()):
            t = k * dt
            log_est((f'{{"t":{t!r},"robot":{i},"robots":{ids_json},"x_hat":{xrows[n]},'
                     f'"error":[{es[n]}]}}').encode(), ns(t))


# ------------------------------------------------------------------------------- reading
def _iter(path: Path, topics: list[str] | None = None) -> Iterator[tuple[str, dict[str, Any]]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(topics=topics):
            yield channel.topic, json.loads(message.data)


def read_meta(path: Path | str) -> dict[str, Any]:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for m in reader.iter_metadata():
                if m.name == "fdir.run":
                    meta: dict[str, Any] = json.loads(m.metadata["run"])
                    return meta
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    except Exception as exc:  # the mcap library raises several kinds on a damaged file
        raise RecordingError(f"{path}: not a readable MCAP file ({exc})") from None
    raise RecordingError(f"{path}: an MCAP file, but not an fdir recording (no fdir.run metadata)")


def read_mcap(path: Path | str) -> Recording:
    path = Path(path)
    meta = read_meta(path)
    if meta.get("format") not in READS_FORMATS:
        raise RecordingError(f"{path}: recording format {meta.get('format')}, this fdir reads "
                             f"{', '.join(map(str, READS_FORMATS))}")
    sc = validate_scenario(meta["scenario"], source=f"{path} (scenario)")
    data = None
    packed = True
    try:
        with open(path, "rb") as f:
            for att in make_reader(f).iter_attachments():
                if att.name in (ARRAYS, ARRAYS_NPZ):
                    data, packed = att.data, att.name == ARRAYS
    except (ValueError, OSError) as exc:
        raise RecordingError(f"{path}: cannot read its attachments ({exc})") from None
    if data is None:
        raise RecordingError(f"{path}: no {ARRAYS} attachment (a recording made by `fdir "
                             "record` holds the live channels only; score, replay and plot "
                             "need one made with --record)")
    try:
        x, phi, robots, heading = _unarrays(data, packed)
    except (KeyError, ValueError, TypeError, OSError) as exc:
        raise RecordingError(f"{path}: damaged per-step arrays ({exc})") from None
    if x.shape[1:] != (len(sc.ids), sc.dim) or phi.shape[0] != int(meta["steps"]):
        raise RecordingError(f"{path}: arrays of shape {x.shape} do not fit the scenario")
    net = [(float(m["t"]), m["config"]) for _t, m in _iter(path, [sch.T_NETWORK])]
    faults = [m for _t, m in _iter(path, [sch.T_FAULTS])]
    samples = [(float(m["t"]), m["links"]) for _t, m in _iter(path, [sch.T_LINKS])][:-1]
    return Recording(
        scenario=sc, mode=meta["mode"], seed=int(meta["seed"]),
        thresholds=tuple(tuple(float(v) for v in r) for r in meta["thresholds"]),
        thresholds_source=meta["thresholds_source"], x=x, phi=phi, robots=robots,
        isolations=[Isolation(int(a), int(b), float(t), c) for a, b, t, c in meta["isolations"]],
        brain_notes=[Note(int(a), k, tuple(int(v) for v in r), float(t))
                     for a, k, r, t in meta["brain_notes"]],
        final_neighbours={int(i): tuple(v) for i, v in meta["final_neighbours"].items()},
        stopped_at=meta["stopped_at"],
        resizes=[Resize(int(a), int(b), float(t), tuple(int(v) for v in m))
                 for a, b, t, m in meta["resizes"]],
        final_members={int(i): tuple(m) for i, m in meta["final_members"].items()},
        team_members=[(float(t), tuple(m)) for t, m in meta["team_members"]],
        links=meta["links"], wall_s=float(meta["wall_s"]),
        lateness={int(i): (v[0], v[1], v[2]) for i, v in meta["lateness"].items()},
        link_samples=samples, faults=faults, network=net, summary=meta["summary"],
        epoch_ns=int(meta["epoch_ns"]), complete=bool(meta["complete"]),
        notes=list(meta["notes"]), heading=heading,
    )


@dataclass
class ChannelArrays:
    """One channel as arrays: ``t`` (s since the run's start) and one array per field."""

    topic: str
    t: FloatArray
    fields: dict[str, AnyArray]


def read_channels(path: Path | str, topics: list[str] | None = None) -> dict[str, ChannelArrays]:
    """Every (or the named) readable channel of a recording as arrays per field.

    Numeric fields (numbers, lists of numbers, nested lists) become float arrays, stacked
    along the first axis; other fields become object arrays.
    """
    path = Path(path)
    meta = read_meta(path)
    e0: int | None = meta.get("epoch_ns")  # None (fdir record): times from the first message
    rows: dict[str, list[dict[str, Any]]] = {}
    times: dict[str, list[float]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(topics=topics):
            if e0 is None:
                e0 = message.log_time
            rows.setdefault(channel.topic, []).append(json.loads(message.data))
            times.setdefault(channel.topic, []).append((message.log_time - e0) / 1e9)
    out = {}
    for topic, msgs in rows.items():
        fields: dict[str, AnyArray] = {}
        for name in msgs[0]:
            vals = [m.get(name) for m in msgs]
            try:
                arr = np.array([np.nan if v is None else v for v in vals], dtype=np.float64)
            except (ValueError, TypeError):
                arr = np.array(vals, dtype=object)
            fields[name] = arr
        out[topic] = ChannelArrays(topic, np.array(times[topic]), fields)
    return out
