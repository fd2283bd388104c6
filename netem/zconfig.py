"""Zenoh session configuration, from one place.

Defaults: peer mode, multicast scouting OFF, loopback only. Precedence, as zenoh users expect:
these defaults < a JSON5 file (``config_file``, zenoh's own format) < the fields set
explicitly here. A file can change what the defaults chose (we only fill a key in from the
defaults while the file leaves it at zenoh's own default); explicit fields always win.

Every endpoint must be on 127.0.0.1 / ::1 / localhost unless ``allow_remote`` is set, so a
test run never talks to the network.
"""

from __future__ import annotations

import json
import re
import socket
from enum import StrEnum
from pathlib import Path
from typing import Any

import zenoh
from fdir.netem.errors import ZenohConfigError
from pydantic import BaseModel, ConfigDict, Field, field_validator

_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/(\[[0-9a-fA-F:]+\]|[^:/\[\]]+):(\d+)(#.*)?$")
_LOOPBACK = {"127.0.0.1", "localhost", "[::1]"}


LEASE_KEY = "transport/link/tx/lease"  # ms, zenoh 1.x
KEEP_ALIVE_KEY = "transport/link/tx/keep_alive"  # keep-alive messages per lease
# The longest a session waits between two messages on an idle link. zenoh also uses it as
# the time it gives a link it is closing to flush what is queued for it: a router that drops
# a dead host (its lease ran out) keeps that host's liveliness tokens that long more. With
# zenoh's 4 a lease, a router with a 4 s lease withdrew a pulled cable's tokens 1 s late.
KEEP_ALIVE_INTERVAL_MS = 100


def keep_alive(lease_ms: int) -> int:
    """zenoh's ``keep_alive`` (messages a lease) for a keep-alive interval of at most
    :data:`KEEP_ALIVE_INTERVAL_MS` (and zenoh's own 4 a lease at least)."""
    return max(4, -(-lease_ms // KEEP_ALIVE_INTERVAL_MS))


class Mode(StrEnum):
    PEER = "peer"
    CLIENT = "client"
    ROUTER = "router"


def loopback(port: int, proto: str = "tcp") -> str:
    """``tcp/127.0.0.1:<port>``."""
    return f"{proto}/127.0.0.1:{port}"


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on right now (tests pick one each)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ZenohSettings(BaseModel):
    """What a session needs. ``extra``: further zenoh config keys (``"a/b": json value``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Mode = Mode.PEER
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: Path | None = None
    allow_remote: bool = False
    # This session's lease (zenoh 1.x ``transport/link/tx/lease``, 10 s by default): it is
    # announced to the other end of each link, which drops the link after that long without
    # a message from this session. So a host's own lease is how soon its router notices that
    # its cable was pulled and withdraws its liveliness tokens. None: zenoh's (or the file's).
    lease: float | None = Field(None, gt=0.05, le=3600.0)
    extra: dict[str, Any] = {}

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for e in v:
            if not _ENDPOINT.match(e):
                raise ValueError(f"endpoint {e!r}: expected e.g. 'tcp/127.0.0.1:7447'")
        return v

    def _check_local(self) -> None:
        if self.allow_remote:
            return
        for e in (*self.listen, *self.connect):
            m = _ENDPOINT.match(e)
            if m is None or m.group(2) not in _LOOPBACK:
                raise ZenohConfigError(f"endpoint {e!r} is not on loopback; set "
                                       "allow_remote=True to leave 127.0.0.1")

    def to_config(self) -> zenoh.Config:
        """The :class:`zenoh.Config` for these settings."""
        self._check_local()
        pristine = zenoh.Config()
        if self.config_file is not None:
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except (zenoh.ZError, OSError, ValueError) as exc:
                raise ZenohConfigError(f"zenoh config {self.config_file}: {exc}") from exc
        else:
            conf = zenoh.Config()
        defaults: dict[str, Any] = {
            "mode": Mode.PEER.value,
            "scouting/multicast/enabled": False,
            "listen/endpoints": [],
            "connect/endpoints": [],
        }
        explicit: dict[str, Any] = {}
        fields = self.model_fields_set
        if "mode" in fields:
            explicit["mode"] = self.mode.value
        if "multicast_scouting" in fields:
            explicit["scouting/multicast/enabled"] = self.multicast_scouting
        if self.listen:
            explicit["listen/endpoints"] = list(self.listen)
        if self.connect:
            explicit["connect/endpoints"] = list(self.connect)
        if self.lease is not None:
            explicit[LEASE_KEY] = round(self.lease * 1000)
        explicit.update(self.extra)
        try:
            for key, value in defaults.items():
                if key not in explicit and conf.get_json(key) == pristine.get_json(key):
                    conf.insert_json5(key, json.dumps(value))
            for key, value in explicit.items():
                conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ZenohConfigError(f"zenoh config: {exc}") from exc
        try:
            if KEEP_ALIVE_KEY not in explicit and (
                    conf.get_json(KEEP_ALIVE_KEY) == pristine.get_json(KEEP_ALIVE_KEY)):
                conf.insert_json5(KEEP_ALIVE_KEY, json.dumps(keep_alive(
                    int(json.loads(conf.get_json(LEASE_KEY))))))
        except (zenoh.ZError, TypeError, ValueError) as exc:
            raise ZenohConfigError(f"zenoh config: {exc}") from exc
        if not self.allow_remote:
            self._check_conf_local(conf)
        return conf

    @staticmethod
    def _check_conf_local(conf: zenoh.Config) -> None:
        # A file may have brought endpoints of its own; the loopback rule covers them too.
        for key in ("listen/endpoints", "connect/endpoints"):
            raw = json.loads(conf.get_json(key))
            values = raw if isinstance(raw, list) else [
                e for v in (raw or {}).values() for e in (v if isinstance(v, list) else [])
            ]
            for e in values:
                m = _ENDPOINT.match(str(e))
                if m is None or m.group(2) not in _LOOPBACK:
                    raise ZenohConfigError(f"{key}: {e!r} is not on loopback; set "
                                           "allow_remote=True to leave 127.0.0.1")


def peer_pair(port: int | None = None) -> tuple[ZenohSettings, ZenohSettings]:
    """Settings of two peers joined over loopback tcp: the first listens, the second
    connects (tests and the bench)."""
    port = port or free_port()
    return (ZenohSettings(listen=(loopback(port),)),
            ZenohSettings(connect=(loopback(port),)))


def listener(port: int | None = None) -> ZenohSettings:
    """A peer that listens on loopback ``port`` (the launcher's hub)."""
    return ZenohSettings(listen=(loopback(port or free_port()),))


def connector(*ports: int) -> ZenohSettings:
    """A peer that connects to the given loopback ports."""
    return ZenohSettings(connect=tuple(loopback(p) for p in ports))
