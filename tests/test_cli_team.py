"""`fdir up | inject | net | status | down` without a team: clear errors and exit codes
(no process is started)."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from fdir.cli.commands import app
from typer.testing import CliRunner

runner = CliRunner()


@pytest.fixture(autouse=True)
def empty_state(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    d = tmp_path / "state"
    monkeypatch.setenv("FDIR_STATE", str(d))
    monkeypatch.delenv("FDIR_TEAM", raising=False)
    return d


@pytest.mark.timeout(30)
@pytest.mark.parametrize("args", [
    ["inject", "3", "stop"],
    ["inject", "--clear", "3"],
    ["net", "delay=50ms"],
    ["net", "--show"],
    ["status"],
    ["status", "--json"],
    ["down"],
])
def test_no_team_running_exits_1_with_a_clear_message(args: list[str]) -> None:
    r = runner.invoke(app, [*args, "--team", "nobody"])
    assert r.exit_code == 1, r.output
    assert "no team 'nobody' is running" in r.output
    assert "fdir up" in r.output


@pytest.mark.timeout(30)
def test_a_stale_state_file_is_reported_and_removed(empty_state: Path) -> None:
    from fdir.cli.procs import state as st

    empty_state.mkdir(parents=True)
    dead = st.TeamState(team="old", endpoint="tcp/127.0.0.1:1", port=1,
                        supervisor_pid=2**22 + 12345, supervisor_pgid=2**22 + 12345,
                        robots=(1, 2, 3), spec_path="x", log_dir="y")
    st.write_state(dead)
    r = runner.invoke(app, ["status", "--team", "old"])
    assert r.exit_code == 1
    assert "is gone" in r.output
    assert not st.state_path("old").exists()


@pytest.mark.timeout(30)
def test_bad_arguments_exit_2() -> None:
    r = runner.invoke(app, ["net", "--team", "nobody", "delay=fast"])
    assert r.exit_code == 2, r.output
    r = runner.invoke(app, ["net", "--team", "nobody"])
    assert r.exit_code == 2
    r = runner.invoke(app, ["up", "--robots", "5", "--net", "bogus=1", "--team", "x"])
    assert r.exit_code == 2
    assert "unknown setting" in r.output


@pytest.mark.timeout(30)
def test_up_on_a_busy_port_names_the_port() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = runner.invoke(app, ["up", "--detach", "--team", "busy", "--port", str(port)])
    assert r.exit_code == 1, r.output
    assert f"port {port}" in r.output and "in use" in r.output


@pytest.mark.timeout(30)
@pytest.mark.parametrize("cmd", ["up", "inject", "net", "status", "down"])
def test_help(cmd: str) -> None:
    r = runner.invoke(app, [cmd, "--help"])
    assert r.exit_code == 0
    assert "--team" in r.output


@pytest.mark.timeout(30)
def test_the_default_team_scenario() -> None:
    from fdir.cli.scenario.model import load_scenario, packaged_scenario

    sc = load_scenario(packaged_scenario("team"))
    assert sc.team.robots == 5 and sc.team.topology.value == "ring"
    assert sc.path.kind in ("circle", "figure8")  # a closed path: it can run for ever
    assert sc.faults == ()
    assert sc.network.is_ideal


@pytest.mark.parametrize(
    ("argv", "want"),
    [
        (["up", "--foxglove"], ["up", "--foxglove", "8765"]),
        (["up", "--foxglove", "--robots", "3"], ["up", "--foxglove", "8765", "--robots", "3"]),
        (["up", "--foxglove", "9000"], ["up", "--foxglove", "9000"]),
        (["up", "--foxglove", "0", "--detach"], ["up", "--foxglove", "0", "--detach"]),
        (["up", "--foxglove", "-1"], ["up", "--foxglove", "-1"]),  # refused by the option
        (["up", "--robots", "3"], ["up", "--robots", "3"]),
    ],
)
def test_foxglove_port_is_optional(argv: list[str], want: list[str]) -> None:
    from fdir.cli.commands import fill_optional_values

    assert fill_optional_values(argv) == want


def test_foxglove_bare_and_bad_port_from_the_command_line() -> None:
    import subprocess
    import sys

    def fdir(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "fdir.cli", *args], capture_output=True,
                              text=True, timeout=60, check=False)

    # Bare --foxglove is accepted (then --detach refuses the combination, exit 2, by name).
    bare = fdir("up", "--foxglove", "--detach", "--team", "nobody-fox")
    assert bare.returncode == 2 and "--foxglove and --record" in bare.stderr, bare.stderr
    bad = fdir("up", "--foxglove", "-1")
    assert bad.returncode == 2 and "--foxglove" in bad.stderr, bad.stderr
