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
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fdir.netem import keys

OPERATOR = "operator"
PLANT = "plant"

_ALL_MESSAGES = ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def robot_user(i: int) -> str:
    return f"robot-{i}"


@dataclass(frozen=True)
class Credential:
    user: str
    password: str

    def zenoh_extra(self) -> dict[str, Any]:
        """What a client session adds to its zenoh config to authenticate."""
        return {"transport/auth/usrpwd/user": self.user,
                "transport/auth/usrpwd/password": self.password}

    def write(self, path: Path) -> Path:
        _write_private(path, json.dumps({"user": self.user, "password": self.password}))
        return path

    @classmethod
    def read(cls, path: Path) -> Credential:
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
            return cls(str(d["user"]), str(d["password"]))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"credentials {path}: unreadable ({exc})") from None


def _write_private(path: Path, text: str) -> None:
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)


@dataclass(frozen=True)
class TeamCredentials:
    """Every process's credentials of one team, kept in one directory: ``<user>.json``
    per process (hand each process only its own) and ``router.usrpwd`` for the router."""

    team: str
    robots: tuple[int, ...]
    directory: Path

    @classmethod
    def create(cls, team: str, robots: Iterable[int], directory: Path) -> TeamCredentials:
        """Fresh random passwords for every process (files that exist are replaced)."""
        tc = cls(team, tuple(robots), directory)
        lines = []
        for user in tc.users:
            cred = Credential(user, secrets.token_urlsafe(24))
            cred.write(tc.path(user))
            lines.append(f"{cred.user}:{cred.password}")
        _write_private(tc.dictionary, "\n".join(lines) + "\n")
        _write_private(directory / "team.json",
                       json.dumps({"team": team, "robots": list(tc.robots)}))
        return tc

    @classmethod
    def open(cls, directory: Path) -> TeamCredentials:
        """The credentials :meth:`create` wrote into ``directory``."""
        try:
            d = json.loads((directory / "team.json").read_text(encoding="utf-8"))
            tc = cls(str(d["team"]), tuple(int(r) for r in d["robots"]), directory)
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

    def credential(self, user: str) -> Credential:
        return Credential.read(self.path(user))

    def router_extra(self) -> dict[str, Any]:
        """The router's zenoh config: authentication and access control."""
        return {"transport/auth/usrpwd/dictionary_file": str(self.dictionary),
                "access_control": access_control(self.team, self.robots)}


def access_control(team: str, robots: Iterable[int]) -> dict[str, Any]:
    """zenoh 1.x ``access_control`` for a team (see the module docstring)."""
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
    subjects: list[dict[str, Any]] = [
        {"id": PLANT, "usernames": [PLANT]}, {"id": OPERATOR, "usernames": [OPERATOR]}]
    policies: list[dict[str, Any]] = [
        {"id": "everyone", "rules": ["deliver", "listen"],
         "subjects": [PLANT, OPERATOR, *(robot_user(i) for i in robots)]},
        {"id": "plant", "rules": ["plant", "plant-token"], "subjects": [PLANT]},
        {"id": "operator", "rules": ["operator"], "subjects": [OPERATOR]},
    ]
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
        subjects.append({"id": u, "usernames": [u]})
        policies.append({"id": u, "rules": [u, f"{u}-token", f"{u}-proc", "ask-teammates"],
                         "subjects": [u]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}
