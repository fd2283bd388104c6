"""fdir sweep: the grid, its tables and figures, resuming, the shared-prefix fork, the
misaligned-block check, and the Dask path on a real distributed.LocalCluster."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from fdir.agents.brain import Brain, EstimateLike
from fdir.agents.params import CalibratedThresholds
from fdir.cli.commands import app
from fdir.cli.commands.sweep import known_policies
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.report.sweep_figures import draw
from fdir.cli.scenario.model import Scenario, load_scenario
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.cli.study.sweep import (
    Cell,
    Grid,
    Settings,
    SweepError,
    calibrate_cell,
    cell_scenario,
    parse_list,
    run_point,
    sweep,
    thresholds_for,
)
from numpy.typing import NDArray
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
# Short: the stop at 8 s, Delta_d,max 4 s, calibration 2 runs of 10 s.
SETTINGS = Settings(settle_s=1.0, window_s=2.0, tail_s=12.0)
CLI_SHORT = ["--settle", "1", "--window", "2", "--tail", "12"]


def short_toml(tmp: Path) -> Path:
    text = (ROOT / "scenarios" / "paper_experiment.toml").read_text()
    for a, b in (("duration = 160.0", "duration = 30.0"), ("t_start = 60.0", "t_start = 8.0"),
                 ("delta_d_max = 18.0", "delta_d_max = 4.0"),
                 ("seeds = 6", "seeds = 2\nduration = 10.0"),
                 ('name = "paper_experiment"', 'name = "short"')):
        assert a in text
        text = text.replace(a, b)
    path = tmp / "short.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def short(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    return load_scenario(short_toml(tmp_path_factory.mktemp("sc")))


def _strip(row: dict[str, object]) -> dict[str, object]:
    return {k: v for k, v in row.items() if k not in ("wall_s", "cpu_s", "shared_prefix_s")}


@pytest.mark.timeout(300)
def test_forked_runs_are_the_runs_fdir_run_does(short: Scenario) -> None:
    """The policies' runs share their beginning (forked at the fault): each row is the row
    of that policy run alone from the start, and the early stop only truncates the run."""
    cell = Cell(50.0, 10.0)
    cal = calibrate_cell(short, cell)
    policies = known_policies()  # every policy this fdir has
    assert policies[:2] == ("paper", "immediate")
    rows = run_point(short, cell, 2.5, 3, policies, cal, SETTINGS)
    assert all(r["shared_prefix_s"] == pytest.approx(8.0) for r in rows)
    for row in rows:
        alone = run_point(short, cell, 2.5, 3, (str(row["policy"]),), cal, SETTINGS)[0]
        assert alone["shared_prefix_s"] == 0.0
        assert _strip(alone) == _strip(row)
    paper, immediate = rows[:2]
    assert paper["stopped_early"] and paper["recovered"] and paper["consistent"]
    assert paper["mixed_steps"] > 0 and paper["misaligned_steps"] == 0
    assert paper["resized_all_s"] == pytest.approx(paper["last_isolation_s"] + 4.0, abs=0.02)
    # Under immediate, a robot can be left without the evidence (its teammates drop robot
    # 5 at once): the row must say so rather than look clean.
    if not immediate["recovered"]:
        assert not immediate["consistent"] and not immediate["stopped_early"]
        assert len(immediate["final_members"]) > 1
    # Stopping early only truncates: the same states and decisions up to the stop.
    full_sc = cell_scenario(short, cell)
    th = thresholds_for(full_sc, cal, 2.5)
    whole = run_inprocess(full_sc, th, seed=3)
    cut = run_inprocess(full_sc, th, seed=3, stop=lambda t: t >= 15.0 - 1e-9)
    assert cut.stopped_at == pytest.approx(15.0) and len(cut.times) == 1501
    assert np.array_equal(cut.x, whole.x[:1501])
    assert cut.isolations == [d for d in whole.isolations if d.t < 15.0]


def _positional_consensus(self: Brain, y: NDArray[np.float64],
                          received: dict[int, EstimateLike]) -> NDArray[np.float64]:
    """A broken consensus that aligns blocks by position, not by id."""
    acc = np.zeros_like(y)
    for j in self.neighbours:
        est = received.get(j)
        if est is None:
            continue
        n = min(len(est.members), len(y))
        acc[:n] += est.y_hat[:n] - y[:n]
    return acc


@pytest.mark.timeout(300)
def test_misaligned_blocks_are_caught(short: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """Robot 2 stops: while some robots hold 4 blocks and others 5, aligning by position
    mixes up blocks 3..5; the sweep's independent check must see it."""
    sc = short.with_overrides(faults=[{"robot": 2, "kind": "stop", "t_start": 8.0}])
    cell = Cell(0.0, 0.0)
    cal = calibrate_cell(sc, cell)
    honest = run_point(sc, cell, 2.5, 2, ("immediate",), cal, SETTINGS)[0]
    assert honest["mixed_steps"] > 0 and honest["misaligned_steps"] == 0
    monkeypatch.setattr(Brain, "_consensus", _positional_consensus)
    row = run_point(sc, cell, 2.5, 2, ("immediate",), cal, SETTINGS)[0]
    assert row["misaligned_steps"] > 0
    assert row["consistent"] is False


@pytest.mark.timeout(400)
def test_sweep_command_grid_tables_figures_and_resume(tmp_path: Path) -> None:
    """2 delays x 2 losses x 2 policies; then a re-run skips them all, and an
    interrupted one redoes only what is missing."""
    path = short_toml(tmp_path)
    out = tmp_path / "out"
    args = ["sweep", str(path), "--delay", "0,100ms", "--loss", "0,20%", "--policy",
            "paper,immediate", "--seeds", "1", "--out", str(out), *CLI_SHORT]
    runner = CliRunner()
    r = runner.invoke(app, [*args, "--jobs", "2"])
    assert r.exit_code == 0, r.output
    assert "8 runs" in r.output and "8 now" in r.output and "4 calibrations now" in r.output
    with (out / "runs.csv").open() as fh:
        runs = list(csv.DictReader(fh))
    cells = json.loads((out / "cells.json").read_text())
    assert len(runs) == 8 and len(cells) == 8
    assert {(c["delay_ms"], c["loss_pct"], c["policy"]) for c in cells} == {
        (d, lo, p) for d in (0.0, 100.0) for lo in (0.0, 20.0) for p in ("paper", "immediate")
    }
    by_key = {row["group"]: row for row in runs}
    for c in cells:  # each cell is its run (1 seed): the aggregate says what the run says
        assert c["runs"] == 1
        row = by_key[c["group"]]
        assert c["false_alarm_rate"] == (int(row["false_alarms"]) > 0)
        assert c["correct_isolation_rate"] == (row["isolated_by_all"] == "True")
        assert c["consistency_rate"] == (row["consistent"] == "True")
        assert (c["resized_all_p95"] is None) == (row["resized_all_s"] == "")
    by = {(c["delay_ms"], c["loss_pct"], c["policy"]): c for c in cells}
    ideal = by[(0.0, 0.0, "paper")]
    assert ideal["false_alarm_rate"] == 0.0 and ideal["correct_isolation_rate"] == 1.0
    assert ideal["consistency_rate"] == 1.0
    pngs = sorted(p.name for p in out.glob("heat_*.png"))
    assert len(pngs) == 10 and all((out / p).stat().st_size > 5000 for p in pngs)
    assert json.loads((out / "sweep.json").read_text())["complete"] is True

    again = runner.invoke(app, [*args, "--jobs", "1", "--no-figures"])
    assert again.exit_code == 0, again.output
    assert "0 now, 8 already there, 0 calibrations now" in again.output

    # An interrupted sweep: the last run lost, the one before cut mid-line.
    lines = (out / "runs.jsonl").read_text().splitlines()
    (out / "runs.jsonl").write_text("\n".join(lines[:-2]) + "\n" + lines[-2][:40])
    resumed = runner.invoke(app, [*args, "--jobs", "1", "--no-figures"])
    assert resumed.exit_code == 0, resumed.output
    assert "2 now, 6 already there, 0 calibrations now" in resumed.output
    after = json.loads((out / "runs.json").read_text())
    assert sorted(r["key"] for r in after) == sorted(r["key"] for r in runs)

    # Another stopping rule in the same directory is refused, nothing is lost.
    other = runner.invoke(app, [*args[:-1], "4", "--jobs", "1"])
    assert other.exit_code == 2
    assert "another scenario" in other.output


def test_sweep_takes_a_fault_set(tmp_path: Path) -> None:
    """`fdir sweep --clear-faults --fault ... --fault ...`: a run per seed with the two
    stops together; each row says that every healthy robot isolated both (latencies from
    each robot's own fault), the exit code `fdir run` gives, and the components."""
    out = tmp_path / "out"
    r = CliRunner().invoke(app, [
        "sweep", str(short_toml(tmp_path)), "--delay", "0ms", "--loss", "0%", "--policy",
        "agreement", "--seeds", "1", "--out", str(out), "--no-figures", "--jobs", "1",
        "--clear-faults", "--fault", "2:stop@8", "--fault", "4:stop@8.5", "--heal", *CLI_SHORT])
    assert r.exit_code == 0, r.output
    (row,) = json.loads((out / "runs.json").read_text())
    assert row["faulty"] == [2, 4] and row["healthy"] == [1, 3, 5]
    assert row["isolated_by_all"] is True and row["false_alarms"] == 0
    assert row["final_members"] == [[1, 3, 5]] and row["members_expected"]
    assert row["exit_code"] == 0 and row["components"] == [[1, 3, 5]]
    assert 0.0 < row["first_isolation_s"] <= row["last_isolation_s"] < 6.0
    assert json.loads((out / "sweep.json").read_text())["faults"] == ["2:stop@8", "4:stop@8.5"]


def test_bad_grid_values_are_named() -> None:
    with pytest.raises(SweepError, match="'abc%' is not a number"):
        parse_list("0,abc%", "%", "--loss")
    assert parse_list("0,50,0.1s", "ms", "--delay") == (0.0, 50.0, 100.0)
    r = CliRunner().invoke(app, ["sweep", "paper_experiment", "--loss", "0,150%"])
    assert r.exit_code == 2 and "at most 100%" in r.output
    r = CliRunner().invoke(app, ["sweep", "paper_experiment", "--policy", "paper,nope"])
    assert r.exit_code == 2 and "nope" in r.output
    r = CliRunner().invoke(app, ["sweep", "paper_experiment", "--burst", "5%/zz"])
    assert r.exit_code == 2 and "ge_r" in r.output and "zz" in r.output


@pytest.mark.timeout(300)
def test_cluster_path_on_a_real_local_cluster(short: Scenario, tmp_path: Path) -> None:
    """The grid on a real distributed scheduler (a worker process): the same rows as
    the local run, bit for bit."""
    distributed = pytest.importorskip("distributed")
    grid = Grid((0.0,), (20.0,), policies=("paper",), margins=(2.5, 3.0), seeds=1)
    local = sweep(short, grid, tmp_path / "local", SETTINGS, jobs=1)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        remote = sweep(short, grid, tmp_path / "dask", SETTINGS, cluster=cluster.scheduler_address)
    assert remote.ran == 2 and remote.calibrated == 1 and not remote.failed
    assert [_strip(r) for r in remote.rows] == [_strip(r) for r in local.rows]
    # Two margins: the trade-off curve is drawn, next to the heat maps.
    drawn = draw(tmp_path / "dask", remote.cells, short.name)
    assert (tmp_path / "dask" / "tradeoff.png") in drawn


@pytest.mark.timeout(300)
def test_margins_below_1_run_with_a_warning(tmp_path: Path) -> None:
    """The false-alarm side of the trade-off curve: a margin under 1 runs, and says what it
    means; a margin of 0 or less is refused."""
    path = short_toml(tmp_path)
    args = ["sweep", str(path), "--delay", "0", "--loss", "0", "--policy", "immediate",
            "--seeds", "1", "--no-figures", "--jobs", "1", *CLI_SHORT]
    r = CliRunner().invoke(app, [*args, "--margin", "0.5,2.5", "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert "warning" in r.stderr and "--margin 0.5: below 1" in " ".join(r.stderr.split())
    assert "2.5" not in r.stderr.split("below 1")[0]
    cells = json.loads((tmp_path / "o" / "cells.json").read_text())
    assert sorted(c["margin"] for c in cells) == [0.5, 2.5]
    bad = CliRunner().invoke(app, [*args, "--margin", "0", "--out", str(tmp_path / "p")])
    assert bad.exit_code == 2 and "must be > 0" in bad.output


@pytest.mark.timeout(300)
def test_a_margin_rescales_the_calibration_as_the_file_would(short: Scenario) -> None:
    cell = Cell(0.0, 0.0)
    cal = calibrate_cell(short, cell)
    sc = cell_scenario(short, cell)
    th = sc.thresholds
    assert isinstance(th, CalibratedThresholds)
    as_file = sc.model_copy(update={"thresholds": th.model_copy(update={"margin": 3.0})})
    assert thresholds_for(sc, cal, 3.0) == resolve_thresholds(as_file)
