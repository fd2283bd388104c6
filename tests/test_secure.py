"""Multi-process: ``--secure --tls``. Intruders on a secure team's router are refused and the
team runs on undisturbed: its decisions are the in-process run's (lockstep is bit for bit
the in-process run, so a single accepted forged message would show). The same rules over
plain TCP (``--secure`` alone) are checked on one router in tests/test_secure_tls.py."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from fdir.agents.params import Detection
from fdir.cli.engine.inprocess import run_inprocess
from fdir.cli.launch import launcher as ln
from fdir.cli.launch.distributed import run_distributed
from fdir.cli.launch.secure import OPERATOR, access_control, robot_user
from fdir.cli.procs.runspec import Mode
from fdir.cli.scenario.model import load_scenario
from fdir.cli.study.calibrate import resolve_thresholds
from fdir.netem import keys
from fdir.netem.errors import QueryTimeoutError, TransportError
from fdir.netem.wire import FaultCommand, Input, Limits, Measurement, YHat
from fdir.netem.zconfig import free_port
from fdir.netem.zenoh_transport import ZenohTransport
from fdir.plant.faults import parse_fault_spec

pytestmark = pytest.mark.multiprocess


def _session(handle: ln.TeamHandle, user: str | None, *, certificate: bool = True
             ) -> ZenohTransport:
    settings = ln.child_settings(handle.endpoint)
    if user is not None:
        assert handle.credentials is not None
        extra = handle.credentials.credential(user).zenoh_extra()
        if not certificate:  # the password and the team's CA, no certificate of its own
            extra = {k: v for k, v in extra.items()
                     if "connect_" not in k and "enable_mtls" not in k}
        settings = settings.model_copy(update={"extra": extra})
    lim = Limits(max_robot=handle.spec.scenario.team.robots, dim=handle.spec.scenario.dim)
    return ZenohTransport.open(settings, limits=lim, name=f"intruder-{user}")


def test_access_control_names_only_own_keys() -> None:
    acl = access_control("lab", (1, 2))
    rules = {r["id"]: r for r in acl["rules"]}
    assert acl["default_permission"] == "deny"
    assert rules["robot-2"]["key_exprs"] == [f"fdir/lab/robot/2/{c}" for c in
                                              ("yhat", "input", "status", "event", "report")]
    assert "fdir/lab/plant/measurements" in rules["plant"]["key_exprs"]
    assert rules["operator"]["key_exprs"] == ["fdir/lab/net/cmd", "fdir/lab/plant/fault",
                                              "fdir/lab/proc/**"]
    assert rules["robot-2-proc"]["key_exprs"] == ["fdir/lab/proc/robot/2"]
    # Who may ask the robots' process queryables: the robots (whether they were excluded)
    # and the plant (a restarted plant resumes the bodies where the robots say they are).
    asking = {p["id"] for p in acl["policies"] if "ask-teammates" in p["rules"]}
    assert asking == {"plant", "robot-1", "robot-2"}


@pytest.mark.timeout(180)
def test_secure_tls_team_refuses_intruders_and_runs_undisturbed(tmp_path: Path) -> None:
    base = load_scenario("paper_experiment")
    sc = base.model_copy(update={
        "duration": 10.0, "faults": (parse_fault_spec("5:stop@5", base.dim),),
        "detection": Detection(**(base.detection.model_dump() | {"resize": "immediate"}))})
    th = resolve_thresholds(sc)
    ref = run_inprocess(sc, th)
    assert {d.robot for d in ref.isolations} == {5}, "the reference run isolates robot 5"
    ids = sc.ids
    table = tuple(tuple(th[i].constant[k] for k in ids) for i in ids)

    stop = threading.Event()
    seen: dict[str, object] = {}
    threads: list[threading.Thread] = []

    def intrude(handle: ln.TeamHandle) -> None:
        team, dim = handle.team, sc.dim
        seen["endpoint"] = handle.endpoint
        assert handle.credentials is not None
        seen["users"] = [p.stem for p in handle.credentials.directory.glob("*.json")]
        try:
            _session(handle, None).close()
            seen["no credentials"] = "opened"
        except TransportError as exc:
            seen["no credentials"] = exc
        try:
            _session(handle, OPERATOR, certificate=False).close()
            seen["no certificate"] = "opened"
        except TransportError as exc:
            seen["no certificate"] = exc
        robot3 = _session(handle, robot_user(3))
        try:
            robot3.query(keys.fault(team), FaultCommand(action="inject", robot=1,
                                                        fault={"kind": "stop"}), timeout=1.0)
            seen["robot injects"] = "answered"
        except (QueryTimeoutError, TransportError) as exc:
            seen["robot injects"] = exc
        finally:
            robot3.close()
        forger = _session(handle, robot_user(2))
        n = len(ids)

        def flood() -> None:
            k, sent = 0, 0
            try:
                while not stop.is_set():
                    # Robot 2's credentials, robot 4's name: a y_hat far from the truth for
                    # every step, an input that would drive robot 4 away, a measurement.
                    forger.publish(keys.yhat(team, 4), YHat(
                        sender=4, seq=k, stamp=k * sc.dt, step=k, members=ids,
                        y_hat=np.full((n, dim), 50.0)))
                    forger.publish(keys.input_(team, 4), Input(
                        sender=4, seq=k, stamp=k * sc.dt, step=k, u=np.full(dim, 5.0)))
                    forger.publish(keys.meas(team, 1), Measurement(
                        seq=k, stamp=k * sc.dt, step=k, robot=1, x_m=np.full(dim, 9.0)))
                    k, sent = (k + 1) % 1000, sent + 3
                    stop.wait(0.002)
            finally:
                seen["forged"] = sent
                forger.close()

        t = threading.Thread(target=flood, daemon=True)
        t.start()
        threads.append(t)

    try:
        res = run_distributed(sc, table, mode=Mode.LOCKSTEP, seed=sc.seed, port=free_port(),
                              workdir=tmp_path, secure=True, tls=True, before_start=intrude,
                              timeout=150.0)
    finally:
        stop.set()
        for t in threads:
            t.join(10)
    assert isinstance(seen["no credentials"], TransportError), seen
    assert isinstance(seen["no certificate"], TransportError), seen
    assert str(seen["endpoint"]).startswith("tls/127.0.0.1:"), seen
    assert isinstance(seen["robot injects"], QueryTimeoutError | TransportError), seen
    assert isinstance(seen["forged"], int) and seen["forged"] > 100, seen
    assert [(d.by, d.robot, d.t) for d in res.isolations] == [
        (d.by, d.robot, d.t) for d in ref.isolations]
    assert res.final_members == ref.final_members
    np.testing.assert_array_equal(res.x, ref.x)
    assert isinstance(seen["users"], list) and OPERATOR in seen["users"], seen
    assert not list(tmp_path.glob("*.creds")), "the credentials outlived the team"
