"""`fdir run` and `fdir calibrate` through typer's CliRunner."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import fdir.cli.study.calibrate as calibrate_module
import pytest
from fdir.agents.params import CalibratedThresholds
from fdir.cli.commands import app
from fdir.cli.scenario.build import threshold_floor
from fdir.cli.scenario.model import load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.cli.study.calibrate import calibration_horizon, fingerprint, resolve_thresholds
from typer.testing import CliRunner

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
EXPERIMENT = str(SCENARIOS / "paper_experiment.toml")

runner = CliRunner()


def flat(text: str) -> str:
    """Rich wraps stderr at the terminal width: compare with whitespace collapsed."""
    return " ".join(text.split())


def one_json(stdout: str) -> dict[str, Any]:
    """stdout must be exactly one JSON object on one line."""
    assert stdout.endswith("\n") and stdout.count("\n") == 1, stdout[:500]
    out = json.loads(stdout)
    assert isinstance(out, dict)
    return out


@pytest.fixture(scope="module")
def experiment_json() -> dict[str, Any]:
    res = runner.invoke(app, ["run", EXPERIMENT, "--json"])
    assert res.exit_code == 0, res.stderr
    return one_json(res.stdout)


def test_run_json_has_every_field(experiment_json: dict[str, Any]) -> None:
    s = experiment_json
    assert s["scenario"] == "paper_experiment"
    assert s["mode"] == "inprocess"
    assert s["seed"] == 1
    assert s["robots"] == [1, 2, 3, 4, 5]
    assert s["duration_s"] == 160.0 and s["dt_s"] == 0.01
    assert s["faults"] == [
        {"robot": 5, "kind": "stop", "t_start": 60.0, "t_end": None, "expect": "isolate"}
    ]
    for d in s["isolations"]:
        assert set(d) >= {"by", "robot", "t"}
    for r in s["resizes"]:
        assert set(r) >= {"robot", "removed", "t"}
    assert s["false_alarms"] == [] and s["missed"] == []
    assert s["final_members"] == {str(i): [1, 2, 3, 4] for i in (1, 2, 3, 4)}
    assert set(s["task_error"]) >= {"centroid_rms", "formation_rms"}
    assert isinstance(s["phi_hat_rms"], dict)
    assert s["wall_s"] > 0 and s["rtf"] > 0


def test_run_json_reports_the_exclusion_of_robot_5(experiment_json: dict[str, Any]) -> None:
    s = experiment_json
    by = {d["by"] for d in s["isolations"] if d["robot"] == 5}
    assert by >= {1, 2, 3, 4}
    assert {d["robot"] for d in s["isolations"]} == {5}
    assert all(60.0 < d["t"] < 70.0 for d in s["isolations"] if d["by"] != 5)
    assert {(r["robot"], r["removed"]) for r in s["resizes"]} == {(i, 5) for i in (1, 2, 3, 4)}
    t_d = {d["by"]: d["t"] for d in s["isolations"] if d["robot"] == 5}
    for r in s["resizes"]:  # resize = "paper": Delta_{d,max} = 18 s after each t_d
        assert r["t"] == pytest.approx(t_d[r["robot"]] + 18.0, abs=0.011)
    assert s["task_error"]["centroid_rms"] < 0.05 and s["task_error"]["formation_rms"] < 0.05


def test_run_human_output_with_another_seed(experiment_json: dict[str, Any]) -> None:
    res = runner.invoke(app, ["run", EXPERIMENT, "--seed", "3"])
    assert res.exit_code == 0, res.stderr
    out = res.stdout
    assert "scenario paper_experiment" in out and "seed 3" in out
    assert "isolates robot 5" in out
    assert "false alarms: 0" in out
    assert "final members: [1, 2, 3, 4]" in out
    # Another seed, other noise: the decision times printed are not seed 1's.
    seed1 = {
        f"t={d['t']:8.2f} s  robot {d['by']} isolates robot 5"
        for d in experiment_json["isolations"]
    }
    lines = {ln.strip() for ln in out.splitlines() if "isolates robot 5" in ln}
    assert lines and lines != {ln.strip() for ln in seed1}


def test_a_shorter_run_keeps_the_scenarios_thresholds(experiment_json: dict[str, Any]) -> None:
    """`--duration 80` of the 160 s experiment: the same calibration (no new one, the same
    cache entry), so the same isolations at the same times, up to the run's end."""
    res = runner.invoke(app, ["run", EXPERIMENT, "--duration", "80", "--json"])
    # 4: the paper's resize (robots 2 and 3 at 80.93 s since the threshold floor of
    # docs/scheme.md 9.3, 79.44 s before it; robots 1 and 4 at 81.01 s) falls after the
    # end: nobody has dropped robot 5 yet, so the members agree and the run is not clean.
    assert res.exit_code == 4, res.stderr
    assert "calibrating" not in res.stderr
    short = one_json(res.stdout)
    assert short["duration_s"] == 80.0 and short["calibration_s"] == 0.0
    assert short["isolations"] == [d for d in experiment_json["isolations"] if d["t"] < 80.0]
    assert short["resizes"] == [r for r in experiment_json["resizes"] if r["t"] < 80.0]
    assert {d["by"] for d in short["isolations"] if d["robot"] == 5} >= {1, 2, 3, 4}


def test_the_calibration_horizon_is_the_files_whatever_the_runs_length() -> None:
    sc = load_scenario(EXPERIMENT)
    for d in (2.0, 80.0, 300.0):
        run = apply_overrides(sc, duration=d)
        assert run.duration == d and calibration_horizon(run) == 160.0
        assert fingerprint(run) == fingerprint(sc)
        assert fingerprint(apply_overrides(run, duration=5.0)) == fingerprint(sc)
    # A stated horizon is kept, and is what the fingerprint follows.
    stated = sc.with_overrides(**{"thresholds.duration": 40.0})
    assert calibration_horizon(apply_overrides(stated, duration=80.0)) == 40.0
    assert fingerprint(stated) != fingerprint(sc)
    # What does shape the residuals still changes it.
    assert fingerprint(apply_overrides(sc, robots=6, clear_faults=True)) != fingerprint(sc)


def test_bad_scenario_path(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    res = runner.invoke(app, ["run", str(missing), "--json"])
    assert res.exit_code != 0
    assert res.stdout == ""
    assert str(missing) in flat(res.stderr) and "cannot read scenario file" in flat(res.stderr)


def test_bad_scenario_content(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[team]\nrobots = 5\n[[faults]]\nrobot = 9\nkind = 'stop'\nt_start = 1.0\n")
    res = runner.invoke(app, ["run", str(p), "--json"])
    assert res.exit_code != 0 and res.stdout == ""
    assert "faults[0].robot = 9" in flat(res.stderr)


@pytest.mark.parametrize(
    ("spec", "part"),
    [("5:boom@60", "unknown fault kind 'boom'"), ("9:stop@60", "robot = 9"), ("stop", "stop")],
)
def test_bad_fault_option(spec: str, part: str) -> None:
    res = runner.invoke(app, ["run", EXPERIMENT, "--json", "--fault", spec])
    assert res.exit_code != 0 and res.stdout == ""
    assert "error" in res.stderr and part in flat(res.stderr)


def test_bad_topology_option() -> None:
    res = runner.invoke(app, ["run", EXPERIMENT, "--topology", "hexagon"])
    assert res.exit_code != 0 and res.stdout == ""
    assert "hexagon" in flat(res.stderr)


# ---- calibrate ------------------------------------------------------------------------------


@pytest.fixture
def short_sim(tmp_path: Path) -> Path:
    """paper_sim cut to 45 s (both faults still happen), calibrated on 2 seeds: quick."""
    text = (SCENARIOS / "paper_sim.toml").read_text(encoding="utf-8")
    assert "duration = 80.0" in text
    p = tmp_path / "short_sim.toml"
    p.write_text(text.replace("duration = 80.0", "duration = 45.0"), encoding="utf-8")
    return p


def test_calibrate_json(short_sim: Path) -> None:
    res = runner.invoke(app, ["calibrate", str(short_sim), "--json", "--seeds", "2"])
    assert res.exit_code == 0, res.stderr
    out = one_json(res.stdout)
    sc = load_scenario(short_sim)
    assert out["robots"] == [1, 2, 3, 4]
    assert out["seeds"] == [10_000, 10_001] and out["duration"] == 45.0
    assert out["margin"] == 2.5
    assert len(out["values"]) == 4 and all(len(r) == 4 for r in out["values"])
    for vrow, mrow in zip(out["values"], out["maxima"], strict=True):
        for v, m in zip(vrow, mrow, strict=True):
            assert v == pytest.approx(2.5 * m) and v > 0
    # A robot's residual about itself carries its measurement noise: the largest of its row.
    for i, row in enumerate(out["values"]):
        assert row[i] == max(row)
    changed = sc.model_copy(update={"thresholds": sc.thresholds.model_copy(update={"seeds": 2})})
    assert out["fingerprint"] == fingerprint(changed)
    assert short_sim.read_text().count("values") == 0  # no --write, file untouched


def test_calibrate_write_then_run_uses_the_written_values(
    short_sim: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    res = runner.invoke(
        app, ["calibrate", str(short_sim), "--write", "--seeds", "2", "--margin", "3"]
    )
    assert res.exit_code == 0, res.stderr
    assert "written to" in res.stdout
    sc = load_scenario(short_sim)
    th = sc.thresholds
    assert th.mode == "calibrated" and th.values is not None
    assert th.seeds == 2 and th.margin == 3.0
    assert th.fingerprint == fingerprint(sc)
    assert len(sc.faults) == 2  # the [[faults]] survived the rewrite
    assert sc.gains.k_o == 5.0 and sc.duration == 45.0

    def no_calibration(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("a scenario with written values must not be recalibrated")

    monkeypatch.setattr(calibrate_module, "calibrate", no_calibration)
    monkeypatch.setattr(calibrate_module, "cached_calibration", no_calibration)
    used = resolve_thresholds(sc)
    floor = threshold_floor(sc)  # under every threshold about another robot
    for a, i in enumerate(sc.ids):
        for b, k in enumerate(sc.ids):
            want = th.values[a][b] if i == k else max(th.values[a][b], floor)
            assert used[i].constant[k] == pytest.approx(want, rel=1e-5)
    run = runner.invoke(app, ["run", str(short_sim), "--json"])
    assert run.exit_code == 0, run.stderr
    s = one_json(run.stdout)
    assert s["scenario"] == "paper_sim" and s["isolations"] == []


def test_changing_the_scenario_invalidates_written_values(short_sim: Path) -> None:
    res = runner.invoke(app, ["calibrate", str(short_sim), "--write", "--seeds", "2"])
    assert res.exit_code == 0, res.stderr
    sc = load_scenario(short_sim)
    other = sc.with_overrides(**{"noise.sigma": 0.02})
    assert isinstance(sc.thresholds, CalibratedThresholds)
    assert sc.thresholds.fingerprint == fingerprint(sc) != fingerprint(other)


def test_calibrate_bad_path(tmp_path: Path) -> None:
    res = runner.invoke(app, ["calibrate", str(tmp_path / "x.toml"), "--json"])
    assert res.exit_code != 0 and res.stdout == ""
    assert "cannot read scenario file" in flat(res.stderr)


def test_a_failed_distributed_run_says_which_process_broke_it_in_its_json(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A lockstep run whose plant died: exit 1, the reason on stderr, and with --json one
    object on stdout that a script can read (outcome, the processes that broke it)."""
    import fdir.cli.commands.run as run_module
    from fdir.cli.launch.distributed import LOCKSTEP_NO_RESUME, DistributedRunError

    def died(*_a: object, **_k: object) -> None:
        raise DistributedRunError(f"lockstep run failed: plant (exit -9, log p.log); "
                                  f"{LOCKSTEP_NO_RESUME}",
                                  [{"name": "plant", "exit": -9, "log": "p.log",
                                    "what": "exited"}])

    monkeypatch.setattr(run_module, "run_distributed", died)
    # team.toml as it is: its stored thresholds, no calibration before the (failed) run
    res = runner.invoke(app, ["run", str(SCENARIOS / "team.toml"), "--mode", "lockstep",
                              "--json"])
    assert res.exit_code == 1
    assert "no plant resume" in flat(res.stderr)
    out = one_json(res.stdout)
    assert out["outcome"] == "failed" and out["exit_code"] == 1 and out["mode"] == "lockstep"
    assert out["failed_processes"] == [{"name": "plant", "exit": -9, "log": "p.log",
                                        "what": "exited"}]

