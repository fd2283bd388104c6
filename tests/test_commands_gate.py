"""Fault and network commands a team receives over the network: the same checks as the
command line, refused ones counted and logged, never raised into the process; fuzzed like
the y_hat messages (tests/test_netem_wire.py)."""

from __future__ import annotations

from typing import Any, Literal

import pytest
from fdir.cli.procs.agent import AgentProcess
from fdir.cli.procs.plant import PlantProcess
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.model import ScenarioError, load_scenario, packaged_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.netem import keys
from fdir.netem.clock import Clock
from fdir.netem.commands import REFUSED, fault_command_spec, net_command_error
from fdir.netem.config import NetworkConfig, check_selectors, parse_net_spec
from fdir.netem.emulator import EmulatedTransport
from fdir.netem.errors import NetSpecError, WireError
from fdir.netem.transport import MemoryBus
from fdir.netem.wire import FaultAck, FaultCommand, Limits, NetCommand, decode, encode
from fdir.plant.faults import FaultError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

TEAM = "w"
SC = load_scenario(packaged_scenario("team"))  # 5 robots on a ring, thresholds in the file
LIM = Limits(max_robot=SC.team.robots, dim=SC.dim)
SPEC = RunSpec(scenario=SC, team=TEAM, mode="realtime", seed=SC.seed, until_stopped=True)
RING = SC.topology()


def _agent() -> AgentProcess:
    a = AgentProcess(SPEC, 1)
    a._emu = EmulatedTransport(MemoryBus().transport(), team=TEAM, robot=1,
                               scheduler=Clock(SC.dt), listen_commands=False,
                               sources=a.neighbours)
    return a


# ---- the checks, side by side with the command line -----------------------------------------


@pytest.mark.parametrize("spec", ["1-9:down", "9>1:loss=5%", "1-3:down", "0-1:down"])
def test_a_link_outside_the_team_or_not_an_edge_is_refused_everywhere(spec: str) -> None:
    with pytest.raises((NetSpecError, ScenarioError)):
        apply_overrides(SC, net=[spec])  # --net on run / up / calibrate, and the file
    try:
        cmd = NetCommand.from_spec(spec)  # what `fdir net` sends
    except (NetSpecError, ValueError):
        return  # refused before it is a command at all ("0-1")
    assert net_command_error(cmd, RING.ids, RING.edges) is not None
    a = _agent()
    a._on_net(keys.net_cmd(TEAM), cmd)
    assert a.gate.counts() == {REFUSED: 1}
    assert a.emu.config == NetworkConfig()


def test_pair_says_a_non_edge_is_meant() -> None:
    sc = apply_overrides(SC, net=["pair:1-3:down"])
    assert sc.network.links[0].link == "pair:1-3"
    assert sc.network.settings_for(1, 3).down and sc.network.settings_for(3, 1).down
    assert not sc.network.settings_for(1, 2).down
    cmd = NetCommand.from_spec("pair:1-3:down")
    assert net_command_error(cmd, RING.ids, RING.edges) is None
    with pytest.raises(NetSpecError, match="pair"):
        parse_net_spec("pair:*-3:down")
    with pytest.raises(NetSpecError, match=r"not neighbours.*pair:1-3"):
        check_selectors(["1-3"], RING.ids, RING.edges)


def test_an_accepted_command_applies_and_counts_nothing() -> None:
    a = _agent()
    a._on_net(keys.net_cmd(TEAM), NetCommand.from_spec("2>1:loss=5%"))
    assert a.gate.counts() == {}
    assert a.emu.settings_for(2).loss == pytest.approx(0.05)


def test_net_errors_carry_no_pydantic_prefix() -> None:
    with pytest.raises(NetSpecError) as exc:
        parse_net_spec("delay=-5ms")
    assert "Value error" not in str(exc.value)
    with pytest.raises(ScenarioError) as exc2:
        apply_overrides(SC, net=["1-2:loss=2"])
    assert "Value error" not in str(exc2.value)


def test_fault_commands_get_the_checks_of_fdir_inject() -> None:
    plant = PlantProcess(SPEC)
    key = keys.fault(TEAM)
    bad = [FaultCommand(action="inject", robot=1, fault={"kind": "bias", "value": (1.0,)}),
           FaultCommand(action="inject", robot=1, fault={"kind": "nonsense"}),
           FaultCommand(action="inject", robot=2, fault={"kind": "gain", "value": (2.0, 0.0)})]
    for cmd in bad:
        reply = plant._on_fault(key, cmd)
        assert isinstance(reply, FaultAck) and not reply.ok and reply.message
        with pytest.raises(FaultError):
            fault_command_spec(cmd, SC.ids, SC.dim, 0.0)
    assert plant.gate.counts() == {REFUSED: len(bad)}
    ok = plant._on_fault(key, FaultCommand(action="inject", robot=3, fault={"kind": "stop"}))
    assert isinstance(ok, FaultAck) and ok.ok, ok


# ---- fuzz ------------------------------------------------------------------------------------

_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                     st.floats(allow_nan=True, allow_infinity=True),
                     st.text(max_size=12), st.sampled_from(["50ms", "10%", "1e400", "-1s"]))
_net_names = st.sampled_from(["delay", "jitter", "loss", "down", "reorder", "duplicate", "rate",
                              "ge_p", "ge_r", "jitter_dist", "bogus", ""])
_selectors = st.sampled_from(["1-2", "2>1", "1-3", "pair:1-3", "9>1", "1-9", "*>2", "*-*",
                              "0-1", "x", "pair:*-1", "1-1", " 5 - 1 "])


@settings(max_examples=400, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(changes=st.dictionaries(_net_names, _scalars, max_size=4),
       links=st.one_of(st.none(), st.lists(_selectors, max_size=3).map(tuple)),
       replace=st.booleans())
def test_fuzzed_net_commands_never_escape(changes: dict[str, Any],
                                          links: tuple[str, ...] | None, replace: bool) -> None:
    """Whatever arrives: the codec refuses it, or the robot applies it, or it refuses it
    (counted); never an exception, never a half-applied change."""
    try:
        payload = encode(NetCommand.model_construct(changes=changes, links=links,
                                                    replace=replace, sender=0, seq=0,
                                                    stamp=0.0))
        cmd = decode(payload, keys.net_cmd(TEAM), LIM)
    except (WireError, ValueError, TypeError):
        return  # the codec's part: counted by the transport (test_netem_wire)
    assert isinstance(cmd, NetCommand)
    a = _agent()
    before = a.emu.config
    a._on_net(keys.net_cmd(TEAM), cmd)
    why = net_command_error(cmd, RING.ids, RING.edges)
    if a.gate.counts():
        assert a.emu.config == before
    else:
        assert why is None


_fault_fields = st.dictionaries(
    st.sampled_from(["kind", "value", "rate", "tau", "t_start", "t_end", "duration", "period",
                     "duty", "a", "expect", "robot", "junk"]),
    st.one_of(_scalars, st.sampled_from(["bias", "stop", "onset", "gain", "stuck", "ramp",
                                         "intermittent", "sensor_bias"]),
              st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=3).map(tuple)),
    max_size=5)


@settings(max_examples=400, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(robot=st.integers(-3, 9), fault=_fault_fields,
       action=st.sampled_from(["inject", "clear"]))
def test_fuzzed_fault_commands_are_answered_never_raised(
        robot: int, fault: dict[str, Any], action: Literal["inject", "clear"]) -> None:
    try:
        payload = encode(FaultCommand.model_construct(action=action, robot=robot, fault=fault,
                                                      sender=0, seq=0, stamp=0.0))
        cmd = decode(payload, keys.fault(TEAM), LIM)
    except (WireError, ValueError, TypeError):
        return
    assert isinstance(cmd, FaultCommand)
    plant = PlantProcess(SPEC)
    reply = plant._on_fault(keys.fault(TEAM), cmd)
    assert isinstance(reply, FaultAck)
    assert reply.ok == (not plant.gate.counts())
    if reply.ok and action == "inject":
        fault_command_spec(cmd, SC.ids, SC.dim, 0.0)  # the same checks accept it
