"""A team found by name: the proc queryables, one wildcard query, the wire and key pieces,
and the namespace lab itself (its own namespaces made and removed; root only)."""

from __future__ import annotations

import functools
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from fdir.cli.launch import remote as rm
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.model import load_scenario
from fdir.netem import keys, netns
from fdir.netem.errors import WireError
from fdir.netem.wire import ProcCommand, ProcInfo, decode, encode
from fdir.netem.zconfig import ZenohSettings, peer_pair
from fdir.netem.zenoh_transport import ZenohTransport

T = "lab"


def _info(robot: int, **kw: object) -> ProcInfo:
    fields: dict[str, object] = dict(
        sender=robot, role="robot" if robot else "plant", robot=robot, pid=7, host="h",
        robots=(1, 2, 3), dim=2, dt=0.01, status_hz=5.0)
    fields.update(kw)
    return ProcInfo.model_validate(fields)


def test_proc_messages_and_keys() -> None:
    info = _info(2, members=(1, 2, 3), isolated=(3,), network="{}")
    assert decode(encode(info)) == info
    cmd = decode(encode(ProcCommand(action="stop")), keys.proc(T, "robot", 2))
    assert isinstance(cmd, ProcCommand) and cmd.action == "stop"
    with pytest.raises(WireError, match="sender_mismatch"):
        decode(encode(ProcCommand(action="info", sender=3)), keys.proc(T, "robot", 3))
    with pytest.raises(ValueError, match="sender"):
        _info(2, sender=3)
    with pytest.raises(ValueError, match="role"):
        _info(0, role="robot")
    # A restarted process starts from these: the team's epoch, where the robot is.
    info = _info(2, epoch=1.7e9, position=(0.5, -1.25))
    assert decode(encode(info)) == info
    for bad, reason in (((0.5,), "size_mismatch"), ((0.5, float("nan")), "not_finite")):
        with pytest.raises(WireError, match=reason):
            decode(encode(info.model_copy(update={"position": bad})))
    info_key = keys.parse(keys.proc(T, "plant", 0))
    assert info_key is not None and info_key.channel is keys.Channel.PROC
    assert keys.proc_all(T) == "fdir/lab/proc/**"
    assert keys.proc_all(T, "robot") == "fdir/lab/proc/robot/*"


@pytest.fixture
def pair() -> Iterator[tuple[ZenohTransport, ZenohTransport]]:
    a_conf, b_conf = peer_pair()
    a = ZenohTransport.open(a_conf, name="a")
    b = ZenohTransport.open(b_conf, name="b")
    try:
        yield a, b
    finally:
        b.close()
        a.close()


@pytest.mark.timeout(60)
def test_one_wildcard_query_reaches_every_process_and_stop_is_answered(
        pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    from fdir.cli.procs.remote import declare_proc_queryable

    a, b = pair
    spec = RunSpec(scenario=load_scenario("team"), team=T)
    stopped: list[int] = []
    for robot in (0, 1, 2):
        declare_proc_queryable(a, spec, robot, lambda: {"t": 1.5},
                               functools.partial(stopped.append, robot))
    # Ready means declared: a token declared after the queryables (as every process does).
    a.declare_token(keys.alive(T, "plant", 0))
    assert b.wait_alive([keys.alive(T, "plant", 0)], 10)
    found = rm.find_team(b, T, "peer", timeout=3.0)
    assert sorted(found.procs) == ["plant", "robot 1", "robot 2"]
    assert found.robots == (1, 2, 3, 4, 5) and found.plant is not None
    assert all(p.pid == os.getpid() and p.t == 1.5 for p in found.procs.values())
    assert found.inconsistent() == []
    procs, errors = rm.ask_all(b, T, "stop", 3.0)
    assert errors == [] and all(p.stopping for p in procs.values())
    assert sorted(stopped) == [0, 1, 2]
    with pytest.raises(rm.TeamNotFoundError, match="no process of team 'other'"):
        rm.find_team(b, "other", "peer", timeout=0.5)


def test_lease_setting_reaches_the_zenoh_config() -> None:
    conf = ZenohSettings(lease=2.0).to_config()
    assert conf.get_json("transport/link/tx/lease") == "2000"
    # A keep-alive every 0.1 s at least: zenoh also gives a link it drops that long to
    # flush, which delays the withdrawal of a dead host's tokens.
    assert conf.get_json("transport/link/tx/keep_alive") == "20"
    assert ZenohSettings().to_config().get_json("transport/link/tx/keep_alive") == "100"
    assert ZenohSettings(lease=0.2).to_config().get_json("transport/link/tx/keep_alive") == "4"
    mine = ZenohSettings(lease=2.0, extra={"transport/link/tx/keep_alive": 8}).to_config()
    assert mine.get_json("transport/link/tx/keep_alive") == "8"
    with pytest.raises(ValueError):
        ZenohSettings(lease=0.0)


def test_a_host_lease_is_the_deadline_of_its_exclusion() -> None:
    """``fdir agent|plant --lease L``: zenoh's session lease is L minus what the router's
    close, a teammate's confirmation and its tick take, so the exclusion lands within L
    (tests/test_netns_team.py measures it); a router's --lease stays zenoh's own."""
    from fdir.cli.commands import app
    from fdir.cli.procs.agent import QUICK_LOSS_S
    from fdir.cli.procs.lease import MARGIN_S, MIN_LEASE_S, session_lease
    from typer.testing import CliRunner

    assert MARGIN_S >= 0.1 + QUICK_LOSS_S + 0.01  # keep-alive interval, confirmation, a tick
    assert session_lease(2.0) == pytest.approx(2.0 - MARGIN_S)
    assert session_lease(MIN_LEASE_S) >= MARGIN_S
    with pytest.raises(ValueError, match="at least"):
        session_lease(MIN_LEASE_S - 0.01)
    res = CliRunner().invoke(app, ["agent", "--id", "1", "--scenario", "team", "--lease",
                                   "0.5"])
    assert res.exit_code == 2, res.output
    from fdir.cli.commands.proc import _spec
    from fdir.cli.procs.runspec import Mode

    rs = _spec(spec=None, scenario=Path("team"), team=T, connect=None, mode=Mode.REALTIME,
               speed=1.0, seed=None, robots=None, topology=None, zenoh_config=None,
               allow_remote=False, until_stopped=True, lease=2.0)
    assert rs.zenoh.lease == pytest.approx(2.0 - MARGIN_S)
    assert rs.zenoh.to_config().get_json("transport/link/tx/lease") == "1500"


@pytest.mark.timeout(60)
def test_lab_makes_hosts_on_a_bridge_and_removes_everything() -> None:
    why = netns.unavailable()
    if why is not None:
        pytest.skip(f"no network namespaces here: {why}")
    with pytest.raises(ValueError, match="distinct"):
        netns.Lab.create(["a", "a"])
    lab = netns.Lab.create(["ha", "hb"], subnet="10.47.99")
    try:
        names = set(netns.namespaces())
        made = {lab.bridge_ns, lab.host("ha").netns, lab.host("hb").netns}
        assert made <= names
        assert (lab.addr("ha"), lab.addr("hb")) == ("10.47.99.1", "10.47.99.2")
        assert lab.link_up("ha")
        lab.link("ha", up=False)
        assert not lab.link_up("ha")
        lab.link("ha", up=True)
        assert lab.link_up("ha")
        # A live lab (this process runs) is no leftover.
        assert not set(netns.remove_leftovers()) & made
    finally:
        assert lab.close() == []
    assert not made & set(netns.namespaces())


def test_a_robot_knows_it_is_cut_off_only_when_nothing_comes(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """AgentProcess._quiet_for (once a tick, realtime): cut off once neither a measurement
    nor any neighbour's estimate came for cut_off_s; either one alone keeps it going, and a
    tick that came late (this process held up) starts the count again."""
    from types import SimpleNamespace
    from typing import cast

    from fdir.cli.procs import agent as ag

    now = [100.0]
    monkeypatch.setattr("fdir.cli.procs.agent.time", SimpleNamespace(monotonic=lambda: now[0]))
    p = SimpleNamespace(latest_step=5, inbox=SimpleNamespace(newest={2: 5, 5: 5}),
                        _mark=(-1, -1), _fresh_at=0.0, _tick_at=0.0, cut_off_s=1.0,
                        _take_meas=lambda: None)
    quiet = functools.partial(ag.AgentProcess._quiet_for, cast(ag.AgentProcess, p))

    def ticks(n: int, meas: bool = False, est: bool = False) -> list[float | None]:
        out = []
        for _ in range(n):
            now[0] += 0.01
            p.latest_step += meas
            p.inbox.newest[2] += est
            out.append(quiet())
        return out

    assert ticks(1) == [None]  # (the first tick marks what has come so far)
    assert ticks(150, meas=True) == [None] * 150  # teammates silent, the plant talks
    assert ticks(150, est=True) == [None] * 150  # the plant silent, a neighbour talks
    got = ticks(100)
    assert got[:98] == [None] * 98 and got[-1] == pytest.approx(1.0)  # nothing: cut off
    now[0] += 0.6  # this process was held up longer than half of it: not a silence
    assert quiet() is None
    assert ticks(99)[-1] is None and ticks(2)[-1] is not None
