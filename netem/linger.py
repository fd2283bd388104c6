"""Keep zenoh's TCP closes from stalling a whole process (the SO_LINGER guard).

zenoh 1.x sets ``SO_LINGER`` to 10 s on every TCP (and TLS) link it opens or accepts
(zenoh-link-tcp ``TCP_LINGER_TIMEOUT``, fixed at build time), and closes a link by
dropping its socket on one of its RX runtime's threads (two by default). ``close()`` of a
lingering socket with unsent bytes blocks that thread until the peer has read them or the
10 s are over (upstream: eclipse-zenoh/zenoh#1101, #2350). A peer that is SIGSTOPped, hung
or cut off stops reading, so its socket is full when its lease runs out: the router closing
the session of two such robots at once blocks both RX threads, and the router forwards
nothing for anyone until the robots read again. Their healthy teammates then stop hearing
each other and isolate each other for silence (issue 10's two stopped neighbours).

A socket option belongs to the socket, not to the descriptor, so this process can turn the
linger off on the sockets zenoh opened in it: ``close()`` then returns at once and the
kernel still delivers what is queued in the background (the default TCP close), which is
all the lingering bought. :class:`LingerGuard` does that on a thread of its own, every
:data:`SWEEP_S` and whenever poked (a new session). Linux only (``/proc/self/fd``);
elsewhere it does nothing and says so once.
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import threading
from pathlib import Path

_log = logging.getLogger(__name__)

SWEEP_S = 0.5  # a link is at risk only once its socket has filled: seconds after it opened
_FD_DIR = Path("/proc/self/fd")
_LINGER = struct.Struct("ii")  # struct linger {int l_onoff; int l_linger;}
_OFF = _LINGER.pack(0, 0)


def clear_tcp_linger() -> int:
    """Turn ``SO_LINGER`` off on every TCP socket of this process that has it on; return
    how many were changed. Safe against descriptors closed (or reused) meanwhile: only a
    TCP socket is ever touched, and for any TCP socket this is the kernel's default."""
    try:
        fds = os.listdir(_FD_DIR)
    except OSError:
        return 0
    changed = 0
    for name in fds:
        try:
            if not os.readlink(_FD_DIR / name).startswith("socket:"):
                continue
            dup = os.dup(int(name))
        except (OSError, ValueError):
            continue  # closed since the listing (or the listing's own descriptor)
        try:
            s = socket.socket(fileno=dup)  # closing it closes the duplicate only
        except OSError:
            os.close(dup)
            continue
        with s:
            try:
                if (s.family not in (socket.AF_INET, socket.AF_INET6)
                        or s.type != socket.SOCK_STREAM):
                    continue
                onoff, _ = _LINGER.unpack(s.getsockopt(socket.SOL_SOCKET, socket.SO_LINGER,
                                                       _LINGER.size))
                if onoff:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _OFF)
                    changed += 1
            except OSError as exc:
                _log.debug("SO_LINGER on fd %s: %s", name, exc)
    return changed


class LingerGuard:
    """One thread per process that keeps :func:`clear_tcp_linger` applied while any zenoh
    session of this process is open (:meth:`acquire` / :meth:`release`, counted).
    :meth:`poke` sweeps at once (a session just opened, a peer just arrived)."""

    def __init__(self, period: float = SWEEP_S) -> None:
        self._period = period
        self._lock = threading.Lock()
        self._users = 0
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.cleared = 0  # sockets changed so far (for logs and tests)

    @staticmethod
    def supported() -> bool:
        return _FD_DIR.is_dir()

    def acquire(self) -> None:
        if not self.supported():
            return
        with self._lock:
            self._users += 1
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="fdir-linger",
                                                daemon=True)
                self._thread.start()
        self.poke()

    def release(self) -> None:
        """One session fewer; the last one's release sweeps once more (its own close must
        not linger either) and lets the thread end."""
        with self._lock:
            if self._users == 0:
                return
            self._users -= 1
            last = self._users == 0
        if last:
            self.sweep()
            self._wake.set()

    def poke(self) -> None:
        self._wake.set()

    def sweep(self) -> int:
        n = clear_tcp_linger()
        if n:
            with self._lock:
                self.cleared += n
            _log.debug("SO_LINGER turned off on %d TCP socket(s)", n)
        return n

    def _run(self) -> None:
        while True:
            self._wake.wait(self._period)
            self._wake.clear()
            with self._lock:
                if self._users == 0:
                    self._thread = None
                    return
            self.sweep()


GUARD = LingerGuard()  # the process's one guard: zenoh's sockets are per process too
