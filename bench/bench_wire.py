"""Cost of the tick's messages on the wire: timings side by side, and instruction counts.

Timings (the default): for YHat (5 and 32 robots), Measurement, Measurements (5 robots) and
Input, in interleaved rounds so all see the same machine load, microseconds per message
(best of the rounds) for:

* decode: :func:`fdir.netem.wire.decode` with the key check, as every receiver calls it (the
  kind's hand decoder, fdir.netem.wire.tick);
* schema: the same unpacked array through the model's strict pydantic validation
  (:func:`fdir.netem.wire.codec.schema_decoder`, the decoder of every other kind): the
  ratio says what the hand decoder saves per message;
* encode: :func:`fdir.netem.wire.encode` (one schema-driven encoder for every kind).

A robot decodes one YHat per neighbour and its team's Measurements each tick, the plant one
Input per robot. The load average (1 min) is printed with each row.

``instructions``: the instructions per message of each path, counted by valgrind's
cachegrind (repeatable under load, unlike a timing): each (path, case) runs N and 2N times
in two processes and the difference is divided by N, so start-up and warm-up cancel. Paths:
``decode``; ``bus`` (a MemoryTransport in wire mode: the bus, the RejectCounter, decode, the
callback); ``mailbox`` (a zenoh mailbox's drain on a stand-in subscriber: what a realtime
robot calls each tick, less zenoh itself); ``build`` (``trusted_*``: a message made in
process); ``encode``.

    python bench/bench_wire.py [--rounds 7] [--number 5000] [--json]
    python bench/bench_wire.py instructions [--paths decode mailbox] [--cases yhat5] [-n 3000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import timeit
from collections.abc import Callable
from functools import partial

import msgpack
import numpy as np
from fdir.netem import keys
from fdir.netem.wire import (
    KINDS,
    Input,
    Limits,
    Measurement,
    Measurements,
    Message,
    YHat,
    decode,
    encode,
    trusted_input,
    trusted_measurements,
    trusted_yhat,
)

LIMITS = Limits(max_robot=32, dim=2)
T = "bench"


def _yhat(n: int, verdict: bool = False) -> YHat:
    """What robot 1 of a ring of ``n`` sends: heartbeats and links (and, after an
    isolation, a verdict)."""
    return YHat(sender=1, seq=9, stamp=0.09, step=9, members=tuple(range(1, n + 1)),
                y_hat=np.arange(2.0 * n).reshape(n, 2),
                verdicts=((3, (1, 2), (2,)),) if verdict else (),
                heard=tuple(0.09 - 0.01 * (i % 2) for i in range(n)), links=(2, n))


CASES: dict[str, tuple[str, Message, str]] = {
    "yhat5": ("yhat, 5 robots", _yhat(5), keys.yhat(T, 1)),
    "yhat5v": ("yhat, 5, a verdict", _yhat(5, verdict=True), keys.yhat(T, 1)),
    "yhat32": ("yhat, 32 robots", _yhat(32), keys.yhat(T, 1)),
    "meas": ("measurement", Measurement(seq=9, stamp=0.09, step=9, robot=4, x_m=[0.5, -1.0]),
             keys.meas(T, 4)),
    "measall": ("measurements, 5", Measurements(seq=9, stamp=0.09, step=9, ids=(1, 2, 3, 4, 5),
                                                x_m=np.arange(10.0).reshape(5, 2)),
                keys.measurements(T)),
    "input": ("input", Input(sender=3, seq=9, stamp=0.09, step=9, u=[0.1, 0.2]),
              keys.input_(T, 3)),
}
PATHS = ("decode", "bus", "mailbox", "build", "encode")


def _schema(data: bytes) -> Message:
    from fdir.netem.wire.codec import schema_decoder  # (here: ``repeat`` runs on older trees)

    o = msgpack.unpackb(data)
    return schema_decoder(KINDS[o[1]])(o, LIMITS)


def timings(args: argparse.Namespace) -> None:
    rows = []
    for name, msg, key in CASES.values():
        data = encode(msg)
        assert decode(data, key, LIMITS) == msg == _schema(data)
        timed: dict[str, Callable[[], object]] = {
            "decode": partial(decode, data, key, LIMITS),
            "schema": partial(_schema, data),
            "encode": partial(encode, msg),
        }
        best = dict.fromkeys(timed, float("inf"))
        for _ in range(args.rounds):
            for label, fn in timed.items():
                us = timeit.timeit(fn, number=args.number) / args.number * 1e6
                best[label] = min(best[label], us)
        row = {"message": name, "bytes": len(data), "decode_us": round(best["decode"], 2),
               "schema_us": round(best["schema"], 2),
               "ratio": round(best["schema"] / best["decode"], 2),
               "encode_us": round(best["encode"], 2), "load_1min": round(os.getloadavg()[0], 2)}
        rows.append(row)
        if not args.json:
            print(f"{name:20s} {row['bytes']:5d} B  decode {row['decode_us']:6.2f} us, "
                  f"schema {row['schema_us']:6.2f} us ({row['ratio']:.2f}x)  encode "
                  f"{row['encode_us']:5.2f} us  (load {row['load_1min']:.2f})")
    if args.json:
        print(json.dumps({"rounds": args.rounds, "number": args.number, "rows": rows}))


# ---- one path, N times (what ``instructions`` runs under cachegrind) -----------------------


class _Sample:
    """Stands in for a zenoh Sample (``payload.to_bytes()``, ``key_expr``)."""

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Subscriber:
    """A zenoh ring channel that always holds one sample: each drain decodes one."""

    def __init__(self, sample: _Sample) -> None:
        self._sample = sample

    def try_recv(self) -> _Sample:
        return self._sample

    def undeclare(self) -> None:
        pass


def _builder(case: str, msg: Message) -> Callable[[], object]:
    if isinstance(msg, YHat):
        return partial(trusted_yhat, msg.sender, msg.seq, msg.stamp, msg.step, msg.members,
                       msg.y_hat, msg.verdicts, msg.heard, msg.links)
    if isinstance(msg, Measurements):
        return partial(trusted_measurements, msg.seq, msg.stamp, msg.step, msg.ids, msg.x_m)
    if isinstance(msg, Input):
        return partial(trusted_input, msg.sender, msg.seq, msg.stamp, msg.step, msg.u)
    raise SystemExit(f"no trusted builder for {case}")


def repeat(path: str, case: str, n: int) -> None:
    _, msg, key = CASES[case]
    data = encode(msg)
    assert decode(data, key, LIMITS) == msg
    fn: Callable[[], object]
    if path == "decode":
        fn = partial(decode, data, key, LIMITS)
    elif path == "encode":
        fn = partial(encode, msg)
    elif path == "build":
        fn = _builder(case, msg)
    elif path == "bus":
        from fdir.netem.transport import MemoryBus

        bus = MemoryBus()
        rx = bus.transport(wire=True, limits=LIMITS)
        rx.subscribe(key, lambda _k, _m: None)
        fn = partial(bus.transport().inject, key, data)
    elif path == "mailbox":
        from fdir.netem.zenoh_transport import ZenohTransport, _ZenohMailbox

        owner = ZenohTransport(object(), limits=LIMITS)  # type: ignore[arg-type]  # no session used
        box = _ZenohMailbox(owner, _Subscriber(_Sample(key, data)), key, 1)  # type: ignore[arg-type]
        fn = box.drain
        assert len(box.drain()) == 1
    else:
        raise SystemExit(f"unknown path {path!r}: {', '.join(PATHS)}")
    for _ in range(n):
        fn()


def _count(path: str, case: str, n: int) -> int:
    env = {**os.environ, "PYTHONHASHSEED": "0", "OPENBLAS_NUM_THREADS": "1",
           "OMP_NUM_THREADS": "1"}  # an idle BLAS thread spins: instructions of nobody's
    cmd = ["valgrind", "--tool=cachegrind", "--cache-sim=no", "--cachegrind-out-file=/dev/null",
           sys.executable, __file__, "repeat", path, case, str(n)]
    if shutil.which("setarch"):  # no address randomisation: start-up costs the same each run
        cmd = ["setarch", platform.machine(), "-R", *cmd]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stderr
    found = re.search(r"I\s+refs:\s+([\d,]+)", out)
    if found is None:
        raise SystemExit(f"no instruction count from cachegrind:\n{out[-2000:]}")
    return int(found.group(1).replace(",", ""))


def instructions(args: argparse.Namespace) -> None:
    if shutil.which("valgrind") is None:
        raise SystemExit("instructions: valgrind is not installed")
    rows = []
    for case in args.cases:
        for path in args.paths:
            if path == "build" and type(CASES[case][1]) is Measurement:
                continue  # the plant sends Measurements
            per = (_count(path, case, 2 * args.n) - _count(path, case, args.n)) / args.n
            rows.append({"path": path, "case": case, "instructions": round(per)})
            if not args.json:
                print(f"{path:8s} {case:10s} {per:9.0f} instructions per message", flush=True)
    if args.json:
        print(json.dumps({"n": args.n, "rows": rows}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--number", type=int, default=5000)
    ap.add_argument("--json", action="store_true")
    ins = sub.add_parser("instructions", help="instructions per message (cachegrind)")
    ins.add_argument("--paths", nargs="+", choices=PATHS, default=["decode", "mailbox"])
    ins.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    ins.add_argument("-n", type=int, default=3000, help="messages in the shorter run")
    ins.add_argument("--json", action="store_true")
    rep = sub.add_parser("repeat", help="run one path N times (what cachegrind counts)")
    rep.add_argument("path", choices=PATHS)
    rep.add_argument("case", choices=list(CASES))
    rep.add_argument("n", type=int)
    args = ap.parse_args()
    if args.command == "instructions":
        instructions(args)
    elif args.command == "repeat":
        repeat(args.path, args.case, args.n)
    else:
        timings(args)


if __name__ == "__main__":
    main()
