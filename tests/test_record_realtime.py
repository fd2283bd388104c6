"""Multi-process: a recorded realtime run under delay and loss is complete, scores to its
printed summary, and replays to the same decisions, bit for bit.

One run (`fdir run --mode realtime --net delay=50ms,loss=10% --record`), a plant and five
robot processes over Zenoh on 127.0.0.1; the launcher reaps every process, even on failure.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fdir.cli.record import schema as sch
from fdir.cli.record.recording import read_mcap
from fdir.cli.record.replay import replay
from mcap.reader import make_reader

from tests._realtime import assert_clean_but_for_lateness
from tests._short import short_experiment

pytestmark = pytest.mark.multiprocess


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    d = tmp_path_factory.mktemp("rt")
    scenario = short_experiment(d, duration=15.0)
    # Robot 5 stops at 6 s, not 10 s. In-process under the same delay and loss, its four
    # teammates isolate it at 9.49 to 9.94 s and the last resize comes at 11.94 s, 3 s
    # before the end (with the fault at 10 s: at 14.44 s, 0.56 s before the end), so
    # late steps on a loaded machine still leave the run with its decisions done. Faults
    # are not part of the calibration's fingerprint: the thresholds stay the same.
    text = scenario.read_text(encoding="utf-8")
    assert "t_start = 10.0" in text
    scenario.write_text(text.replace("t_start = 10.0", "t_start = 6.0"), encoding="utf-8")
    mcap = d / "rt.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "fdir.cli", "run", str(scenario), "--mode", "realtime",
         "--net", "delay=50ms,loss=10%", "--record", str(mcap), "--json"],
        capture_output=True, text=True, timeout=150, check=False,
    )
    printed = json.loads(r.stdout)
    # Exit 0; or 4 when the machine did not keep up and that is the run's only problem.
    assert_clean_but_for_lateness(printed, r.returncode)
    return mcap, printed


@pytest.mark.timeout(200)
def test_realtime_recording_is_complete(realtime_run: tuple[Path, dict[str, Any]]) -> None:
    mcap, printed = realtime_run
    rec = read_mcap(mcap)
    assert rec.complete, rec.notes
    assert sorted(rec.robots) == [1, 2, 3, 4, 5]
    for i, tr in rec.robots.items():
        assert tr.count == 1500, (i, tr.count)
        for j in rec.scenario.topology().neighbours(i):
            # Which message of each neighbour it used, at (nearly) every step.
            assert (tr.used[:, j - 1] >= 0).mean() > 0.9, (i, j)
    with open(mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic for c in summary.channels.values()}
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    by_topic = {c.topic: counts.get(cid, 0) for cid, c in summary.channels.items()}
    for i in printed["robots"]:
        for topic in (sch.t_residuals(i), sch.t_state(i), sch.t_estimate(i)):
            assert topic in topics and by_topic[topic] > 0, topic
    # The link emulation really ran: robots held back some of the estimates they used.
    lost = sum(v.get("dropped", 0) for v in printed["links"].values())
    assert lost > 0


@pytest.mark.timeout(200)
def test_realtime_recording_scores_and_replays(
        realtime_run: tuple[Path, dict[str, Any]]) -> None:
    mcap, printed = realtime_run
    rec = read_mcap(mcap)
    from fdir.cli.commands.record import score_of

    assert score_of(rec) == printed
    # Decisions worth reproducing, whatever the load: at least one robot isolated robot 5
    # (the faulty one) and the team resized (else "the replay reproduces them" is vacuous).
    assert any(d.robot == 5 for d in rec.isolations), (rec.isolations, printed["notes"])
    assert rec.resizes, (rec.isolations, printed["notes"])
    assert any(d["robot"] == 5 for d in printed["isolations"]) and printed["resizes"]
    res = replay(rec)
    assert res.isolations_match and res.resizes_match, (res.isolations, rec.isolations)
    assert any(d.robot == 5 for d in res.isolations) and res.resizes  # the replay's own
    assert not res.first_u_mismatch
    # In real time robots step on whatever has arrived: the estimates they used were not
    # all of the step before (else this would be a lockstep run in disguise).
    stale = sum(int(((tr.used >= 0) & (tr.used < np.arange(tr.count)[:, None])).sum())
                for tr in rec.robots.values())
    assert stale > 0
    if printed.get("kept_up"):
        # A machine that kept up gives the paper's outcome; under load, robots may also
        # isolate one another on late estimates, and the replay must then reproduce
        # whatever happened (checked above), robot 5's isolation included.
        assert {d["by"] for d in printed["isolations"] if d["robot"] == 5} == {1, 2, 3, 4}
