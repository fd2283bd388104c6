"""Hosts for tests: Linux network namespaces on a bridge (fdir.netem.netns), and the team
commands exactly as the *Across machines* section of docs/deployment.md gives them.

``ns_lab`` makes a :class:`~fdir.netem.netns.Lab` on demand and always tears it down: every
process started in it is killed by process group and reaped, then every namespace deleted,
even when the test fails; leftovers of earlier runs of these tests whose creator died are
removed first (by their own name prefix only). Without root (or without ``ip netns``) the
tests skip and say why.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import string
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from fdir.netem import netns
from fdir.netem.netns import Lab, LineReader, Proc, Procs

ROOT = Path(__file__).resolve().parents[1]
DEPLOYMENT = ROOT / "docs" / "deployment.md"
FDIR = [sys.executable, "-m", "fdir.cli"]
# The lab's processes run at this niceness (root: the tests need it for namespaces anyway).
# Seven hosts share two cores here with whatever else the machine runs; real hosts have
# their own. At the same priority, a busy machine (load 11-23) made the realtime team
# act on stale data and diverge before anything was tested; with it, the lab's processes
# get the CPU they need first (about one core), as on hosts of their own. What they
# decide, and when, is still only what their own clocks and messages say.
# FDIR_NETNS_NICE=0 runs them like everything else.
NICE = int(os.environ.get("FDIR_NETNS_NICE", "-10"))


ACROSS = "## Across machines"
SECURE = "## Secure teams"


def deployment_commands(section: str = ACROSS) -> list[str]:
    """The ``fdir ...`` lines of one section of docs/deployment.md (*Across machines* by
    default)."""
    text = DEPLOYMENT.read_text(encoding="utf-8")
    start = text.index(section)
    # up to the next heading (## Secure teams follows, with its own commands)
    end = min((i for i in (text.find("\n## ", start + 1), text.find("\n### ", start + 1))
               if i > 0), default=len(text))
    section = text[start:end]
    lines: list[str] = []
    for block in re.findall(r"```sh\n(.*?)```", section, flags=re.S):
        lines += [ln.strip() for ln in block.splitlines() if ln.strip().startswith("fdir ")]
    return lines


def command(prefix: str, *, without: str | None = None, section: str = ACROSS,
            **subs: str) -> list[str]:
    """The one line of the deployment page's ``section`` starting with ``prefix`` (and not containing
    ``without``), its ``$NAME`` placeholders filled in, as an argv that runs this
    checkout's fdir."""
    found = [ln for ln in deployment_commands(section)
             if ln.startswith(prefix) and (without is None or without not in ln)]
    assert len(found) == 1, f"docs/deployment.md: {len(found)} lines start with {prefix!r}: {found}"
    argv = shlex.split(string.Template(found[0]).substitute(subs))
    assert argv[0] == "fdir"
    return [*FDIR, *argv[1:]]


@dataclass
class Watch:
    """``fdir status --watch --json --connect ...``: the team's snapshots, one a line."""

    proc: Proc
    reader: LineReader
    last: dict[str, Any] = field(default_factory=dict)

    def wait_for(self, pred: Callable[[dict[str, Any]], bool], timeout: float) -> bool:
        """True once a snapshot satisfies ``pred`` (each line is a signal: no sleep)."""
        deadline = time.monotonic() + timeout
        if self.last and pred(self.last):
            return True
        while (left := deadline - time.monotonic()) > 0:
            line = self.reader.next(left)
            if line is None:
                return False
            try:
                doc = json.loads(line)
            except ValueError:
                continue
            self.last = doc
            if pred(doc):
                return True
        return False


@dataclass
class NsTeam:
    """One test's lab and processes."""

    lab: Lab
    procs: Procs
    env: dict[str, str]
    nice: int = NICE
    watched: Watch | None = None  # the last watch started

    def start(self, name: str, host: str, argv: Sequence[str], *, pipe: bool = False,
              nice: int | None = None) -> Proc:
        """Start a process on ``host``: a team's process (a router, the plant, a robot) at
        :data:`NICE`; ``nice=0`` for an observer, which on real machines would not share
        the robots' CPU either."""
        return self.procs.start(name, host, argv, pipe=pipe, env=self.env,
                                nice=self.nice if nice is None else nice)

    def router(self, name: str, host: str, argv: Sequence[str], timeout: float = 30.0) -> Proc:
        """Start a router and wait for its "listening" line."""
        p = self.start(name, host, argv, pipe=True)
        line = LineReader(p.popen).next(timeout)
        assert line is not None and "listening" in line, f"{name}: {line!r}\n{p.tail()}"
        return p

    def watch(self, host: str, router: str, team: str = "lab") -> Watch:
        """``fdir status`` as docs/deployment.md has it, through ``router`` (an address), with
        ``--watch --json``, run on ``host`` (for ``team``: the page's is "lab").
        :attr:`watched` is the first one started."""
        base = command("fdir status", ROUTER=router)
        assert base[-2:] == ["--team", "lab"], base
        name = "watch" if team == "lab" else f"watch {team}"
        p = self.start(name, host, [*base[:-1], team, "--watch", "--json"], pipe=True, nice=0)
        w = Watch(p, LineReader(p.popen))
        if self.watched is None:
            self.watched = w
        return w

    def run(self, host: str, *argvs: Sequence[str], timeout: float = 60.0
            ) -> list[tuple[int, str, str]]:
        """Run commands on ``host`` side by side (a user's commands: not niced, see
        :meth:`start`); (exit code, stdout, stderr) of each."""
        ps = [subprocess.Popen(self.lab.argv(host, a), stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=self.env,
                               start_new_session=True) for a in argvs]
        out: list[tuple[int, str, str]] = []
        try:
            for p in ps:
                o, e = p.communicate(timeout=timeout)
                out.append((p.returncode, o, e))
        finally:
            for p in ps:
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
        return out


@pytest.fixture
def ns_lab(tmp_path: Path) -> Iterator[Callable[[Sequence[str]], NsTeam]]:
    why = netns.unavailable()
    if why is not None:
        pytest.skip(f"no network namespaces here: {why}")
    netns.remove_leftovers()
    made: list[NsTeam] = []
    env = dict(os.environ, FDIR_STATE=str(tmp_path / "state"), PYTHONUNBUFFERED="1")

    def make(hosts: Sequence[str]) -> NsTeam:
        lab = Lab.create(hosts, subnet=f"10.47.{len(made) + 11}")
        logs = tmp_path / f"logs{len(made)}"
        logs.mkdir()
        team = NsTeam(lab, Procs(lab, logs), env)
        made.append(team)
        return team

    try:
        yield make
    finally:
        for t in made:
            try:
                t.procs.reap()
            finally:
                left = t.lab.close()
                assert not left, f"namespaces left behind: {left}"
        mine = [n for t in made for n in (t.lab.bridge_ns, *(h.netns for h in
                                                              t.lab.hosts.values()))]
        assert not set(mine) & set(netns.namespaces())
