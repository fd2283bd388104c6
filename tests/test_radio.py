"""The link-model seam's second implementation: the log-distance radio (fdir.netem.radio),
(R1)-(R3), through the link emulator (pure math and the in-memory bus, no socket)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from fdir.netem import keys
from fdir.netem.clock import Clock
from fdir.netem.config import NetworkConfig, combine
from fdir.netem.emulator import EmulatedTransport, message_totals
from fdir.netem.links import LinkSettings, NetemLink, link_rng
from fdir.netem.radio import RadioChannel, RadioConfig, RadioLink, Shadowing, radio_rng
from fdir.netem.transport import MemoryBus
from fdir.netem.wire import Message, trusted_yhat

RADIO = RadioConfig(range=2.0, exponent=3.0, width=2.0)


def test_per_is_half_at_the_range_and_grows_with_distance() -> None:
    assert RADIO.per(2.0) == pytest.approx(0.5)
    ds = np.linspace(0.01, 10.0, 200)
    pers = [RADIO.per(float(d)) for d in ds]
    assert all(b >= a for a, b in itertools.pairwise(pers))
    # (R1)-(R2): at 10 eta log10(d / R) = w the PER is 1 / (1 + e^-1).
    d1 = 2.0 * 10 ** (2.0 / 30.0)
    assert RADIO.per(d1) == pytest.approx(1 / (1 + math.exp(-1)))
    # Shadowing adds to the margin: +9 dB at 1 m (margin -9.03 dB) is about the 50 % point.
    assert RADIO.per(1.0, s=30 * math.log10(2.0)) == pytest.approx(0.5)
    for p in (0.01, 0.5, 0.9):
        assert RADIO.per(RADIO.distance_for(p)) == pytest.approx(p)
    assert RADIO.per(0.0) < 1e-9  # d floored: log10(0) never reached


def test_shadowing_is_reciprocal_seeded_and_of_the_stated_law() -> None:
    cfg = RadioConfig(range=2.0, shadowing=4.0, decorrelation=0.5)
    q = np.array([0.1, 0.2, 0.9, -0.3])
    a = Shadowing(cfg, 7, 1, 2, 2)
    assert Shadowing(cfg, 7, 2, 1, 2)(q) == a(q)  # one field per pair
    assert Shadowing(cfg, 8, 1, 2, 2)(q) != a(q)
    # Across seeds: std sigma, and corr exp(-||dq|| / d_c) at ||dq|| = d_c (R3).
    dq = np.array([0.3, 0.0, 0.0, 0.4])  # ||dq|| = 0.5
    vals = np.array([[Shadowing(cfg, s, 1, 2, 2)(q), Shadowing(cfg, s, 1, 2, 2)(q + dq)]
                     for s in range(2000)])
    assert vals[:, 0].std() == pytest.approx(4.0, rel=0.08)
    assert np.corrcoef(vals.T)[0, 1] == pytest.approx(math.exp(-1), abs=0.06)


def test_channel_state_follows_the_positions() -> None:
    ch = RadioChannel(RADIO, 3)
    assert ch.state(1, 2) is None  # no positions yet
    ch.positions.update(0, (1, 2), [[0.0, 0.0], [0.5, 0.0]])
    d, p = ch.state(2, 1) or (0, 0)
    assert d == pytest.approx(0.5) and p == pytest.approx(RADIO.per(0.5))
    ch.positions.update(1, (1, 2), [[0.0, 0.0], [3.0, 4.0]])
    assert ch.state(1, 2) == pytest.approx((5.0, RADIO.per(5.0)))


class Rig:
    """Robot 1's emulator (stamp clock, as in lockstep) and robot 2 sending to it."""

    def __init__(self, config: NetworkConfig, seed: int = 1) -> None:
        bus = MemoryBus()
        self.clock = Clock(0.01)
        self.emu = EmulatedTransport(bus.transport(), team="t", robot=1, scheduler=self.clock,
                                     config=config, seed=seed, quantum=0.01, clock="stamp",
                                     listen_commands=False, sources=(2,))
        self.got: list[int] = []
        self.emu.subscribe(keys.yhat("t", 2), self._got)
        self._pub = bus.transport()

    def _got(self, _key: str, msg: Message) -> None:
        self.got.append(msg.seq)

    def step(self, k: int, x2: float) -> None:
        """Step k: the positions (robot 2 at (x2, 0)), robot 2's y_hat, the deliveries."""
        radio = self.emu.radio
        assert radio is not None
        radio.positions.update(k, (1, 2), [[0.0, 0.0], [x2, 0.0]])
        self._pub.publish(keys.yhat("t", 2), trusted_yhat(2, k, k * 0.01, k, (1, 2),
                                                          np.zeros(4)))
        self.clock.run_until(k * 0.01 + 0.01)


def test_the_emulator_drops_by_distance_and_counts_it() -> None:
    rig = Rig(NetworkConfig(radio=RADIO))
    for k in range(2000):
        rig.step(k, 0.002 * k)  # robot 2 drives away from robot 1: 0 to 4 m
    emu = rig.emu
    c = emu.counters()["2>1"]
    assert c.sent == 2000 and c.dropped == c.dropped_radio > 0
    assert c.delivered + c.dropped == 2000
    steps = rig.got
    near = sum(1 for s in steps if s < 500)  # d < 1 m: PER < 1.5 %
    far = sum(1 for s in steps if s >= 1500)  # d > 3 m: PER > 93 %
    assert near > 480 and far < 60
    assert emu.link_states()["2>1"]["distance"] == pytest.approx(0.002 * 1999)
    totals = message_totals(emu.counters_dict())
    assert totals["lost_radio"] == c.dropped_radio
    assert totals["loss_pct"] == pytest.approx(100 * c.dropped / 2000, abs=1e-3)


def test_the_radio_adds_to_the_links_netem_without_shifting_its_draws() -> None:
    """A lossy, jittery link through the radio makes the netem decisions it makes without
    it (the radio has its own generator), then loses some of the survivors."""
    lossy = LinkSettings(loss=0.2, delay=0.05, jitter=0.02)
    plain = NetemLink(lossy, link_rng(5, 2, 1))
    ch = RadioChannel(RADIO, 5)
    ch.positions.update(0, (1, 2), [[0.0, 0.0], [2.0, 0.0]])  # PER 0.5
    radio = RadioLink(NetemLink(lossy, link_rng(5, 2, 1)), ch, 2, 1, radio_rng(5, 2, 1))
    kept = lost = 0
    for k in range(1000):
        a, b = plain.transmit(k * 0.01, 100), radio.transmit(k * 0.01, 100)
        assert a == b
        for t in b.times:
            if radio.arrives(t):
                kept += 1
            else:
                lost += 1
    assert 0.4 < lost / (kept + lost) < 0.6
    # ``fdir net`` changes the netem settings under the radio; the radio stays.
    net = combine(NetworkConfig(radio=RADIO), ["delay=10ms", "reset", "1-2:loss=5%"])
    assert net.radio == RADIO and not net.is_ideal


def test_same_seed_same_losses() -> None:
    def run(seed: int) -> list[int]:
        rig = Rig(NetworkConfig(radio=RadioConfig(range=1.0, shadowing=3.0)), seed)
        for k in range(400):
            rig.step(k, 1.0 + 0.001 * k)
        return rig.got

    assert run(4) == run(4)
    assert run(4) != run(5)


def test_status_and_net_show_give_each_links_distance_and_loss() -> None:
    """What ``fdir status`` and ``fdir net --show`` print: the counters, and with a radio
    each link's distance and loss now (from the receivers' Status counters)."""
    from fdir.cli.view.live import RobotView, Snapshot, links_table
    from fdir.netem.wire import Status
    from rich.console import Console

    def status(robot: int, counters: dict[str, float | int]) -> Status:
        return Status(sender=robot, robot=robot, step=10, members=(1, 2), ratio=np.zeros(2),
                      counters=counters)

    snap = Snapshot("t", {
        1: RobotView(1, True, True, status(1, {"2>1.sent": 100, "2>1.dropped": 7,
                                               "2>1.distance": 1.8513, "2>1.loss": 0.3417})),
        2: RobotView(2, True, True, status(2, {"1>2.sent": 100, "1>2.dropped": 5,
                                               "1>2.distance": 1.8513, "1>2.loss": 0.3417})),
    }, True, True, 0.1, [])
    assert snap.link_counters() == {"1>2": {"sent": 100, "dropped": 5},
                                    "2>1": {"sent": 100, "dropped": 7}}
    assert snap.link_states()["2>1"] == {"distance": 1.8513, "loss": 0.3417}
    assert snap.to_json()["radio"]["1>2"]["loss"] == 0.3417
    console = Console(width=100, record=True)
    console.print(links_table(snap))
    text = console.export_text()
    assert "radio" in text and "1.85 m 34.2 %" in text and "tail_drops" in text
    assert max(map(len, text.splitlines())) <= 100


def test_a_sweep_cell_sets_the_radios_range_and_exponent() -> None:
    from fdir.cli.scenario.model import load_scenario
    from fdir.cli.study.sweep import Cell, Grid, SweepError, cell_scenario, validate

    sc = load_scenario("khepera")
    grid = Grid((0.0,), (0.0,), ranges=(1.0, 3.0), exponents=(2.5,), seeds=1)
    cells = grid.cells()
    assert [(c.radio_range, c.radio_exponent) for c in cells] == [(1.0, 2.5), (3.0, 2.5)]
    assert cells[0].key.endswith("_r1_e2.5") and "radio range 1 m" in cells[0].label()
    cs = cell_scenario(sc, cells[1])
    assert cs.network.radio is not None and sc.network.radio is not None
    assert (cs.network.radio.range, cs.network.radio.exponent) == (3.0, 2.5)
    assert cs.network.radio.shadowing == sc.network.radio.shadowing  # the rest: the file's
    assert Cell(0.0, 0.0).key == "d0_l0_j0_genone"  # a sweep without the radio: unchanged
    with pytest.raises(SweepError, match=r"no \[network\.radio\]"):
        validate(load_scenario("paper_experiment"), grid)
    with pytest.raises(SweepError, match="> 0"):
        validate(sc, Grid((0.0,), (0.0,), ranges=(0.0,), seeds=1))


def test_the_scene_draws_headings_and_links_coloured_by_loss() -> None:
    import json

    from fdir.cli.record import schema as sch
    from fdir.cli.record.recording import loss_colour, team_messages

    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    msgs = team_messages(0, (1, 2, 3), x, x, (1, 2, 3), {}, 0.0,
                         heading=np.array([0.0, math.pi / 2, math.pi]),
                         links=[(1, 2, 0.0), (2, 3, 0.5), (1, 3, 1.0)])
    scene = json.loads(next(d for topic, _s, d in msgs if topic == sch.T_SCENE))
    entity = scene["entities"][0]
    arrows = entity["arrows"]
    assert len(arrows) == 3
    q = arrows[1]["pose"]["orientation"]  # heading pi/2: a quarter turn about z
    assert (q["z"], q["w"]) == pytest.approx((math.sin(math.pi / 4), math.cos(math.pi / 4)))
    links = entity["lines"][1:]  # after the desired polygon
    assert [ln["color"] for ln in links] == [loss_colour(0.0), loss_colour(0.5), loss_colour(1.0)]
    assert loss_colour(0.0)["g"] == 1.0 and loss_colour(1.0)["r"] == 1.0
    assert links[2]["points"][1] == {"x": 0.0, "y": 1.0, "z": 0.0}
    # Without a heading or a radio the scene is what it was: no arrow, one line.
    plain = json.loads(next(d for topic, _s, d in team_messages(0, (1, 2, 3), x, x, (1, 2, 3),
                                                                {}, 0.0) if topic == sch.T_SCENE))
    assert plain["entities"][0]["arrows"] == [] and len(plain["entities"][0]["lines"]) == 1
