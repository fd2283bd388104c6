"""Transport benchmark on loopback Zenoh: raw zenoh-python versus this layer, side by side.

    python bench/bench_transport.py [--json] [--rounds 3] [--messages 20000] [--pings 2000]

A y_hat-sized message (5 robots x 2 dims, 107 bytes encoded). An echo process (this script
with ``--pong``) joins over tcp/127.0.0.1, scouting off. Measured, in interleaved rounds:

* throughput: messages/s from a publisher (congestion control BLOCK) until the echo side
  has received them all;
* round trip: one message in flight, p50 and p99 of the time to get it echoed back.

"raw" puts pre-encoded bytes with zenoh-python; "layer" publishes a YHat through
ZenohTransport (encode), receives it through ZenohTransport + EmulatedTransport with no
impairment (decode, validation, key check, link bookkeeping), on both sides.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh
from fdir.netem import keys
from fdir.netem.clock import Clock
from fdir.netem.emulator import EmulatedTransport
from fdir.netem.wire import Limits, Message, YHat, encode
from fdir.netem.zconfig import ZenohSettings, free_port, loopback
from fdir.netem.zenoh_transport import ZenohTransport

TEAM_GO, TEAM_BACK = "bench", "benchback"
RAW_PING, RAW_PONG, DONE = "bench/raw/ping", "bench/raw/pong", "bench/done"
READY = "bench/alive/pong"
LIMITS = Limits(max_robot=5, dim=2)


def _message() -> YHat:
    return YHat(sender=1, seq=0, stamp=0.0, step=0, members=(1, 2, 3, 4, 5),
                y_hat=np.arange(10.0).reshape(5, 2))


def _sets(event: threading.Event) -> zenoh.handlers.Callback[zenoh.Sample]:
    """A zenoh callback that sets ``event`` on every sample."""

    def on_sample(_sample: zenoh.Sample) -> None:
        event.set()

    return zenoh.handlers.Callback(on_sample)


def _emulated(session: zenoh.Session, team: str, robot: int) -> EmulatedTransport:
    inner = ZenohTransport(session, limits=LIMITS)
    return EmulatedTransport(inner, team=team, robot=robot, scheduler=Clock(),
                             listen_commands=False)


# ---- the echo process ------------------------------------------------------------------


def pong(port: int) -> None:
    conf = ZenohSettings(connect=(loopback(port),)).to_config()
    with zenoh.open(conf) as session:
        counter = {"raw": 0, "layer": 0, "target": 0}
        back = session.declare_publisher(RAW_PONG, congestion_control=zenoh.CongestionControl.BLOCK)
        done = session.declare_publisher(DONE, congestion_control=zenoh.CongestionControl.BLOCK)
        out = ZenohTransport(session)
        lock = threading.Lock()

        def count(kind: str) -> None:
            with lock:
                counter[kind] += 1
                if counter[kind] == counter["target"]:
                    counter[kind] = 0
                    done.put(kind.encode())

        def on_raw(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            if data[:1] == b"e":  # echo request
                back.put(data)
            else:
                count("raw")

        def on_target(sample: zenoh.Sample) -> None:
            counter["target"] = int(sample.payload.to_bytes())
            done.put(b"target")

        echo_mode = {"on": False}

        def on_layer(key: str, msg: Message) -> None:
            if echo_mode["on"]:
                out.publish(keys.yhat(TEAM_BACK, 1), msg)
            else:
                count("layer")

        def on_mode(sample: zenoh.Sample) -> None:
            echo_mode["on"] = sample.payload.to_bytes() == b"echo"
            done.put(b"mode")

        subs = [
            session.declare_subscriber(RAW_PING, zenoh.handlers.Callback(on_raw)),
            session.declare_subscriber("bench/target", zenoh.handlers.Callback(on_target)),
            session.declare_subscriber("bench/mode", zenoh.handlers.Callback(on_mode)),
        ]
        rx = _emulated(session, TEAM_GO, 2)
        rx.subscribe(keys.yhat(TEAM_GO, 1), on_layer)
        stop = threading.Event()
        subs.append(session.declare_subscriber("bench/stop", _sets(stop)))
        token = session.liveliness().declare_token(READY)
        stop.wait(300)
        token.undeclare()  # type: ignore[no-untyped-call]
        rx.close()
        out.close()
        del subs


# ---- the driver ------------------------------------------------------------------------


class Driver:
    def __init__(self, session: zenoh.Session) -> None:
        self.s = session
        self._done = threading.Event()
        self._done_what = b""
        self._sub = session.declare_subscriber(DONE, zenoh.handlers.Callback(self._on_done))
        self._ctl = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                     for k in ("bench/target", "bench/mode")}

    def _on_done(self, sample: zenoh.Sample) -> None:
        self._done_what = sample.payload.to_bytes()
        self._done.set()

    def control(self, key: str, value: bytes) -> None:
        self._done.clear()
        self._ctl[key].put(value)
        if not self._done.wait(10):
            raise RuntimeError(f"no answer from the echo process to {key}")

    def throughput(self, n: int, send: Callable[[], None]) -> float:
        self.control("bench/target", str(n).encode())
        self._done.clear()
        t0 = time.perf_counter()
        for _ in range(n):
            send()
        if not self._done.wait(60):
            raise RuntimeError("the echo process did not receive every message")
        return n / (time.perf_counter() - t0)


def latencies(n: int, send: Callable[[], None], arrived: threading.Event) -> list[float]:
    out = []
    for _ in range(n):
        arrived.clear()
        t0 = time.perf_counter()
        send()
        if not arrived.wait(5):
            raise RuntimeError("an echo went missing")
        out.append(time.perf_counter() - t0)
    return out


def run(rounds: int, messages: int, pings: int) -> dict[str, Any]:
    port = free_port()
    conf = ZenohSettings(listen=(loopback(port),)).to_config()
    session = zenoh.open(conf)
    child = subprocess.Popen([sys.executable, __file__, "--pong", str(port)])
    try:
        ready = threading.Event()
        live = session.liveliness().declare_subscriber(
            READY, _sets(ready), history=True)
        if not ready.wait(30):
            raise RuntimeError("the echo process did not come up")
        driver = Driver(session)
        msg = _message()
        payload = encode(msg)
        ping_e = b"e" + payload[1:]

        raw_pub = session.declare_publisher(RAW_PING, congestion_control=zenoh.CongestionControl.BLOCK)
        raw_back = threading.Event()
        raw_sub = session.declare_subscriber(RAW_PONG, _sets(raw_back))
        tx = ZenohTransport(session)
        rx = _emulated(session, TEAM_BACK, 2)
        layer_back = threading.Event()
        rx.subscribe(keys.yhat(TEAM_BACK, 1), lambda _k, _m: layer_back.set())
        go_key = keys.yhat(TEAM_GO, 1)
        if not tx.wait_matching(go_key, 10):
            raise RuntimeError("the echo process has no subscriber")

        res: dict[str, dict[str, list[float]]] = {
            m: {"rate": [], "p50": [], "p99": []} for m in ("raw", "layer")}
        for _ in range(rounds):
            for mode in ("raw", "layer"):
                driver.control("bench/mode", b"count")
                if mode == "raw":
                    rate = driver.throughput(messages, lambda: raw_pub.put(payload))
                else:
                    rate = driver.throughput(messages, lambda: tx.publish(go_key, msg))
                driver.control("bench/mode", b"echo")
                if mode == "raw":
                    lat = latencies(pings, lambda: raw_pub.put(ping_e), raw_back)
                else:
                    lat = latencies(pings, lambda: tx.publish(go_key, msg), layer_back)
                res[mode]["rate"].append(rate)
                q = np.quantile(np.array(lat) * 1e6, [0.5, 0.99])
                res[mode]["p50"].append(float(q[0]))
                res[mode]["p99"].append(float(q[1]))
        session.put("bench/stop", b"")
        child.wait(20)
        rx.close()
        tx.close()
        raw_sub.undeclare()  # type: ignore[no-untyped-call]
        live.undeclare()  # type: ignore[no-untyped-call]
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        session.close()  # type: ignore[no-untyped-call]

    med = {m: {k: statistics.median(v) for k, v in d.items()} for m, d in res.items()}
    return {
        "message_bytes": len(payload),
        "rounds": rounds,
        "messages": messages,
        "pings": pings,
        "raw": med["raw"],
        "layer": med["layer"],
        "ratio": {
            "rate": med["layer"]["rate"] / med["raw"]["rate"],
            "p50": med["layer"]["p50"] / med["raw"]["p50"],
            "p99": med["layer"]["p99"] / med["raw"]["p99"],
        },
        "per_round": res,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--messages", type=int, default=20_000)
    ap.add_argument("--pings", type=int, default=2_000)
    ap.add_argument("--pong", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.pong:
        pong(args.pong)
        return 0
    r = run(args.rounds, args.messages, args.pings)
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"loopback zenoh, {r['message_bytes']}-byte y_hat (5 x 2), median of "
          f"{r['rounds']} rounds ({r['messages']} messages, {r['pings']} round trips each)")
    print(f"{'':8}{'msg/s':>12}{'RTT p50 (us)':>15}{'RTT p99 (us)':>15}")
    for m in ("raw", "layer"):
        d = r[m]
        print(f"{m:8}{d['rate']:>12,.0f}{d['p50']:>15.1f}{d['p99']:>15.1f}")
    q = r["ratio"]
    print(f"{'ratio':8}{q['rate']:>12.2f}{q['p50']:>15.2f}{q['p99']:>15.2f}   (layer / raw)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
