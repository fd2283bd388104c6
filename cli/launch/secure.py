"""``--secure``: who may publish on a team's keys.

The launcher (or ``fdir router --secure`` for a team started by hand) generates one
user name and password per process: ``robot-<i>`` for each robot, ``plant``, and ``operator``
(the commands ``inject``, ``net``, ``status``). The router authenticates every session
with zenoh's user-password authentication (``transport/auth/usrpwd``, a dictionary file of
``user:password`` lines) and filters what each may do with zenoh's ``access_control``
(default deny):

- robot i may put only on its own keys (``robot/<i>/yhat|input|status|event|report``) and
  declare only its own liveliness token;
- only the plant may put measurements (``robot/*/meas``), Truth and its report, and answer
  fault commands (the ``plant/fault`` queryable);
- only the operator may put network commands and query (inject) faults;
- everyone authenticated may subscribe to the team's keys and see its liveliness tokens.

A session without credentials (or with wrong ones) is refused by the router. Files are
written with mode 0600. Without ``--secure`` none of this exists and nothing changes.

``--tls`` adds a team CA and a certificate per process (cli/launch/tls.py): the router
listens on ``tls/`` with mutual TLS, so a process without a certificate of the team's CA
cannot open a link at all, and each access-control subject is a user name and the common
name of its certificate together. A second router of the team (two sites, ``fdir router
--connect``) joins the first with a password of its own (``router.json``) and its router
certificate; each router lets the other's link carry everything on the team's keys and
applies the rules to its own clients. That needs TLS: without a certificate, the joined
router's link could not be told from a client's by the other side.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fdir.netem import keys

OPERATOR = "operator"
PLANT = "plant"
#: A router joining another (``fdir router --secure --tls --connect``): its user name, and
#: the common name of every router's certificate (cli/launch/tls.py issues it as ROUTER).
ROUTER_USER = "router"

_ALL_MESSAGES = ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def robot_user(i: int) -> str:
    return f"robot-{i}"


_TLS = "transport/link/tls"


@dataclass(frozen=True)
class TlsFiles:
    """One process's TLS material: the team CA's certificate, its own certificate and key."""

    ca: Path
    cert: Path
    key: Path

    def check(self) -> None:
        for what, p in (("CA certificate", self.ca), ("certificate", self.cert),
                        ("private key", self.key)):
            if not p.is_file():
                raise ValueError(f"TLS {what} {p}: no such file")

    def client_extra(self) -> dict[str, Any]:
        """What a client session adds to its zenoh config: trust only the team's CA, and
        present its own certificate (mutual TLS)."""
        return {f"{_TLS}/root_ca_certificate": str(self.ca),
                f"{_TLS}/connect_certificate": str(self.cert),
                f"{_TLS}/connect_private_key": str(self.key),
                f"{_TLS}/enable_mtls": True,
                f"{_TLS}/verify_name_on_connect": True}

    def router_extra(self) -> dict[str, Any]:
        """The router's: its certificate on the listening side, and every client must
        present a certificate signed by the team's CA."""
        return {f"{_TLS}/root_ca_certificate": str(self.ca),
                f"{_TLS}/listen_certificate": str(self.cert),
                f"{_TLS}/listen_private_key": str(self.key),
                f"{_TLS}/enable_mtls": True}


@dataclass(frozen=True)
class Credential:
    """One process's credentials: its zenoh user and password, and with ``--tls`` its
    certificate, key and the team CA's certificate (cli/launch/tls.py)."""

    user: str
    password: str
    tls: TlsFiles | None = None

    def zenoh_extra(self) -> dict[str, Any]:
        """What a client session adds to its zenoh config to authenticate."""
        extra: dict[str, Any] = {"transport/auth/usrpwd/user": self.user,
                                 "transport/auth/usrpwd/password": self.password}
        if self.tls is not None:
            extra.update(self.tls.client_extra())
        return extra

    def write(self, path: Path) -> Path:
        d: dict[str, Any] = {"user": self.user, "password": self.password}
        if self.tls is not None:  # names next to the file: copy them along with it
            d["tls"] = {"ca": self.tls.ca.name, "cert": self.tls.cert.name,
                        "key": self.tls.key.name}
        write_private(path, json.dumps(d))
        return path

    @classmethod
    def read(cls, path: Path) -> Credential:
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
            tls = None
            if d.get("tls") is not None:
                here = path.resolve().parent
                t = d["tls"]
                tls = TlsFiles(here / str(t["ca"]), here / str(t["cert"]), here / str(t["key"]))
            return cls(str(d["user"]), str(d["password"]), tls)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"credentials {path}: unreadable ({exc})") from None


def client_extra(path: Path, tls: bool, connect: Sequence[str]) -> dict[str, Any]:
    """The zenoh config a hand-started process adds for its credentials file ``path``
    (``--credentials FILE``, with ``--tls``: its certificate too). A TLS team's endpoints
    must all be ``tls/`` and a ``tls/`` endpoint needs ``--tls``, so nothing goes out in
    the clear by mistake. Raises ValueError saying what is wrong."""
    cred = Credential.read(path)
    plain = [e for e in connect if not e.startswith("tls/")]
    if tls:
        if cred.tls is None:
            raise ValueError(f"{path} names no TLS certificate: its team's credentials were "
                             "made without --tls (fdir router --secure --tls)")
        cred.tls.check()
        if plain or not connect:
            raise ValueError("--tls: connect to the router's tls/ endpoint (e.g. --connect "
                             f"tls/HOST:7447), not {', '.join(plain) or 'nothing'}")
    elif len(plain) < len(connect):
        raise ValueError("a tls/ endpoint: give --tls (and the credentials of a team made "
                         "with fdir router --secure --tls)")
    return cred.zenoh_extra()


def write_private(path: Path, text: str) -> None:
    """``text`` into ``path`` with mode 0600, in a directory of mode 0700 (made if missing)."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)


@dataclass(frozen=True)
class TeamCredentials:
    """Every process's credentials of one team, kept in one directory: ``<user>.json``
    per process (hand each process only its own; with ``--tls`` also its ``<user>.pem``,
    ``<user>.key`` and ``ca.pem``) and ``router.usrpwd`` (and ``ca.key``) for the router."""

    team: str
    robots: tuple[int, ...]
    directory: Path
    tls: bool = False

    @classmethod
    def create(cls, team: str, robots: Iterable[int], directory: Path, *, tls: bool = False
               ) -> TeamCredentials:
        """Fresh random passwords for every process (files that exist are replaced), and
        with ``tls`` a new team CA and a certificate per process."""
        tc = cls(team, tuple(robots), directory.resolve())
        creds = [Credential(user, secrets.token_urlsafe(24)) for user in tc.users]
        write_private(tc.dictionary,
                      "".join(f"{c.user}:{c.password}\n" for c in creds))
        tc._write(creds)
        return tc.with_tls() if tls else tc

    def _write(self, creds: Iterable[Credential]) -> None:
        for c in creds:
            c.write(self.path(c.user))
        write_private(self.directory / "team.json",
                      json.dumps({"team": self.team, "robots": list(self.robots),
                                  "tls": self.tls}))

    def with_tls(self) -> TeamCredentials:
        """These credentials with TLS: a new team CA, a certificate per process (the
        passwords stay); what :meth:`create` does with ``tls``, for a directory made
        without it."""
        from fdir.cli.launch import tls

        tc = TeamCredentials(self.team, self.robots, self.directory, tls=True)
        tls.create_ca(self.directory, self.team)
        tc._write(Credential(c.user, c.password, tls.issue(self.directory, c.user, self.team))
                  for c in (self.credential(u) for u in self.users))
        return tc

    @classmethod
    def open(cls, directory: Path) -> TeamCredentials:
        """The credentials :meth:`create` wrote into ``directory``."""
        directory = directory.resolve()
        try:
            d = json.loads((directory / "team.json").read_text(encoding="utf-8"))
            tc = cls(str(d["team"]), tuple(int(r) for r in d["robots"]), directory,
                     tls=bool(d.get("tls", False)))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"credentials directory {directory}: no usable team.json "
                             f"({exc})") from None
        if not tc.dictionary.is_file():
            raise ValueError(f"credentials directory {directory}: no router.usrpwd")
        return tc

    @property
    def users(self) -> list[str]:
        return [PLANT, OPERATOR, *(robot_user(i) for i in self.robots)]

    @property
    def dictionary(self) -> Path:
        return self.directory / "router.usrpwd"

    def path(self, user: str) -> Path:
        return self.directory / f"{user}.json"

    def files_of(self, user: str) -> list[Path]:
        """What process ``user`` needs on its machine (``--credentials`` is the first)."""
        c = self.credential(user)
        return [self.path(user), *(() if c.tls is None else (c.tls.cert, c.tls.key, c.tls.ca))]

    def credential(self, user: str) -> Credential:
        return Credential.read(self.path(user))

    def router_credential(self) -> Credential:
        """The password a router joining another (``--connect``) authenticates with,
        made (and added to the dictionary) the first time; ``router.json`` in the
        directory. Only with TLS: without a certificate, the joined router's link could
        not be told from a client's by the other side's access control."""
        path = self.path(ROUTER_USER)
        if path.is_file():
            return Credential.read(path)
        cred = Credential(ROUTER_USER, secrets.token_urlsafe(24))
        lines = [ln for ln in self.dictionary.read_text(encoding="utf-8").splitlines()
                 if ln and not ln.startswith(f"{ROUTER_USER}:")]
        write_private(self.dictionary, "".join(f"{ln}\n" for ln in
                                               [*lines, f"{cred.user}:{cred.password}"]))
        return Credential.read(cred.write(path))

    def router_extra(self, listen: Iterable[str] = (), names: Iterable[str] = (), *,
                     joining: bool = False) -> dict[str, Any]:
        """The router's zenoh config: authentication and access control; with TLS, a
        router certificate issued now for the names clients reach it by (``listen``'s
        hosts, loopback, this host, ``names``) and mutual TLS. ``joining`` (TLS only):
        this router connects to another of the team (``--connect``), with the router's
        password and its certificate as a client's."""
        if joining and not self.tls:
            raise ValueError("--secure between routers needs --tls: the access control of "
                             "the router joined can tell the joining router's link from a "
                             "client's only by its certificate")
        extra: dict[str, Any] = {
            "transport/auth/usrpwd/dictionary_file": str(self.dictionary),
            "access_control": access_control(self.team, self.robots, tls=self.tls)}
        if self.tls:
            from fdir.cli.launch import tls

            cred = self.router_credential()  # in the dictionary of every router of the team
            files = tls.issue(self.directory, tls.ROUTER, self.team,
                              server_names=tls.router_names(listen, names))
            extra.update(files.router_extra())
            if joining:
                extra.update({"transport/auth/usrpwd/user": cred.user,
                              "transport/auth/usrpwd/password": cred.password,
                              f"{_TLS}/connect_certificate": str(files.cert),
                              f"{_TLS}/connect_private_key": str(files.key)})
        return extra


def access_control(team: str, robots: Iterable[int], *, tls: bool = False) -> dict[str, Any]:
    """zenoh 1.x ``access_control`` for a team (see the module docstring). With ``tls``
    each subject is a user name AND the common name of its TLS certificate (zenoh matches
    every attribute a subject lists), so one process's password with another's
    certificate is nobody."""
    p = keys.prefix(team)
    rules: list[dict[str, Any]] = [
        # What the router passes on to a member, and what any member may ask for.
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": _ALL_MESSAGES, "key_exprs": [f"{p}/**"]},
        {"id": "listen", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber",
                      "liveliness_query"], "key_exprs": [f"{p}/**"]},
        {"id": "plant", "permission": "allow", "flows": ["ingress"],
         "messages": ["put", "reply", "declare_queryable"],
         "key_exprs": [keys.measurements(team), keys.all_robots(team, keys.Channel.MEAS),
                       keys.truth(team), keys.plant_report(team), keys.fault(team),
                       keys.control(team), keys.proc(team, "plant", 0)]},
        {"id": "plant-token", "permission": "allow", "flows": ["ingress"],
         "messages": ["liveliness_token"], "key_exprs": [keys.alive(team, "plant", 0)]},
        {"id": "ask-teammates", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"], "key_exprs": [keys.proc_all(team, "robot")]},
        {"id": "operator", "permission": "allow", "flows": ["ingress"],
         "messages": ["put", "query"],
         "key_exprs": [keys.net_cmd(team), keys.fault(team), keys.proc_all(team)]},
    ]
    if tls:
        # Another router of the team (two sites): everything on the team's keys, both ways;
        # each router applies the rules above to its own clients. Recognised by its
        # certificate alone: the router it joined sent no password on that link.
        rules.append({"id": "router-link", "permission": "allow",
                      "flows": ["ingress", "egress"], "messages": _ALL_MESSAGES,
                      "key_exprs": [f"{p}/**"]})

    def subject(user: str) -> dict[str, Any]:
        return {"id": user, "usernames": [user], **({"cert_common_names": [user]} if tls else {})}

    subjects = [subject(PLANT), subject(OPERATOR)]
    policies: list[dict[str, Any]] = [
        {"id": "everyone", "rules": ["deliver", "listen"],
         "subjects": [PLANT, OPERATOR, *(robot_user(i) for i in robots)]},
        # The plant asks the robots too: a restarted plant resumes the bodies where they are.
        {"id": "plant", "rules": ["plant", "plant-token", "ask-teammates"], "subjects": [PLANT]},
        {"id": "operator", "rules": ["operator"], "subjects": [OPERATOR]},
    ]
    if tls:
        subjects.append({"id": ROUTER_USER, "cert_common_names": [ROUTER_USER]})
        policies.append({"id": ROUTER_USER, "rules": ["router-link"], "subjects": [ROUTER_USER]})
    own = (keys.Channel.YHAT, keys.Channel.INPUT, keys.Channel.STATUS, keys.Channel.EVENT,
           keys.Channel.REPORT)
    for i in robots:
        u = robot_user(i)
        rules.append({"id": u, "permission": "allow", "flows": ["ingress"],
                      "messages": ["put"],
                      "key_exprs": [keys.robot_key(team, i, c) for c in own]})
        rules.append({"id": f"{u}-token", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"],
                      "key_exprs": [keys.alive(team, "robot", i)]})
        # Its own process queryable (info, stop), and asking its teammates' (whether they
        # excluded it while it was cut off).
        rules.append({"id": f"{u}-proc", "permission": "allow", "flows": ["ingress"],
                      "messages": ["declare_queryable", "reply"],
                      "key_exprs": [keys.proc(team, "robot", i)]})
        subjects.append(subject(u))
        policies.append({"id": u, "rules": [u, f"{u}-token", f"{u}-proc", "ask-teammates"],
                         "subjects": [u]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}
