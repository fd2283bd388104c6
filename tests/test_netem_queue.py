"""Link queues bounded as netem bounds them (``limit``, in messages) and the offered load
against a link's rate: pure models first, then the emulator, then one short in-process run
of the paper's experiment at rate=20kbit, through `fdir run`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fdir.cli.scenario.model import link_overloads, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.netem import keys
from fdir.netem.clock import Clock
from fdir.netem.config import NetworkConfig, combine, parse_net_spec
from fdir.netem.emulator import EmulatedTransport
from fdir.netem.errors import NetSpecError
from fdir.netem.links import LinkSettings, NetemLink, link_rng
from fdir.netem.load import overloads, tail_drop_problem, yhat_bytes
from fdir.netem.transport import MemoryBus
from fdir.netem.wire import YHat

from tests._short import short_experiment

ROOT = Path(__file__).resolve().parents[1]
DT = 0.01


def test_a_full_link_drops_at_its_tail_until_a_message_leaves() -> None:
    model = NetemLink(LinkSettings(delay=1.0, limit=5), link_rng(0, 2, 1))
    first = [model.transmit(0.0, 100) for _ in range(8)]
    assert [len(d.times) for d in first] == [1] * 5 + [0] * 3
    assert [d.tail_dropped for d in first] == [0] * 5 + [1] * 3
    assert not any(d.lost for d in first)  # a tail drop is not the loss model's
    assert model.held(0.5) == 5
    # Due at 1.0: still held at an offer at 1.0 (the runners offer before they deliver).
    assert model.transmit(1.0, 100).tail_dropped == 1
    assert model.transmit(1.0 + DT, 100).times == (2.0 + DT,)


def test_the_queue_counts_what_waits_for_the_rate_and_what_is_delayed() -> None:
    """1000 B/s for 100 B messages: 10 a second leave; 100 a second come, for 5 s. The
    link never holds more than its limit, and what it drops is what came beyond it."""
    s = LinkSettings(rate=1000, delay=0.2, limit=20)
    model = NetemLink(s, link_rng(0, 2, 1))
    kept = dropped = 0
    most = 0
    for k in range(500):
        d = model.transmit(k * DT, 100)
        kept += len(d.times)
        dropped += d.tail_dropped
        most = max(most, model.held(k * DT))
    assert most == 20 and dropped > 0 and kept + dropped == 500
    # About 10 a second got through: 5 s of service plus the first queue's worth.
    assert 48 <= kept <= 20 + 52


def test_a_tail_drop_spends_its_draws() -> None:
    """The jitter drawn for the k-th message does not depend on how many were dropped
    before it (every message consumes the same draws), as for every other setting."""
    wide = NetemLink(LinkSettings(delay=0.5, jitter=0.1, limit=1000), link_rng(7, 2, 1))
    tight = NetemLink(LinkSettings(delay=0.5, jitter=0.1, limit=3), link_rng(7, 2, 1))
    for k in range(200):
        a, b = wide.transmit(k * DT, 100), tight.transmit(k * DT, 100)
        if b.times:
            assert b.times == a.times, k


def test_limit_is_a_net_setting_with_netems_default() -> None:
    assert LinkSettings().limit == 1000
    assert parse_net_spec("rate=20kbit,limit=50").changes == {"rate": 2500.0, "limit": 50}
    assert combine(NetworkConfig(), ["1>2:limit=7"]).settings_for(1, 2).limit == 7
    with pytest.raises(NetSpecError, match=r"limit = '0'"):
        parse_net_spec("limit=0")
    assert LinkSettings(limit=3).is_ideal  # a limit alone holds nothing back


def test_the_emulator_counts_tail_drops_and_keeps_at_most_limit_in_flight() -> None:
    """Lockstep's way (stamp clock, whole-step delays): a step's messages are offered, then
    the step is delivered. In flight never exceeds the limit, and every copy is counted."""
    bus = MemoryBus()
    sched = Clock()
    rx = EmulatedTransport(bus.transport(), team="q", robot=1, scheduler=sched,
                           config=combine(NetworkConfig(), ["rate=4kbit,delay=50ms,limit=30"]),
                           clock="stamp", quantum=DT, sources=[2])
    tx = bus.transport()
    most = 0
    for k in range(400):
        tx.publish(keys.yhat("q", 2), YHat(sender=2, seq=k, stamp=k * DT, step=k,
                                           members=(1, 2), y_hat=np.zeros((2, 2))))
        most = max(most, rx.counters()["2>1"].in_flight)
        sched.run_until(k * DT)
    c = rx.counters()["2>1"]
    assert most == 30 and c.in_flight <= 30 and c.tail_drops > 200 and c.dropped == 0
    assert c.arrived + c.duplicated == c.delivered + c.dropped + c.tail_drops + c.in_flight


def test_offered_load_against_the_rate_names_both() -> None:
    sc = load_scenario(ROOT / "scenarios" / "paper_experiment.toml")
    assert link_overloads(sc) == []
    slow = apply_overrides(sc, net=["rate=20kbit"])
    size = yhat_bytes(1, sc.ids, sc.dim, (2, 5), 16000)
    found = overloads(slow.network, sc.ids, sorted(sc.topology().edges), sc.dim, sc.dt, 16000)
    assert len(found) == 10 and {o.rate for o in found} == {2500.0}
    assert found[0].offered == pytest.approx(size / sc.dt)
    (line,) = link_overloads(slow)
    assert "2500 B/s" in line and f"{size * 100:.6g} B/s" in line and "1>2" in line, line
    # A rate that carries the team says nothing; one link below it is named alone.
    assert link_overloads(apply_overrides(sc, net=["rate=1mbit"])) == []
    (one,) = link_overloads(apply_overrides(sc, net=["3>4:rate=20kbit"]))
    assert one.startswith("link 3>4: rate 20 kbit/s (2500 B/s)"), one
    problem = tail_drop_problem({"1>2": {"tail_drops": 9}, "2>3": {"tail_drops": 0}}, found)
    assert problem is not None and "link 1>2 (9)" in problem and "2>3" not in problem
    assert tail_drop_problem({"1>2": {"tail_drops": 0}}, found) is None


@pytest.mark.timeout(180)
def test_run_at_20kbit_warns_first_bounds_the_queues_and_names_the_links(
        tmp_path: Path) -> None:
    """The issue's run: `fdir run` on the paper's experiment with --net rate=20kbit warns
    before the run, with both rates; no link holds more than 1000 messages; the tail drops
    are counted and named in the problems. 14 s: the queues fill after about 12 s. The
    analytic thresholds (28) (with the observer gain they need), so that no calibration
    runs for this network first: what is checked here is the links, not the detection."""
    from fdir.cli.commands import app
    from typer.testing import CliRunner

    path = short_experiment(tmp_path, 14.0)
    text = path.read_text(encoding="utf-8")
    calibrated = 'mode = "calibrated"\nmargin = 2.5\nseeds = 2\n'
    assert calibrated in text
    text = text.replace(calibrated, 'mode = "analytic"\n').replace("k_o = 5.0", "k_o = 25.0")
    path.write_text(text, encoding="utf-8")
    res = CliRunner().invoke(app, ["run", str(path), "--net", "rate=20kbit", "--json"])
    assert res.exit_code in (3, 4), res.stderr[-3000:]  # every link slow: not a clean run
    warning = res.stderr.index("warning: links 1>2, 1>5, 2>1")
    assert "rate 20 kbit/s (2500 B/s) is below the team's offered load" in res.stderr
    assert "calibrating" not in res.stderr[:warning]
    summary = json.loads(res.stdout)
    links = summary["links"]
    assert max(c["in_flight"] for c in links.values()) <= 1000
    assert all(c["tail_drops"] > 0 for c in links.values()), links
    for c in links.values():
        assert c["arrived"] + c["duplicated"] == (c["delivered"] + c["dropped"]
                                                  + c["tail_drops"] + c["in_flight"])
    (problem,) = [p for p in summary["problems"] if "full link queues" in p]
    assert "1>2 (" in problem and "below the offered load" in problem, problem


def test_fdir_net_warns_when_a_new_rate_is_below_the_offered_load(
        capsys: pytest.CaptureFixture[str]) -> None:
    """`fdir net rate=20kbit` on a running team: the warning names the links and both rates
    (the team's shape from its spec; every pair of robots when reached through --connect)."""
    from fdir.cli.commands import team as team_cmd

    sc = load_scenario(ROOT / "scenarios" / "team.toml")
    target = team_cmd._Target("lab", "tcp/127.0.0.1:1", sc.ids, sc.dim, sc.dt, 5.0,
                              sc.network, edges=tuple(sorted(sc.topology().edges)))
    team_cmd._warn_net_load(target, combine(sc.network, ["rate=20kbit"]))
    err = " ".join(capsys.readouterr().err.split())
    assert "warning: team 'lab': links 1>2, 1>5, 2>1" in err, err
    assert "rate 20 kbit/s (2500 B/s) is below the team's offered load" in err, err
    team_cmd._warn_net_load(target, combine(sc.network, ["rate=10mbit"]))
    assert capsys.readouterr().err == ""
