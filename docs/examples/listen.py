"""Listen to a running fdir team with nothing but zenoh and msgpack: every message, decoded.

    pip install eclipse-zenoh msgpack
    python listen.py                          # the team of `fdir up` on this machine
    python listen.py --kinds YHat Event       # only these kinds
    python listen.py --json | jq .            # one JSON object per message
    python listen.py --info                   # ask every process what it runs, and exit
    python listen.py --connect tcp/10.0.0.5:7447 --team lab

It imports nothing of fdir: the format is docs/wire.md. A message is one msgpack array,
``[version, kind, sender, seq, stamp, *fields]``, its fields in the order of :data:`KINDS`;
an array travels as ``[shape, raw little-endian float64 bytes]``. A team started with
``--secure`` admits only processes with its credentials, so this script cannot join one.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import struct
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import msgpack
import zenoh

WIRE_VERSION = 1

#: kind code -> (name, its fields after the header, in wire order). docs/wire.md says what
#: each field holds.
KINDS: dict[int, tuple[str, tuple[str, ...]]] = {
    1: ("YHat", ("step", "members", "y_hat", "verdicts", "heard", "links")),
    2: ("Measurement", ("step", "robot", "x_m")),
    3: ("Input", ("step", "u")),
    4: ("Truth", ("step", "ids", "x", "phi", "heading")),
    5: ("FaultCommand", ("action", "robot", "fault")),
    6: ("FaultAck", ("ok", "message")),
    7: ("NetCommand", ("changes", "links", "replace")),
    8: ("Status", ("step", "robot", "members", "isolated", "ratio", "counters", "isolations",
                   "resizes", "unreachable")),
    9: ("Control", ("action", "epoch")),
    10: ("Event", ("kind", "subject", "t", "members", "cause")),
    11: ("Report", ("steps", "members", "isolations", "resizes", "causes", "notes",
                    "neighbours", "phi_hat", "lateness", "rejected", "links")),
    12: ("PlantReport", ("ids", "x", "phi")),
    13: ("Measurements", ("step", "ids", "x_m")),
    20: ("ProcCommand", ("action", "robot", "t")),
    21: ("ProcInfo", ("role", "robot", "pid", "host", "mode", "speed", "robots", "dim", "dt",
                      "status_hz", "t", "members", "isolated", "network", "stopping", "rejoin",
                      "causes", "readmitting", "epoch", "position")),
}
#: The fields that are arrays (``[shape, bytes]`` on the wire).
ARRAYS = frozenset({"y_hat", "x_m", "u", "x", "phi", "ratio", "phi_hat"})
#: Fields appended to a kind since its first form, in groups, oldest first: a sender from
#: before a group leaves it (and the later ones) out; read them as empty.
APPENDED: dict[int, tuple[tuple[str, ...], ...]] = {1: (("verdicts", "heard", "links"),),
                                                  4: (("heading",),),
                                                  8: (("unreachable",),)}


def array(value: Sequence[Any]) -> list[Any]:
    """``[shape, bytes]`` -> nested lists of floats (one or two dimensions, row by row)."""
    shape, data = value
    flat = list(struct.unpack(f"<{len(data) // 8}d", data))
    if len(shape) == 1:
        return flat
    rows, cols = shape
    return [flat[r * cols:(r + 1) * cols] for r in range(rows)]


def decode(payload: bytes) -> dict[str, Any]:
    """One payload -> ``{"type": its kind's name, "sender": ..., "seq": ..., "stamp": ...,
    field: value, ...}`` (ValueError if it is not a message of a kind known here). ("type",
    not "kind": an Event has a field ``kind`` of its own.)"""
    try:
        o = msgpack.unpackb(payload)
    except Exception as exc:  # msgpack raises ValueError, TypeError, ... on odd bytes
        raise ValueError(f"not msgpack: {exc}") from None
    if not isinstance(o, list) or len(o) < 5 or o[0] != WIRE_VERSION or o[1] not in KINDS:
        raise ValueError(f"not an fdir message of version {WIRE_VERSION}: {o!r:.80}")
    name, fields = KINDS[o[1]]
    values = o[5:]
    missing = len(fields) - len(values)
    for group in reversed(APPENDED.get(o[1], ())):
        if missing >= len(group):  # an older sender's form
            missing -= len(group)
            values += [[] for _ in group]
    if len(values) != len(fields):
        raise ValueError(f"{name} has {len(fields)} fields, got {len(values)}")
    msg: dict[str, Any] = {"type": name, "sender": o[2], "seq": o[3], "stamp": o[4]}
    for field, value in zip(fields, values, strict=True):
        msg[field] = array(value) if field in ARRAYS else value
    return msg


def encode_info_request() -> bytes:
    """A ProcCommand ``info`` (kind 20), as `fdir status --connect` sends it."""
    return msgpack.packb([WIRE_VERSION, 20, 0, 0, time.time(), "info", 0, 0.0])


def line(key: str, msg: dict[str, Any]) -> str:
    """A message as one readable line (floats rounded)."""
    def short(v: Any) -> Any:
        if isinstance(v, float):
            return round(v, 4)
        if isinstance(v, list):
            return [short(x) for x in v]
        if isinstance(v, dict):
            return {k: short(x) for k, x in v.items()}
        return v

    body = " ".join(f"{k}={short(v)}" for k, v in msg.items() if k not in ("type", "sender"))
    return f"{key}  {msg['type']} from {msg['sender']}: {body}"


def config(connect: list[str]) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))  # through the team's router
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def main(conf: zenoh.Config, team: str, kinds: set[str], as_json: bool, count: int,
         seconds: float | None, info: bool) -> int:
    with zenoh.open(conf) as session:
        if info:
            replies = session.get(f"fdir/{team}/proc/**", payload=encode_info_request(),
                                  target=zenoh.QueryTarget.ALL,
                                  consolidation=zenoh.ConsolidationMode.NONE, timeout=5.0)
            for reply in replies:
                if reply.ok is None:
                    err = reply.err
                    print(f"error reply: {err.payload.to_string() if err else '?'}",
                          file=sys.stderr)
                    continue
                key = str(reply.ok.key_expr)
                try:
                    msg = decode(reply.ok.payload.to_bytes())
                except ValueError as exc:
                    print(f"{key}: {exc}", file=sys.stderr)
                    continue
                print(json.dumps({"key": key, **msg}) if as_json else line(key, msg))
            return 0
        lock, done, seen = threading.Lock(), threading.Event(), [0]

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                msg = decode(sample.payload.to_bytes())
            except ValueError as exc:
                print(f"{key}: {exc}", file=sys.stderr)
                return
            if kinds and msg["type"] not in kinds:
                return
            with lock:
                if done.is_set():
                    return
                print(json.dumps({"key": key, **msg}) if as_json else line(key, msg),
                      flush=True)
                seen[0] += 1
                if count and seen[0] >= count:
                    done.set()

        with session.declare_subscriber(f"fdir/{team}/**", on_sample):
            print(f"listening on fdir/{team}/**", file=sys.stderr, flush=True)
            with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C: stop listening
                done.wait(seconds)
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", help="the team's router (default: "
                    "tcp/127.0.0.1:7447, `fdir up`'s); repeat for several")
    ap.add_argument("--team", default="*", help="team name (default: every team)")
    ap.add_argument("--kinds", nargs="+", default=[], help="only these kinds, e.g. YHat Event")
    ap.add_argument("--json", action="store_true", help="one JSON object per message")
    ap.add_argument("--count", type=int, default=0, help="stop after this many messages")
    ap.add_argument("--seconds", type=float, default=None, help="stop after this long")
    ap.add_argument("--info", action="store_true", help="ask every process what it runs")
    a = ap.parse_args()
    unknown = set(a.kinds) - {name for name, _ in KINDS.values()}
    if unknown:
        ap.error(f"unknown kinds {sorted(unknown)}")
    sys.exit(main(config(a.connect or ["tcp/127.0.0.1:7447"]), a.team, set(a.kinds), a.json,
                  a.count, a.seconds, a.info))
