"""The wheel: one import name (fdir) in site-packages, scenarios inside, and it runs from
anywhere without the source tree.

Built from a copy of the sources (so no build/ or egg-info lands in the checkout) with the
test venv's setuptools, no build isolation, no index: offline and a few seconds. Installed
(non-editable, --no-deps) into a fresh venv that sees this venv's dependencies through a
plain path line, never its editable finder, so the fdir it imports is the wheel's.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "agents", "plant", "netem", "cli", "scenarios")
PACKAGE_DIRS = ("agents", "plant", "netem", "cli", "scenarios")  # fdir.<name>


def source_modules() -> list[str]:
    """Every module of the checkout, as its path inside the wheel (fdir/cli/engine/x.py)."""
    return sorted(f"fdir/{p.relative_to(ROOT).as_posix()}" for d in PACKAGE_DIRS
                  for p in (ROOT / d).rglob("*.py") if "__pycache__" not in p.parts)


def _run(*cmd: str | Path, cwd: Path, env: dict[str, str] | None = None,
         timeout: float = 120) -> subprocess.CompletedProcess[str]:
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=timeout, check=False)
    assert out.returncode == 0, f"{cmd}: exit {out.returncode}\n{out.stdout[-2000:]}\n" \
                                f"{out.stderr[-3000:]}"
    return out


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(ROOT / name, src / name)
    dist = tmp_path_factory.mktemp("dist")
    _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
         "--no-index", "-q", "-w", dist, src, cwd=src)
    (whl,) = dist.glob("fdir-*.whl")
    return whl


def test_the_wheel_holds_only_the_fdir_package(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/", 1)[0] for n in names}
    (info,) = [t for t in tops if t.endswith(".dist-info")]
    assert tops == {"fdir", info}, tops
    assert info.startswith("fdir-")
    # Every module of the checkout is in the wheel: a sub-package left out of
    # [tool.setuptools] packages in pyproject.toml would be missing here.
    missing = [m for m in source_modules() if m not in names]
    assert not missing, f"not in the wheel (add the sub-package to pyproject.toml): {missing}"
    assert "fdir/cli/engine/result.py" in names and "fdir/netem/wire/codec.py" in names
    assert "fdir/__init__.py" not in names  # a namespace package: no code of its own
    for scenario in ("paper_experiment", "paper_sim", "team"):
        assert f"fdir/scenarios/{scenario}.toml" in names, scenario
    assert not [n for n in names if "/tests/" in n or "/bench/" in n or n.endswith(".pyc")]
    entry = zipfile.ZipFile(wheel).read(f"{info}/entry_points.txt").decode()
    assert "fdir = fdir.cli.commands:main" in entry


@pytest.mark.timeout(240)
def test_a_non_editable_install_runs_a_packaged_scenario_from_elsewhere(
    wheel: Path, tmp_path: Path
) -> None:
    venv = tmp_path / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp_path)
    py = venv / "bin" / "python"
    site = Path(_run(py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])",
                     cwd=tmp_path).stdout.strip())
    # Plain path lines: the .pth files in those directories (the editable fdir) are not run.
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "_test_deps.pth").write_text("\n".join(sorted(deps)) + "\n")
    _run(sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index",
         "-q", wheel, cwd=tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    # The session's calibration cache (tests/conftest.py): a run of 2 s calibrates over the
    # scenario's own 160 s, which the in-process acceptance tests have cached by now (the
    # installed wheel's sources are the checkout's, so its fingerprint is the same).
    env["FDIR_CACHE"] = os.environ["FDIR_CACHE"]
    where = _run(py, "-c", "import fdir.cli, fdir.agents, fdir.scenarios as s; "
                 "print(fdir.cli.__file__); print(s.__file__)", cwd=elsewhere, env=env)
    for line in where.stdout.split():
        assert Path(line).is_relative_to(site), where.stdout  # the wheel's, not the checkout's
    fdir = venv / "bin" / "fdir"
    for scenario in ("paper_experiment", "scenarios/paper_experiment.toml"):
        out = _run(fdir, "run", scenario, "--duration", "2", "--json", cwd=elsewhere, env=env)
        summary = json.loads(out.stdout)
        assert summary["scenario"] == "paper_experiment" and summary["duration_s"] == 2.0
        assert summary["robots"] == [1, 2, 3, 4, 5]
    # A child process (python -m fdir.cli ...) finds the same installed package.
    out = _run(py, "-m", "fdir.cli", "--help", cwd=elsewhere, env=env)
    assert "run" in out.stdout
