"""Multi-process: a Foxglove WebSocket client subscribes to `fdir up --foxglove` and receives
the robots' poses and residuals, and every channel the shipped layout's panels use, with the
fields they draw; the same session, recorded with `--record`, replays.

Readiness is the line `fdir up` prints once the server listens; the client then waits for
the server's advertisements and for a message on each subscribed channel (never a sleep).
Every process is reaped (the team's state file names them) even when the test fails.
"""

from __future__ import annotations

import asyncio
import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import websockets
from fdir.cli.record import schema as sch
from fdir.cli.record.recording import read_mcap
from fdir.cli.record.replay import replay

from tests._layout import THREE_D_SCHEMAS, check_value, layout_refs, load_layout
from tests.test_team_cli import TeamEnv, _kill_everything, team_env  # noqa: F401

SDK_SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk's server; the older ws-protocol's was
OLD_SUBPROTOCOL = "foxglove.websocket.v1"  # this one, which it no longer accepts


def _wait_line(p: subprocess.Popen[bytes], needle: bytes, timeout: float) -> bytes:
    assert p.stderr is not None
    fd = p.stderr.fileno()
    buf = b""
    deadline = time.monotonic() + timeout
    while needle not in buf:
        left = deadline - time.monotonic()
        if left <= 0 or p.poll() is not None:
            raise AssertionError(f"no {needle!r} from fdir up: {buf.decode(errors='replace')}")
        ready, _, _ = select.select([fd], [], [], left)
        if ready:
            chunk = os.read(fd, 65536)
            if not chunk:
                raise AssertionError(f"fdir up closed stderr: {buf.decode(errors='replace')}")
            buf += chunk
    return buf


async def _client(port: int, want: list[str], timeout: float
                  ) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """The first message on each of ``want``, and every channel the server advertised."""
    got: dict[str, dict[str, Any]] = {}
    # As current viewers do (the Foxglove app; Lichtblick since 1.22.0): the SDK's
    # subprotocol only.
    async with websockets.connect(
        f"ws://127.0.0.1:{port}", subprotocols=[websockets.Subprotocol(SDK_SUBPROTOCOL)],
        open_timeout=timeout,
    ) as ws:
        assert ws.subprotocol == SDK_SUBPROTOCOL
        channels: dict[str, dict[str, Any]] = {}
        by_sub: dict[int, str] = {}
        subscribed = False
        async with asyncio.timeout(timeout):
            while len(got) < len(want):
                raw = await ws.recv()
                if isinstance(raw, str):
                    op = json.loads(raw)
                    if op.get("op") == "advertise":
                        for ch in op["channels"]:
                            channels[ch["topic"]] = ch
                    if not subscribed and all(t in channels for t in want):
                        subs = [{"id": n + 1, "channelId": channels[t]["id"]}
                                for n, t in enumerate(want)]
                        by_sub = {s["id"]: t for s, t in zip(subs, want, strict=True)}
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        subscribed = True
                elif raw[0] == 1:  # MessageData: opcode, subscription id, log time, payload
                    sub_id, _log_time = struct.unpack_from("<IQ", raw, 1)
                    topic = by_sub.get(sub_id)
                    if topic is not None:
                        got.setdefault(topic, json.loads(raw[13:]) | {
                            "_schema": channels[topic]["schemaName"]})
    return got, channels


@pytest.mark.timeout(30)
@pytest.mark.parametrize("offered", [[OLD_SUBPROTOCOL], []])
def test_a_client_without_the_sdk_subprotocol_gets_http_400(offered: list[str]) -> None:
    """What an older viewer (Lichtblick before 1.22.0, any client of the old ws-protocol)
    sees when it offers only ``foxglove.websocket.v1``, or nothing: the server refuses the
    WebSocket handshake with HTTP 400 and says why; a client offering the SDK's subprotocol
    is served. The server alone, in this process (no team)."""
    from fdir.cli.view.foxglove_live import FoxgloveSink

    sink = FoxgloveSink("fdir test", 0)

    async def connect(protocols: list[str]) -> str | None:
        async with websockets.connect(
            f"ws://127.0.0.1:{sink.port}", open_timeout=10,
            subprotocols=[websockets.Subprotocol(p) for p in protocols] or None,
        ) as ws:
            return ws.subprotocol

    try:
        with pytest.raises(websockets.InvalidStatus) as refused:
            asyncio.run(connect(offered))
        assert refused.value.response.status_code == 400
        assert b"sec-websocket-protocol" in bytes(refused.value.response.body or b"")
        assert asyncio.run(connect([SDK_SUBPROTOCOL])) == SDK_SUBPROTOCOL
    finally:
        sink.close()


@pytest.mark.multiprocess
@pytest.mark.timeout(180)
def test_foxglove_client_receives_poses_and_residuals(team_env: TeamEnv,  # noqa: F811
                                                      tmp_path: Path) -> None:
    session = tmp_path / "session.mcap"
    p = subprocess.Popen(
        [sys.executable, "-m", "fdir.cli", "up", "--port", str(team_env.port), "--team",
         team_env.team, "--foxglove", "0", "--record", str(session)],
        env=team_env.env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, start_new_session=True,
    )
    try:
        line = _wait_line(p, b"foxglove: serving on ws://127.0.0.1:", 90.0)
        port = int(line.split(b"ws://127.0.0.1:")[1].split()[0])
        # The layout's topics (tests/_layout.py), the shipped one: the team is the paper's.
        refs = layout_refs(load_layout())
        want = sorted({r.topic for r in refs if "/robot/" not in r.topic or "/robot/1/" in r.topic}
                      | {sch.T_POSES, sch.t_residuals(1), sch.T_SCENE})
        want = [t for t in want if t != sch.T_EVENTS]  # events come only with an isolation
        got, channels = asyncio.run(_client(port, want, 60.0))
        for ref in refs:  # every panel's topic is served, with its schema; robot 1's paths
            assert ref.topic in channels, ref
            if ref.panel.startswith("3D"):
                assert channels[ref.topic]["schemaName"] in THREE_D_SCHEMAS, ref
            if ref.topic in got:
                check_value(ref, json.loads(channels[ref.topic]["schema"]), got[ref.topic])
        poses = got[sch.T_POSES]
        assert poses["_schema"] == "foxglove.PosesInFrame"
        assert len(poses["poses"]) == 5
        assert {"x", "y", "z"} <= set(poses["poses"][0]["position"])
        res = got[sch.t_residuals(1)]
        assert res["_schema"] == "fdir.Residuals"
        assert res["robots"] == [1, 2, 3, 4, 5]
        assert all(v is not None and v >= 0 for v in res["norm"])
        assert all(v is not None and v > 0 for v in res["threshold"])
        assert got[sch.T_SCENE]["_schema"] == "foxglove.SceneUpdate"
        os.killpg(p.pid, signal.SIGINT)  # Ctrl-C: the team stops, the session is written
        p.wait(timeout=60)
        rec = read_mcap(session)
        assert rec.complete, rec.notes
        assert sorted(rec.robots) == [1, 2, 3, 4, 5] and rec.steps > 0
        again = replay(rec)
        assert again.reproduced, (again.first_u_mismatch, again.isolations, rec.isolations)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)  # fdir up stops its team in order on Ctrl-C
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        _kill_everything(team_env.state_dir)
        assert p.stderr is not None
        p.stderr.close()
