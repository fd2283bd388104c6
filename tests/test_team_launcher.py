"""Multi-process: the launcher's Python API (start_team / TeamHandle) that `fdir up` and
`fdir run --mode` share: readiness from liveliness tokens, a clear error naming who is
missing, and every child reaped."""

from __future__ import annotations

import time

import pytest
from fdir.cli.launch import launcher as ln
from fdir.cli.procs import state as st
from fdir.cli.procs.runspec import RunSpec
from fdir.cli.scenario.model import load_scenario, packaged_scenario
from fdir.netem.zconfig import free_port

pytestmark = pytest.mark.multiprocess


def _spec(team: str) -> RunSpec:
    sc = load_scenario(packaged_scenario("team"))
    return RunSpec(scenario=sc, team=team, until_stopped=True)


@pytest.mark.timeout(120)
def test_children_that_never_come_up_are_named_and_reaped(tmp_path: object) -> None:
    from pathlib import Path

    work = Path(str(tmp_path))
    handle = ln.start_team(_spec("tbad"), port=free_port(), workdir=work,
                           extra_args=("--no-such-option",))
    with handle, pytest.raises(ln.NotReadyError) as info:
        handle.wait_ready(30)
    text = str(info.value)
    assert "not ready" in text and "plant" in text and "robot 1" in text
    assert all(c.popen.returncode is not None for c in handle.children)
    assert not any(st.pid_alive(c.pid) for c in handle.children)


@pytest.mark.timeout(120)
def test_start_team_ready_start_stop(tmp_path: object) -> None:
    from pathlib import Path

    port = free_port()
    with ln.start_team(_spec("tapi"), port=port, workdir=Path(str(tmp_path))) as handle:
        assert handle.endpoint == f"tcp/127.0.0.1:{port}"
        assert len(handle.children) == 6
        assert len(handle.pgids) == 1  # one process group, led by the plant
        handle.wait_ready(40)
        assert handle.missing() == []
        epoch = handle.start()
        assert epoch > time.time() - 1
        assert handle.exited() == []
        with pytest.raises(ln.PortBusyError):
            ln.check_port(port)
    codes = handle.stop()  # idempotent
    assert set(codes) == {"plant", *(f"robot {i}" for i in range(1, 6))}
    assert not any(st.pid_alive(c.pid) for c in handle.children)
    ln.check_port(port)  # the router is closed
