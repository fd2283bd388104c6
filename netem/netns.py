"""Hosts on one machine: Linux network namespaces joined by veth pairs on a bridge.

    with Lab.create(["router", "plant", "r1", "r2"]) as lab:   # root only
        argv = lab.argv("r1", ["fdir", "agent", ...])           # ip netns exec <ns> fdir ...
        lab.addr("router")                                      # "10.47.11.1"
        lab.link("r1", up=False)                                # pull r1's cable

Each host is a namespace of its own (its own interfaces, routes and sockets) with one
interface, ``eth0``, whose peer sits on a bridge ``br0`` in one more namespace made for the
lab, so no address and no interface is ever added to the machine's own network stack. The
addresses (``<subnet>.1``, ``.2``, ... in host order) exist only inside those namespaces.
Namespace names carry a prefix, the creating pid and a random tag (``fdirns-<pid>-<tag>-<host>``),
so two labs never collide and :func:`remove_leftovers` removes only the namespaces of labs
whose creator has died. :meth:`Lab.close` deletes every namespace the lab made, also after a
partial :meth:`Lab.create`.

There is no ``sch_netem`` on every kernel: the impairment of these links is fdir's own per-link
emulation (``--net``), and anything else is what the real network stacks do (TCP over a
veth whose peer went down, a lease that expires).
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import secrets
import shutil
import signal
import subprocess
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

PREFIX = "fdirns"
_HOST = re.compile(r"^[a-z][a-z0-9]{0,9}$")
_SUBNET = re.compile(r"^10\.(\d{1,3})\.(\d{1,3})$")


class NetnsError(RuntimeError):
    """A namespace lab that cannot be made or changed; the message has the ``ip`` error."""


def unavailable() -> str | None:
    """Why network namespaces cannot be made here, or None when they can."""
    if os.name != "posix" or not Path("/proc/self/ns/net").exists():
        return "no Linux network namespaces on this system"
    if os.geteuid() != 0:
        return "making network namespaces needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    probe = f"{PREFIX}-{os.getpid()}-probe{secrets.token_hex(2)}"
    try:
        _ip("netns", "add", probe)
    except NetnsError as exc:
        return f"ip netns add fails here: {exc}"
    try:
        _ip("-n", probe, "link", "add", "br0", "type", "bridge")
        _ip("-n", probe, "link", "add", "a0", "type", "veth", "peer", "name", "b0")
    except NetnsError as exc:
        return f"no bridge or veth in this kernel: {exc}"
    finally:
        with contextlib.suppress(NetnsError):
            _ip("netns", "delete", probe)
    return None


def _ip(*args: str) -> str:
    try:
        r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20,
                           check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise NetnsError(f"ip {' '.join(args)}: {exc}") from None
    if r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {r.stderr.strip() or r.returncode}")
    return r.stdout


def namespaces() -> list[str]:
    """Every named network namespace on the machine."""
    return [line.split()[0] for line in _ip("netns", "list").splitlines() if line.strip()]


def remove_leftovers(prefix: str = PREFIX) -> list[str]:
    """Delete the namespaces of earlier labs (``prefix``) whose creating process is gone;
    returns their names. Namespaces of a lab still running are left alone."""
    gone = []
    pat = re.compile(rf"^{re.escape(prefix)}-(\d+)-")
    for ns in namespaces():
        m = pat.match(ns)
        if m is None:
            continue
        pid = int(m.group(1))
        if Path(f"/proc/{pid}").exists():  # its creator still runs (this process too)
            continue
        with contextlib.suppress(NetnsError):
            _ip("netns", "delete", ns)
            gone.append(ns)
    return gone


@dataclass
class Host:
    name: str
    netns: str
    addr: str
    ifname: str = "eth0"


@dataclass
class Lab:
    """Hosts (namespaces) on a bridge; see the module docstring. Make one with
    :meth:`create`; :meth:`close` (or leaving a ``with`` block) deletes everything."""

    tag: str
    subnet: str
    bridge_ns: str
    hosts: dict[str, Host] = field(default_factory=dict)
    _made: list[str] = field(default_factory=list)
    _closed: bool = False

    @classmethod
    def create(cls, hosts: Sequence[str], *, subnet: str = "10.47.11",
               prefix: str = PREFIX) -> Lab:
        """Make the bridge namespace and one namespace per host, each host at
        ``<subnet>.<1 + its index>``. On any failure what was made is deleted again."""
        if len(set(hosts)) != len(hosts) or not hosts:
            raise ValueError(f"hosts {list(hosts)}: give distinct names")
        for h in hosts:
            if not _HOST.match(h):
                raise ValueError(f"host {h!r}: 1-10 lowercase letters/digits, a letter first")
        if not _SUBNET.match(subnet) or not all(
                0 <= int(p) <= 255 for p in subnet.split(".")[1:]):
            raise ValueError(f"subnet {subnet!r}: expected 10.X.Y (a private /24)")
        if len(hosts) > 250:
            raise ValueError("at most 250 hosts on one /24")
        tag = f"{prefix}-{os.getpid()}-{secrets.token_hex(3)}"
        lab = cls(tag=tag, subnet=subnet, bridge_ns=f"{tag}-br")
        try:
            lab._add_ns(lab.bridge_ns)
            _ip("-n", lab.bridge_ns, "link", "add", "br0", "type", "bridge")
            _ip("-n", lab.bridge_ns, "link", "set", "br0", "up")
            for n, h in enumerate(hosts, start=1):
                lab._add_host(h, f"{subnet}.{n}")
        except BaseException:
            lab.close()
            raise
        return lab

    def _add_ns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self._made.append(ns)

    def _add_host(self, name: str, addr: str) -> None:
        ns = f"{self.tag}-{name}"
        self._add_ns(ns)
        peer = f"v-{name}"
        # Both ends are created straight inside their namespaces: nothing appears on the
        # machine's own stack, not even for a moment.
        _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", peer,
            "netns", self.bridge_ns)
        _ip("-n", self.bridge_ns, "link", "set", peer, "master", "br0")
        _ip("-n", self.bridge_ns, "link", "set", peer, "up")
        _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
        _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", ns, "link", "set", "eth0", "up")
        self.hosts[name] = Host(name, ns, addr)

    def host(self, name: str) -> Host:
        try:
            return self.hosts[name]
        except KeyError:
            raise ValueError(f"host {name!r}: the lab has {sorted(self.hosts)}") from None

    def addr(self, name: str) -> str:
        return self.host(name).addr

    def argv(self, name: str, command: Sequence[str]) -> list[str]:
        """``command`` run inside host ``name``'s namespace."""
        return ["ip", "netns", "exec", self.host(name).netns, *command]

    def link(self, name: str, *, up: bool) -> None:
        """Set host ``name``'s interface up or down (down: the cable is pulled; the address
        stays, the kernel drops its route until it is up again)."""
        h = self.host(name)
        _ip("-n", h.netns, "link", "set", h.ifname, "up" if up else "down")

    def link_up(self, name: str) -> bool:
        h = self.host(name)
        out = _ip("-n", h.netns, "-o", "link", "show", h.ifname)
        return "state UP" in out or ",UP" in out.split(">")[0]

    def close(self) -> list[str]:
        """Delete every namespace this lab made (the veth pairs go with them); returns
        those that could not be deleted. Idempotent."""
        failed = []
        if not self._closed:
            self._closed = True
            for ns in reversed(self._made):
                try:
                    _ip("netns", "delete", ns)
                except NetnsError:
                    failed.append(ns)
            self._made.clear()
        return failed

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


# ---- processes on the lab's hosts ------------------------------------------------------------


def niced(argv: list[str], nice: int) -> list[str]:
    """``argv`` run with its niceness changed by ``nice`` (``nice -n``; negative needs
    root). The hosts of a lab share this machine's CPUs, which real hosts would not: a
    lab's processes given priority over the machine's other work behave like processes on
    hosts of their own, whatever else runs here."""
    return argv if nice == 0 else ["nice", "-n", str(nice), *argv]


@dataclass
class Proc:
    name: str
    host: str
    popen: subprocess.Popen[bytes]
    log_path: Path

    def log(self) -> str:
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def tail(self, lines: int = 15) -> str:
        return "\n".join(self.log().strip().splitlines()[-lines:])


class LineReader:
    """The stdout lines of a process, read on a thread of their own, so a caller can wait
    for the next one with a deadline (the readiness signal of a test or a bench)."""

    def __init__(self, popen: subprocess.Popen[bytes]) -> None:
        assert popen.stdout is not None
        self._q: queue.Queue[str | None] = queue.Queue()
        self._ended = False
        self._stream = popen.stdout
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for raw in self._stream:
            self._q.put(raw.decode("utf-8", errors="replace"))
        self._q.put(None)

    def next(self, timeout: float) -> str | None:
        """The next line; None at the end of the stream or when ``timeout`` passed."""
        if self._ended:
            return None
        try:
            line = self._q.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
        self._ended = line is None
        return line


@dataclass
class Procs:
    """Processes started in a lab's hosts, each in a process group of its own with its log
    in ``log_dir``; :meth:`reap` (always call it, e.g. from a ``finally``) kills the groups
    of those still running and waits for every one."""

    lab: Lab
    log_dir: Path
    procs: list[Proc] = field(default_factory=list)

    def start(self, name: str, host: str, command: Sequence[str], *, pipe: bool = False,
              env: dict[str, str] | None = None, nice: int = 0) -> Proc:
        """Start ``command`` on ``host`` (``pipe``: its stdout is a pipe, for a
        :class:`LineReader`; otherwise it goes to the log with stderr). ``nice``: its
        scheduling niceness relative to ours (see :func:`niced`)."""
        log_path = self.log_dir / f"{name.replace(' ', '-')}.log"
        with log_path.open("ab") as log:
            p = subprocess.Popen(
                niced(self.lab.argv(host, command), nice), stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE if pipe else log, stderr=log,
                start_new_session=True, env=env,
            )
        proc = Proc(name, host, p, log_path)
        self.procs.append(proc)
        return proc

    def running(self) -> list[Proc]:
        return [p for p in self.procs if p.popen.poll() is None]

    def reap(self, grace: float = 5.0) -> list[str]:
        """SIGTERM to every group still running, SIGKILL after ``grace`` s, wait for all;
        returns the names of those that had to be killed."""
        killed: list[str] = []
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for p in self.running():
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.popen.pid, sig)  # a group of its own: start_new_session
                if sig is signal.SIGKILL:
                    killed.append(p.name)
            for p in self.procs:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.popen.wait(grace if sig is signal.SIGTERM else None)
        for p in self.procs:
            if p.popen.stdout is not None:
                p.popen.stdout.close()
        return killed

    def logs(self, lines: int = 15) -> str:
        return "\n".join(f"--- {p.name} on {p.host} (exit {p.popen.poll()}):\n{p.tail(lines)}"
                         for p in self.procs)
