"""The SO_LINGER guard (fdir.netem.linger): a router that drops the sessions of stopped
peers keeps forwarding for everybody else.

zenoh's TCP links linger 10 s on close, and the router closes a dead session's socket on
one of its two RX threads: two stopped peers with full sockets used to block both, and the
router forwarded nothing until they read again (issue 10: two stopped neighbours, the
healthy robots isolated each other for silence). Readiness comes from signals (a line on
the child's stdout, liveliness tokens, samples); the child is reaped even on failure.
"""

from __future__ import annotations

import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from fdir.netem.zconfig import Mode, ZenohSettings, free_port, loopback
from fdir.netem.zenoh_transport import ZenohTransport


def _tcp_lingers() -> list[bool]:
    """SO_LINGER on (True) or off for each TCP socket of this process."""
    out = []
    for name in os.listdir("/proc/self/fd"):
        try:
            if not os.readlink(f"/proc/self/fd/{name}").startswith("socket:"):
                continue
            s = socket.socket(fileno=os.dup(int(name)))
        except OSError:
            continue
        with s:
            if s.family in (socket.AF_INET, socket.AF_INET6) and s.type == socket.SOCK_STREAM:
                onoff, _ = struct.unpack("ii", s.getsockopt(socket.SOL_SOCKET,
                                                            socket.SO_LINGER, 8))
                out.append(bool(onoff))
    return out


def _until(cond: object, timeout: float) -> bool:
    assert callable(cond)
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)  # polling a condition, with a deadline
    return True


pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self/fd"),
                                reason="needs /proc/self/fd (Linux)")

# Sessions (more than the router has RX threads: two) that subscribe to the bulk data, show a token,
# say "ready" and then wait to be stopped. Their lease is short so the router drops them soon.
_STOPPED_PEERS = """
import sys, time, zenoh
port, n = int(sys.argv[1]), int(sys.argv[2])
sessions = []
for i in range(n):
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/link/tx/lease", "1000")
    c.insert_json5("transport/link/tx/keep_alive", "10")
    s = zenoh.open(c)
    sessions += [s, s.declare_subscriber("lg/bulk", lambda _s: None),
                 s.liveliness().declare_token(f"lg/alive/{i}")]
print("ready", flush=True)
while True:
    time.sleep(1)
"""


@pytest.mark.timeout(30)
def test_sessions_sockets_do_not_linger() -> None:
    port = free_port()
    with ZenohTransport.open(ZenohSettings(mode=Mode.ROUTER, listen=(loopback(port),))), \
            ZenohTransport.open(ZenohSettings(mode=Mode.CLIENT, connect=(loopback(port),))):
        assert _until(lambda: len(_tcp_lingers()) >= 3 and not any(_tcp_lingers()), 10), \
            _tcp_lingers()


@pytest.mark.timeout(40)
def test_router_forwards_while_it_drops_stopped_sessions() -> None:
    port = free_port()
    n_stopped = 4
    router = ZenohTransport.open(ZenohSettings(mode=Mode.ROUTER, listen=(loopback(port),)))
    peers = subprocess.Popen([sys.executable, "-c", _STOPPED_PEERS, str(port), str(n_stopped)],
                             stdout=subprocess.PIPE)
    client = ZenohTransport.open(ZenohSettings(mode=Mode.CLIENT, connect=(loopback(port),)))
    stopped = False
    pings: list[float] = []
    tokens: set[str] = set()
    lock = threading.Condition()
    halt = threading.Event()

    def on_ping(_s: zenoh.Sample) -> None:
        with lock:
            pings.append(time.monotonic())
            lock.notify_all()

    def on_token(s: zenoh.Sample) -> None:
        with lock:
            (tokens.add if s.kind == zenoh.SampleKind.PUT else tokens.discard)(
                str(s.key_expr))
            lock.notify_all()

    try:
        sess = client._session  # raw zenoh: callbacks and publishers of its own
        keep = [sess.declare_subscriber("lg/ping", on_ping),
                sess.liveliness().declare_subscriber("lg/alive/*", on_token, history=True)]
        assert peers.stdout is not None and peers.stdout.readline() == b"ready\n"
        with lock:
            assert lock.wait_for(lambda: len(tokens) == n_stopped, 10), tokens
        os.kill(peers.pid, signal.SIGSTOP)
        stopped = True
        # Fill the stopped sessions' sockets and keep bytes queued for them until they are
        # dropped (drop, never block: the router drops too when their queues are full).
        bulk = sess.declare_publisher("lg/bulk", congestion_control=zenoh.CongestionControl.DROP)
        ping = sess.declare_publisher("lg/ping", congestion_control=zenoh.CongestionControl.DROP)
        payload = bytes(60_000)
        for _ in range(100):
            bulk.put(payload)

        def pinger() -> None:
            while not halt.wait(0.02):
                ping.put(b"p")
                bulk.put(payload)

        threading.Thread(target=pinger, daemon=True).start()
        # The router drops both (their 1 s leases run out) and forwards the pings on while
        # the stopped peers still read nothing. Both within 8 s of the stop: with zenoh's
        # lingering close the router was held 10 s (this deadline bounds a hang, it does
        # not time anything).
        deadline = time.monotonic() + 8.0
        with lock:
            assert lock.wait_for(lambda: not tokens, deadline - time.monotonic()), \
                f"the router had not dropped the stopped sessions after 8 s: {tokens}"
            dropped = time.monotonic()
            assert lock.wait_for(lambda: sum(t > dropped for t in pings) >= 10,
                                 deadline - time.monotonic()), \
                "the router stopped forwarding while it closed the stopped sessions"
        del keep
    finally:
        halt.set()
        if stopped:
            os.kill(peers.pid, signal.SIGCONT)
        peers.kill()
        peers.wait(10)
        client.close()
        router.close()
