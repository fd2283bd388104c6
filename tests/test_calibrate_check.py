"""`fdir calibrate --check`: a scenario file's thresholds beside a recalibration with the code.

CI runs it on scenarios/team.toml (what `fdir up` starts with), so a change to the code that
moves its thresholds fails here, by name, while a change that only makes the fingerprint
stale does not. One calibration per session: the other checks hit the same cache entry
(values are not part of the fingerprint).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from fdir.cli.commands import app
from typer.testing import CliRunner

TEAM = Path(__file__).resolve().parents[1] / "scenarios" / "team.toml"
runner = CliRunner()


def check(path: Path, *extra: str) -> tuple[int, dict[str, Any]]:
    res = runner.invoke(app, ["calibrate", str(path), "--check", "--json", *extra])
    assert res.exit_code == 2 or res.stdout.count("\n") == 1, (res.stdout, res.stderr)
    return res.exit_code, json.loads(res.stdout) if res.exit_code != 2 else {}


def values_of(text: str) -> list[list[float]]:
    block = text[text.index("values = [") + len("values = ["):]
    return [[float(v) for v in row.split(",")]
            for row in re.findall(r"^\s*\[([^\]]+)\],?$", block, re.M)]


def with_values(tmp_path: Path, change: dict[tuple[int, int], float]) -> Path:
    """team.toml with the (row, column) values scaled by the given factors."""
    text = TEAM.read_text(encoding="utf-8")
    rows = values_of(text)
    for (a, b), factor in change.items():
        rows[a][b] *= factor
    head = text[: text.index("values = [")]
    body = ",\n".join("  [" + ", ".join(f"{v:.6g}" for v in r) + "]" for r in rows)
    p = tmp_path / "team.toml"
    p.write_text(f"{head}values = [\n{body},\n]\n", encoding="utf-8")
    return p


def test_team_toml_thresholds_fit_the_code() -> None:
    code, out = check(TEAM)
    assert code == 0, out
    assert out["ok"] and out["moved"] == [] and out["scenario"] == "team"
    assert abs(out["largest"]["change"]) <= out["tolerance"] == 0.01
    # A same-code recalibration differs from the file only by its 6-digit rounding.
    assert abs(out["largest"]["change"]) < 1e-5, out["largest"]


def test_check_names_each_moved_threshold_and_exits_1(tmp_path: Path) -> None:
    written = values_of(TEAM.read_text(encoding="utf-8"))
    p = with_values(tmp_path, {(1, 2): 1.1, (0, 0): 0.5, (3, 4): 1.005})
    code, out = check(p)
    assert code == 1 and not out["ok"]
    moved = {(c["robot"], c["about"]): c for c in out["moved"]}
    assert set(moved) == {(2, 3), (1, 1)}  # 0.5 % (robot 4 about 5) is within 1 %
    assert moved[(2, 3)]["change"] == pytest.approx(1 / 1.1 - 1, abs=1e-4)
    assert moved[(1, 1)]["change"] == pytest.approx(1.0, abs=1e-4)
    assert out["largest"]["robot"] == 1 and out["largest"]["about"] == 1
    # Each moved entry: the edited file's value, and a recalibration that agrees with what
    # team.toml itself holds, within the check's own tolerance.
    for (robot, about), factor in (((2, 3), 1.1), ((1, 1), 0.5)):
        c = moved[(robot, about)]
        was = written[robot - 1][about - 1]
        assert c["file"] == pytest.approx(was * factor, rel=1e-5)
        assert c["now"] == pytest.approx(was, rel=out["tolerance"])
    code, out = check(p, "--tolerance", "0.001")
    assert code == 1 and {(c["robot"], c["about"]) for c in out["moved"]} == {
        (2, 3), (1, 1), (4, 5)}
    text = runner.invoke(app, ["calibrate", str(p), "--check"])
    assert text.exit_code == 1
    assert "2 thresholds moved beyond 1 %" in text.stdout
    c = moved[(2, 3)]
    assert (f"robot 2 about robot 3: {c['file']:.6g} -> {c['now']:.6g} "
            f"({100 * c['change']:+.3g} %)") in text.stdout


def test_a_stale_fingerprint_alone_passes_and_says_so(tmp_path: Path) -> None:
    p = tmp_path / "team.toml"
    text = TEAM.read_text(encoding="utf-8")
    p.write_text(re.sub(r'fingerprint = "[0-9a-f]+"', 'fingerprint = "0123456789abcdef"', text),
                 encoding="utf-8")
    code, out = check(p)
    assert code == 0 and out["ok"]
    assert out["fingerprint"]["file"] == "0123456789abcdef" and not out["fingerprint"]["current"]
    res = runner.invoke(app, ["calibrate", str(p), "--check"])
    assert res.exit_code == 0 and "stale" in res.stdout and "--write" in res.stdout


def test_check_needs_written_values_and_no_overrides(tmp_path: Path) -> None:
    p = tmp_path / "bare.toml"
    text = TEAM.read_text(encoding="utf-8")
    p.write_text(text[: text.index("fingerprint =")], encoding="utf-8")
    res = runner.invoke(app, ["calibrate", str(p), "--check"])
    assert res.exit_code == 2 and "no calibrated threshold values" in " ".join(res.stderr.split())
    res = runner.invoke(app, ["calibrate", str(TEAM), "--check", "--write", "--seeds", "2"])
    assert res.exit_code == 2 and "--write" in res.stderr and "--seeds" in res.stderr
