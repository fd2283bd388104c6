"""`fdir up` starts at once: its scenario carries thresholds for the code as it is."""

from __future__ import annotations

from pathlib import Path

from fdir.agents.params import CalibratedThresholds
from fdir.cli.scenario.calibrate import fingerprint
from fdir.cli.scenario.model import load_scenario

TEAM = Path(__file__).resolve().parents[1] / "scenarios" / "team.toml"


def test_team_scenario_thresholds_match_the_code() -> None:
    sc = load_scenario(TEAM)
    th = sc.thresholds
    assert isinstance(th, CalibratedThresholds)
    assert th.values is not None and len(th.values) == sc.team.robots
    assert th.fingerprint == fingerprint(sc), (
        "scenarios/team.toml holds thresholds for other code: run "
        "`fdir calibrate scenarios/team.toml --write` (or `fdir up` recalibrates on every start)"
    )
