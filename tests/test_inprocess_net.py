"""The in-process runner over the emulated network: reproducible, codec-transparent, robust."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fdir.agents.brain import Thresholds
from fdir.cli.engine.exchange import TransportExchange
from fdir.cli.engine.inprocess import RunResult, run_inprocess
from fdir.cli.scenario.build import Streams
from fdir.cli.scenario.model import Scenario, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.summary import summarise

from tests._pool import pmap

ROOT = Path(__file__).resolve().parents[1]
IMPAIRED = "delay=40ms,jitter=20ms,loss=15%,duplicate=3%,reorder=10%"


def experiment(**kw: object) -> Scenario:
    return apply_overrides(load_scenario(ROOT / "scenarios" / "paper_experiment.toml"), **kw)  # type: ignore[arg-type]


def strip(s: dict[str, object]) -> dict[str, object]:
    """The summary less how the run went: its timing and which in-process path ran (the
    batch, or the reference path that a given exchange takes: the same run)."""
    return {k: v for k, v in s.items() if k not in ("wall_s", "rtf", "engine")}


def impaired() -> Scenario:
    """The experiment on the impaired network, short: robot 5 stops at 15 s (not 60), so the
    runs compare isolation decisions (robot 5's isolations come by about 20 s) in 30 s."""
    sc = experiment(duration=30.0, net=[IMPAIRED], clear_faults=True, faults=["5:stop@15"])
    # Calibrated over the run's 30 s, not the file's 160 s (which --duration alone keeps).
    return sc.with_overrides(**{"thresholds.duration": 30.0})


def _run(sc: Scenario, th: dict[int, Thresholds], seed: int) -> RunResult:
    return run_inprocess(sc, th, seed=seed)


@pytest.mark.timeout(120)
def test_impaired_runs_are_bit_for_bit_reproducible() -> None:
    sc = impaired()
    th = resolve_thresholds(sc)
    # Seed 4 twice, in two processes, and seed 5.
    a, b, c = pmap(_run, [(sc, th, 4), (sc, th, 4), (sc, th, 5)])
    assert summarise(sc, a)["isolations"], "the comparison should cover isolation decisions"
    assert strip(summarise(sc, a)) == strip(summarise(sc, b))
    assert np.array_equal(a.x, b.x)
    assert not np.array_equal(a.x, c.x)
    counters = summarise(sc, a)["links"]
    assert isinstance(counters, dict)
    assert all(v["dropped"] > 0 and v["duplicated"] > 0 for v in counters.values())
    assert all(v["seq_gaps"] == 0 for v in counters.values())


@pytest.mark.timeout(120)
def test_codec_path_gives_the_same_run() -> None:
    """Every y_hat encoded to bytes and decoded again: the very same decisions and states."""
    sc = impaired()  # the same scenario: one calibration
    th = resolve_thresholds(sc)
    seed = 1
    topo = sc.topology()
    plain = run_inprocess(sc, th, seed=seed)
    wired = run_inprocess(
        sc,
        th,
        seed=seed,
        exchange=TransportExchange(sc, topo, Streams.from_seed(seed).net_seed, wire=True),
    )
    assert summarise(sc, plain)["isolations"], "the comparison should cover isolation decisions"
    assert strip(summarise(sc, plain)) == strip(summarise(sc, wired))
    assert np.array_equal(plain.x, wired.x)


def _summary(sc: Scenario, th: dict[int, Thresholds], seed: int) -> dict[str, Any]:
    return summarise(sc, run_inprocess(sc, th, seed=seed))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_isolation_survives_delay_and_loss() -> None:
    """`fdir run paper_experiment --net delay=100ms,loss=20%`: thresholds calibrated for that
    network; on seeds 0, 1, 2 every healthy robot isolates robot 5, no false alarm."""
    sc = experiment(net=["delay=100ms,loss=20%"])
    # Settled by 100 s (isolations by about 66 s, the Delta_d,max resize by about 85 s): the
    # runs end there, on the 160 s scenario's thresholds.
    short = sc.model_copy(update={"duration": 100.0})
    th = resolve_thresholds(sc)
    for seed, s in enumerate(pmap(_summary, [(short, th, seed) for seed in (0, 1, 2)])):
        assert not s["false_alarms"], seed
        assert not s["missed"], seed
        assert {d["by"] for d in s["isolations"] if d["robot"] == 5} >= {1, 2, 3, 4}, seed
        assert all(v == [1, 2, 3, 4] for v in s["final_members"].values()), seed
