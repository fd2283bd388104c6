"""The distributed lockstep run is the in-process run, bit for bit (multi-process, Zenoh).

Every robot and the plant run as their own OS process over a Zenoh router on loopback; the
launcher reaps every child even when the test fails (fdir.cli.launch.launcher.TeamHandle.stop).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from fdir.netem.zconfig import free_port

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT = ROOT / "scenarios" / "paper_experiment.toml"
SAME = (
    "isolations",
    "resizes",
    "final_members",
    "task_error",
    "false_alarms",
    "missed",
    "phi_hat_rms",
    "faults",
    "robots",
    "seed",
    "duration_s",
    "dt_s",
)


def fdir_json(*args: str, timeout: float, env_dir: Path) -> dict[str, Any]:
    env = {"FDIR_STATE": str(env_dir / "state")}
    import os

    full_env = {**os.environ, **env}
    out = subprocess.run(
        [sys.executable, "-m", "fdir.cli", "run", *args, "--json"],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env=full_env,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, out.stdout[-2000:]
    result: dict[str, Any] = json.loads(lines[0])
    return result


@pytest.mark.multiprocess
@pytest.mark.timeout(420)
def test_lockstep_equals_inprocess_on_the_paper_experiment(tmp_path: Path) -> None:
    inproc = fdir_json(
        str(EXPERIMENT), "--mode", "inprocess", "--seed", "3", timeout=300, env_dir=tmp_path
    )
    lock = fdir_json(
        str(EXPERIMENT),
        "--mode",
        "lockstep",
        "--seed",
        "3",
        "--port",
        str(free_port()),
        timeout=400,
        env_dir=tmp_path,
    )
    assert inproc["mode"] == "inprocess" and lock["mode"] == "lockstep"
    for key in SAME:
        assert lock[key] == inproc[key], key
    # And it is the real experiment: every healthy robot isolated robot 5, nobody else.
    assert {d["by"] for d in lock["isolations"] if d["robot"] == 5} >= {1, 2, 3, 4}
    assert not lock["false_alarms"] and not lock["missed"]
    # Same link traffic, counted by each receiver's emulator.
    for link, counts in inproc["links"].items():
        assert lock["links"][link]["delivered"] == counts["delivered"], link
        assert lock["links"][link]["seq_gaps"] == 0


@pytest.mark.multiprocess
@pytest.mark.timeout(300)
def test_lockstep_with_impairments_equals_inprocess(tmp_path: Path) -> None:
    # Robot 5 stops at 15 s (not 60) to keep the run short; isolations come within seconds.
    args = (
        str(EXPERIMENT),
        "--seed",
        "2",
        "--duration",
        "30",
        "--clear-faults",
        "--fault",
        "5:stop@15",
        "--net",
        "delay=30ms,jitter=20ms,loss=10%,duplicate=2%,reorder=5%",
    )
    inproc = fdir_json(*args, "--mode", "inprocess", timeout=200, env_dir=tmp_path)
    lock = fdir_json(
        *args, "--mode", "lockstep", "--port", str(free_port()), timeout=250, env_dir=tmp_path
    )
    for key in SAME:
        assert lock[key] == inproc[key], key
    assert {d["by"] for d in lock["isolations"] if d["robot"] == 5} >= {1, 2, 3, 4}
    for link, counts in inproc["links"].items():
        for name in ("delivered", "dropped", "duplicated", "reordered"):
            assert lock["links"][link][name] == counts[name], (link, name)


@pytest.mark.multiprocess
@pytest.mark.timeout(240)
def test_realtime_run_gives_the_same_summary(tmp_path: Path) -> None:
    """`fdir run --mode realtime`: robots on their own timers, the same JSON summary."""
    rt = fdir_json(str(EXPERIMENT), "--mode", "realtime", "--speed", "1", "--duration", "20",
                   "--clear-faults", "--fault", "5:stop@8", "--port", str(free_port()),
                   timeout=200, env_dir=tmp_path)
    assert rt["mode"] == "realtime"
    for key in (*SAME, "links", "wall_s", "rtf", "lateness_ms", "kept_up"):
        assert key in rt, key
    assert set(rt["lateness_ms"]) == {"1", "2", "3", "4", "5"}
    assert {d["by"] for d in rt["isolations"] if d["robot"] == 5} >= {1, 2, 3, 4}
    assert not rt["false_alarms"]
