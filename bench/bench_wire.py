"""Decode cost of the hot messages: the fast path beside pydantic, side by side.

For YHat (5 and 32 robots), Measurement and Input, in interleaved rounds so both see the same
machine load, microseconds per message (best of the rounds) for:

* fast: :func:`fdir.netem.wire.decode` with the key check, as every receiver calls it (the
  hot kinds' predicate, no pydantic);
* pydantic: the same payload through the models' validators
  (:func:`fdir.netem.wire.decode_generic` after the same msgpack unpack), which is what
  every other kind, and every hot message the predicate does not accept, goes through;
* encode: :func:`fdir.netem.wire.encode` (one schema-driven encoder for every kind).

A robot decodes one YHat per neighbour and one Measurement per tick, the plant one Input per
robot: the ratio says what the fast path saves per message. The load average (1 min) is
printed with each row.

    python bench/bench_wire.py [--rounds 7] [--number 5000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import timeit
from collections.abc import Callable
from functools import partial

import msgpack
import numpy as np
from fdir.netem import keys
from fdir.netem.wire import (
    Input,
    Limits,
    Measurement,
    Message,
    YHat,
    decode,
    decode_generic,
    encode,
)

LIMITS = Limits(max_robot=32, dim=2)


def _yhat(n: int) -> YHat:
    return YHat(sender=1, seq=9, stamp=0.09, step=9, members=tuple(range(1, n + 1)),
                y_hat=np.arange(2.0 * n).reshape(n, 2))


CASES: list[tuple[str, Message, str]] = [
    ("yhat, 5 robots", _yhat(5), keys.yhat("bench", 1)),
    ("yhat, 32 robots", _yhat(32), keys.yhat("bench", 1)),
    ("measurement", Measurement(seq=9, stamp=0.09, step=9, robot=4, x_m=[0.5, -1.0]),
     keys.meas("bench", 4)),
    ("input", Input(sender=3, seq=9, stamp=0.09, step=9, u=[0.1, 0.2]),
     keys.input_("bench", 3)),
]


def _pydantic(data: bytes) -> Message:
    return decode_generic(msgpack.unpackb(data), LIMITS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--number", type=int, default=5000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for name, msg, key in CASES:
        data = encode(msg)
        assert decode(data, key, LIMITS) == msg == decode_generic(msgpack.unpackb(data), LIMITS)
        timed: dict[str, Callable[[], object]] = {
            "fast": partial(decode, data, key, LIMITS),
            "pydantic": partial(_pydantic, data),
            "encode": partial(encode, msg),
        }
        best = dict.fromkeys(timed, float("inf"))
        for _ in range(args.rounds):
            for label, fn in timed.items():
                us = timeit.timeit(fn, number=args.number) / args.number * 1e6
                best[label] = min(best[label], us)
        row = {"message": name, "bytes": len(data), "fast_us": round(best["fast"], 2),
               "pydantic_us": round(best["pydantic"], 2),
               "ratio": round(best["pydantic"] / best["fast"], 2),
               "encode_us": round(best["encode"], 2), "load_1min": round(os.getloadavg()[0], 2)}
        rows.append(row)
        if not args.json:
            print(f"{name:16s} {row['bytes']:5d} B  decode: fast {row['fast_us']:6.2f} us, "
                  f"pydantic {row['pydantic_us']:6.2f} us ({row['ratio']:.2f}x)  encode "
                  f"{row['encode_us']:5.2f} us  (load {row['load_1min']:.2f})")
    if args.json:
        print(json.dumps({"rounds": args.rounds, "number": args.number, "rows": rows}))


if __name__ == "__main__":
    main()
