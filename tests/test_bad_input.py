"""Every out-of-range command or scenario value: refused with the field and the value, exit 2,
no traceback, and with --json still a clear stderr (and nothing half-written on stdout)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fdir.cli.commands import app
from typer.testing import CliRunner

runner = CliRunner()
EXPERIMENT = "paper_experiment"


def flat(text: str) -> str:
    return " ".join(text.split())


@pytest.mark.parametrize(
    ("args", "part"),
    [
        (["--seed", "-1"], "-1"),
        (["--net", "1-9:down"], "link '1-9': robot 9 is not in the team 1..5"),
        (["--net", "9>1:loss=5%"], "link '9>1': robot 9 is not in the team 1..5"),
        (["--net", "1-3:down"], "robots 1 and 3 are not neighbours"),
        (["--net", "loss=2"], "loss"),
        (["--port", "0", "--mode", "lockstep"], "--port"),
        (["--duration", "1e9"], "duration"),
    ],
)
def test_run_refuses_bad_values(args: list[str], part: str) -> None:
    for extra in ([], ["--json"]):
        res = runner.invoke(app, ["run", EXPERIMENT, "--duration", "1", *args, *extra])
        assert res.exit_code == 2, (res.stdout, res.stderr)
        assert res.stdout == ""
        assert part in flat(res.stderr)
        assert "Traceback" not in res.stderr and "Value error," not in res.stderr
        assert res.exception is None or isinstance(res.exception, SystemExit)


@pytest.mark.parametrize(
    ("body", "part"),
    [
        ("seed = -1\n", "seed: Input should be greater than or equal to 0 (got -1)"),
        ('[[network.links]]\nlink = "1-9"\ndown = true\n', "robot 9 is not in the team"),
        ('[[network.links]]\nlink = "1-3"\ndown = true\n', "write 'pair:1-3'"),
        ("duration = inf\n", "duration = inf: must be a finite number"),
        ("[gains]\nk_o = inf\n", "gains.k_o = inf"),
        ('[team]\nrejoin = "maybe"\n',
         "team.rejoin: Input should be 'refuse' or 'rejoin' (got 'maybe')"),
    ],
)
def test_scenario_file_refuses_bad_values(tmp_path: Path, body: str, part: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(body)
    res = runner.invoke(app, ["run", str(p), "--json"])
    assert res.exit_code == 2, (res.stdout, res.stderr)
    assert res.stdout == "" and part in flat(res.stderr)
    assert "Traceback" not in res.stderr


def test_pair_on_a_non_edge_is_accepted(tmp_path: Path) -> None:
    p = tmp_path / "pair.toml"
    p.write_text('duration = 0.5\n[[network.links]]\nlink = "pair:1-3"\ndown = true\n')
    res = runner.invoke(app, ["run", str(p), "--json"])
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["calibration_s"] >= 0.0


def test_status_json_without_a_team_prints_an_object(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FDIR_STATE", str(tmp_path))
    res = runner.invoke(app, ["status", "--json", "--team", "nobody"])
    assert res.exit_code == 1
    doc = json.loads(res.stdout)
    assert doc["running"] is False and doc["team"] == "nobody" and "no team" in doc["error"]
    assert "no team 'nobody'" in flat(res.stderr)


def test_calibration_shows_progress_without_a_terminal_and_states_its_time(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FDIR_CACHE", str(tmp_path / "cache"))  # a fresh cache: it calibrates
    # The paper's simulation cut to 1 s in the file itself, so its 6 calibration runs are of
    # 1 s too (a --duration would keep the file's 80 s horizon).
    sim = tmp_path / "paper_sim.toml"
    text = (Path(__file__).resolve().parents[1] / "scenarios" / "paper_sim.toml").read_text(
        encoding="utf-8")
    assert "duration = 80.0" in text
    sim.write_text(text.replace("duration = 80.0", "duration = 1.0"), encoding="utf-8")
    res = runner.invoke(app, ["run", str(sim), "--json"])
    assert res.exit_code == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if "fault-free run " in ln]
    assert len(lines) == 6 and "6/6 done" in lines[-1]
    doc = json.loads(res.stdout)
    assert doc["calibration_s"] > 0.0
    # wall_s is the run's own time; the calibration before it is stated apart.
    again = runner.invoke(app, ["run", str(sim), "--json"])
    assert json.loads(again.stdout)["calibration_s"] == 0.0
    assert "fault-free run" not in again.stderr


@pytest.mark.parametrize("command", [["agent", "--id", "1"], ["plant"]])
def test_a_process_started_before_its_router_says_so(command: list[str]) -> None:
    from fdir.netem.zconfig import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    res = runner.invoke(app, [*command, "--scenario", "team", "--team", "early",
                              "--connect", endpoint])
    assert res.exit_code == 1, res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    err = flat(res.stderr)
    assert f"cannot join team 'early' through {endpoint}" in err
    assert "start it first" in err and "Traceback" not in res.output
