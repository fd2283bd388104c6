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

from tests._realtime import assert_says_it_did_not_keep_up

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


def fdir_json(
    *args: str, timeout: float, env_dir: Path, codes: tuple[int, ...] = (0,)
) -> dict[str, Any]:
    """``fdir run ... --json``; ``codes``: the exit codes the run may end with (4: the run
    ended before the paper's Δ_d,max resize, so the faulty robot is still a member, which
    the summary rightly calls not clean). The JSON's ``exit_code`` must say the same."""
    return fdir_run(*args, timeout=timeout, env_dir=env_dir, codes=codes)[0]


def fdir_run(
    *args: str, timeout: float, env_dir: Path, codes: tuple[int, ...] = (0,)
) -> tuple[dict[str, Any], str]:
    """:func:`fdir_json`, and what the command wrote on stderr."""
    env = {"FDIR_STATE": str(env_dir / "state")}
    import os

    full_env = {**os.environ, **env}
    out = subprocess.run([sys.executable, "-m", "fdir.cli", "run", *args, "--json"],
                         capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                         env=full_env, check=False)
    assert out.returncode in codes, out.stderr[-3000:]
    return _one_result(out.stdout, out.returncode), out.stderr


def _one_result(stdout: str, code: int) -> dict[str, Any]:
    """The run's one JSON line, whose exit code is the command's."""
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, stdout[-2000:]
    result: dict[str, Any] = json.loads(lines[0])
    assert result["exit_code"] == code, result.get("problems")
    return result


def inprocess_json(*args: str, codes: tuple[int, ...] = (0,)) -> dict[str, Any]:
    """``fdir run ... --mode inprocess --json`` in this process (typer's CliRunner: the same
    command, without a fresh interpreter; a calibration it needs runs on the session's warm
    pool, and lands in the session's cache, where the distributed run then finds it)."""
    from fdir.cli.commands import app
    from typer.testing import CliRunner

    res = CliRunner().invoke(app, ["run", *args, "--mode", "inprocess", "--json"])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    assert res.exit_code in codes, res.stderr[-3000:]
    return _one_result(res.stdout, res.exit_code)


@pytest.mark.multiprocess
@pytest.mark.timeout(300)
def test_lockstep_equals_inprocess_on_the_paper_experiment(tmp_path: Path) -> None:
    """The paper's experiment through its detection and its Delta_d,max resize, with robot 5
    stopping at 8 s instead of 60 s (isolations at 10.2-10.85 s, resizes at 28.2-28.85 s, on
    the thresholds of the file's 160 s, which --duration keeps; the
    160 s run, identical decisions, is ``bench/bench_lockstep.py``: it takes minutes in
    lockstep)."""
    args = (str(EXPERIMENT), "--seed", "3", "--duration", "30", "--clear-faults",
            "--fault", "5:stop@8")
    inproc = inprocess_json(*args)
    lock = fdir_json(*args, "--mode", "lockstep", "--port", str(free_port()), timeout=250,
                     env_dir=tmp_path)
    assert inproc["mode"] == "inprocess" and lock["mode"] == "lockstep"
    for key in SAME:
        assert lock[key] == inproc[key], key
    # And it is the real experiment: every healthy robot isolated robot 5, nobody else, and
    # resized Delta_d,max later.
    assert {d["by"] for d in lock["isolations"] if d["robot"] == 5} >= {1, 2, 3, 4}
    assert {(r["robot"], r["removed"]) for r in lock["resizes"]} == {(i, 5) for i in (1, 2, 3, 4)}
    assert not lock["false_alarms"] and not lock["missed"]
    # Same link traffic, counted by each receiver's emulator.
    for link, counts in inproc["links"].items():
        assert lock["links"][link]["delivered"] == counts["delivered"], link
        assert lock["links"][link]["seq_gaps"] == 0
    # A run that ended as it should leaves nothing behind in the state directory.
    assert _left_in(tmp_path / "state") == []


def _left_in(state: Path) -> list[str]:
    return sorted(p.name for p in state.iterdir()) if state.exists() else []


@pytest.mark.multiprocess
@pytest.mark.timeout(240)
def test_a_lockstep_run_whose_plant_is_killed_names_the_plant(tmp_path: Path) -> None:
    """`kill PLANT_PID` (SIGTERM: the plant stops cleanly, exit code 0, without its report)
    at t = 1 s of a lockstep run: the run fails naming the plant as the cause, the robots
    that left after it (exit code 4), and keeps the run's logs and spec, saying where."""
    import os
    import signal
    import threading

    from fdir.cli.launch.distributed import DistributedRunError, run_distributed
    from fdir.cli.launch.launcher import TeamHandle
    from fdir.cli.procs.runspec import Mode
    from fdir.cli.scenario.model import load_scenario
    from fdir.cli.scenario.overrides import apply_overrides
    from fdir.cli.study.calibrate import resolve_thresholds

    base = apply_overrides(load_scenario(ROOT / "scenarios" / "team.toml"), clear_faults=True)
    sc = apply_overrides(base, duration=30.0)
    th = resolve_thresholds(base)  # the file's stored thresholds: no calibration
    table = tuple(tuple(th[i].constant[k] for k in sc.ids) for i in sc.ids)
    handles: list[TeamHandle] = []
    killed = threading.Event()

    def progress(t: float) -> None:  # on a zenoh thread, from the robots' Status
        if t >= 1.0 and handles and not killed.is_set():
            killed.set()
            os.kill(next(c.pid for c in handles[0].children if c.name == "plant"),
                    signal.SIGTERM)

    port = free_port()
    with pytest.raises(DistributedRunError) as info:
        run_distributed(sc, table, mode=Mode.LOCKSTEP, seed=sc.seed, port=port,
                        workdir=tmp_path, timeout=100.0, progress=progress,
                        before_start=handles.append)
    assert killed.is_set()
    msg = str(info.value)
    assert msg.startswith("lockstep run failed: the plant stopped: plant (pid "), msg
    assert "no plant resume" in msg, msg
    first, *rest = info.value.processes
    assert first["name"] == "plant" and first["cause"] is True, info.value.processes
    assert all(str(p["name"]).startswith("robot") and not p["cause"] for p in rest)
    assert all(p["exit"] in (4, None) for p in rest), rest  # left after it, or leaving
    logs, spec = tmp_path / f"run{port}.logs", tmp_path / f"run{port}.spec.json"
    assert f"logs are kept in {logs}" in msg and spec.exists(), msg
    assert "SIGTERM: stopping" in (logs / "plant.log").read_text()


@pytest.mark.multiprocess
@pytest.mark.timeout(300)
def test_lockstep_with_impairments_equals_inprocess(tmp_path: Path) -> None:
    # Robot 5 stops at 8 s (not 60) to keep the run short; isolations come within seconds
    # (10.5-11.3 s); the run ends before the resize (exit code 4, in both runs). Calibrated
    # over a stated 20 s: this network needs a calibration of its own, and --duration alone
    # keeps the file's 160 s horizon.
    experiment = tmp_path / "experiment.toml"
    text = EXPERIMENT.read_text(encoding="utf-8")
    assert "\nseeds = 6\n" in text
    experiment.write_text(text.replace("\nseeds = 6\n", "\nseeds = 6\nduration = 20.0\n"),
                          encoding="utf-8")
    args = (
        str(experiment),
        "--seed",
        "2",
        "--duration",
        "20",
        "--clear-faults",
        "--fault",
        "5:stop@8",
        "--net",
        # limit=4: the 30 +- 20 ms of delay hold up to 5 messages, so full queues drop some
        "delay=30ms,jitter=20ms,loss=10%,duplicate=2%,reorder=5%,limit=4",
    )
    inproc = inprocess_json(*args, codes=(0, 4))
    lock = fdir_json(
        *args, "--mode", "lockstep", "--port", str(free_port()), timeout=250, env_dir=tmp_path,
        codes=(0, 4),
    )
    assert (lock["outcome"], lock["problems"]) == (inproc["outcome"], inproc["problems"])
    for key in SAME:
        assert lock[key] == inproc[key], key
    assert {d["by"] for d in lock["isolations"] if d["robot"] == 5} >= {1, 2, 3, 4}
    for link, counts in inproc["links"].items():
        for name in ("delivered", "dropped", "duplicated", "reordered", "tail_drops",
                     "in_flight"):
            assert lock["links"][link][name] == counts[name], (link, name)
        assert counts["in_flight"] <= 4, (link, counts)
    assert all(c["tail_drops"] > 0 for c in inproc["links"].values()), inproc["links"]


# Realtime against in-process, same seed: robots on their own timers act on estimates a tick
# or more stale, so decisions come a little later and the task error differs. Tolerances,
# for a run that kept up (p99 tick lateness within one step, as the summary reports); seen
# here in such a run (p99 4.5 ms): isolations 0.00-0.01 s later, task errors 0.0003 m apart.
DECISION_S = 0.5  # each isolation / resize / detection latency within 0.5 s of in-process
TASK_M = 0.02  # centroid and formation RMS within 2 cm (the formation radius is 0.5 m)
DELIVERED = 0.95  # each link delivers at least 95 % of what in-process delivers (no loss set)
SETUP = ("robots", "seed", "duration_s", "dt_s", "faults", "thresholds", "topology", "dim")
OUTCOME = ("final_members", "false_alarms", "missed", "phi_hat_rms")


def _decisions(summary: dict[str, Any], name: str) -> dict[tuple[int, ...], float]:
    """Who decided about whom -> when: isolations (by, robot), resizes (robot, removed,
    *members left)."""
    out: dict[tuple[int, ...], float] = {}
    for d in summary[name]:
        key = ((d["by"], d["robot"]) if name == "isolations"
               else (d["robot"], d["removed"], *d["members"]))
        assert key not in out, (name, key)
        out[key] = d["t"]
    return out


@pytest.mark.multiprocess
@pytest.mark.timeout(240)
def test_realtime_run_gives_the_same_summary(tmp_path: Path) -> None:
    """`fdir run --mode realtime`: robots on their own timers, the same JSON summary as the
    in-process run of the same seed, value for value, within the tolerances above, when the
    machine kept up. When it did not, the robots acted on stale data, so the decisions
    cannot be compared: the run must then say so (tests/_realtime.py), and the comparisons
    left out are named in a warning. (That a realtime run is paced at --speed, never faster,
    is a timing figure: bench/bench_realtime.py reports it.)"""
    args = (str(EXPERIMENT), "--duration", "20", "--clear-faults", "--fault", "5:stop@8")
    # 4 (not clean): the run ends before the paper's resize, 18 s after the stop.
    inproc = inprocess_json(*args, codes=(0, 4))
    rt, stderr = fdir_run(*args, "--mode", "realtime", "--speed", "1", "--port",
                          str(free_port()), timeout=200, env_dir=tmp_path, codes=(0, 3, 4))
    # Whatever the load: the run's set-up, its links, and its own lateness figures.
    assert rt["mode"] == "realtime"
    assert _left_in(tmp_path / "state") == []  # its logs and spec removed: it ended well
    assert set(rt) == set(inproc) | {"lateness_ms", "kept_up"}
    for key in SETUP:
        assert rt[key] == inproc[key], key
    assert rt["links"].keys() == inproc["links"].keys()
    assert set(rt["lateness_ms"]) == {"1", "2", "3", "4", "5"}
    for v in rt["lateness_ms"].values():
        assert 0 <= v["p50"] <= v["p99"] <= v["max"]
    worst = max(v["p99"] for v in rt["lateness_ms"].values())
    assert rt["kept_up"] == (worst <= 1e3 * rt["dt_s"])
    assert ("did not keep up" in " ".join(stderr.split())) == (not rt["kept_up"]), stderr
    if rt["kept_up"]:
        assert rt["exit_code"] == inproc["exit_code"]
        assert_realtime_matches(inproc, rt)
    else:
        assert_says_it_did_not_keep_up(
            rt, "realtime decisions, task errors and deliveries against in-process")


def assert_realtime_matches(inproc: dict[str, Any], rt: dict[str, Any]) -> None:
    """The realtime summary of a run that kept up, value for value beside in-process."""
    for key in OUTCOME:
        assert rt[key] == inproc[key], key
    # Same decisions (who, whom, members left), each at nearly the same simulated time.
    for name in ("isolations", "resizes"):
        want, got = _decisions(inproc, name), _decisions(rt, name)
        assert got.keys() == want.keys(), name
        for k, t in want.items():
            assert abs(got[k] - t) <= DECISION_S, (name, k, got[k], t)
    assert {d["by"] for d in rt["isolations"] if d["robot"] == 5} >= {1, 2, 3, 4}
    assert rt["detection_latency"].keys() == inproc["detection_latency"].keys()
    for f, lat in inproc["detection_latency"].items():
        assert rt["detection_latency"][f]["by"] == lat["by"]
        for edge in ("first_s", "last_s"):
            assert abs(rt["detection_latency"][f][edge] - lat[edge]) <= DECISION_S, (f, edge)
    for key in ("centroid_rms", "formation_rms"):
        assert abs(rt["task_error"][key] - inproc["task_error"][key]) <= TASK_M, key
    # Nothing dropped or duplicated on loopback, nearly everything delivered.
    for link, counts in inproc["links"].items():
        got_link = rt["links"][link]
        assert got_link["dropped"] == got_link["duplicated"] == 0, link
        assert got_link["delivered"] >= DELIVERED * counts["delivered"], (link, got_link)


@pytest.mark.multiprocess
@pytest.mark.timeout(300)
def test_lockstep_with_healing_equals_inprocess(tmp_path: Path) -> None:
    """A star of 6 loses its hub and a leaf together (several faults: isolated block by
    block, dropped in one resize), heals (the leaves subscribe to each other at run time),
    then another leaf stops: the links made at run time take the same messages in both runs
    (from two steps after the heal), so lockstep is still the in-process run, links
    included."""
    args = (str(ROOT / "scenarios" / "team.toml"), "--robots", "6", "--topology", "star",
            "--heal", "--clear-faults", "--fault", "1:stop@4", "--fault", "3:stop@4",
            "--fault", "5:stop@12", "--duration", "18")
    inproc = inprocess_json(*args)
    lock = fdir_json(*args, "--mode", "lockstep", "--port", str(free_port()), timeout=250,
                     env_dir=tmp_path)
    assert inproc["final_members"] == {str(i): [2, 4, 6] for i in (2, 4, 6)}
    first = [r for r in inproc["resizes"] if r["removed"] in (1, 3) and r["robot"] == 2]
    assert len({r["t"] for r in first}) == 1 and len(first) == 2  # one resize of {1, 3}
    for key in (*SAME, "links", "notes"):
        assert lock[key] == inproc[key], key
