"""Recordings of in-process runs: round trip, MCAP's own reader, replay, figures, report."""

from __future__ import annotations

import base64
import html.parser
import io
import itertools
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fdir.agents.brain import Brain
from fdir.cli.commands import app
from fdir.cli.engine.inprocess import InProcessRun, Recorder
from fdir.cli.engine.trace import RobotTrace, RunTrace, est_every
from fdir.cli.record import schema as sch
from fdir.cli.record.recording import (
    ARRAYS,
    ARRAYS_NPZ,
    pack_arrays,
    read_channels,
    read_mcap,
    unpack_arrays,
)
from fdir.cli.record.replay import replay
from fdir.cli.scenario.model import load_scenario
from fdir.cli.study.calibrate import resolve_thresholds
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from typer.testing import CliRunner

from tests._layout import THREE_D_SCHEMAS, check_value, layout_refs, load_layout
from tests._short import short_experiment, short_sim

runner = CliRunner()


def _run(args: list[str]) -> str:
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.stdout + res.stderr
    return res.stdout


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict[str, Any]]]:
    """Both short paper scenarios, run in-process with --record; their printed summaries."""
    d = tmp_path_factory.mktemp("rec")
    out = {}
    for name, path in [("experiment", short_experiment(d)), ("sim", short_sim(d))]:
        mcap = d / f"{name}.mcap"
        printed = json.loads(_run(["run", str(path), "--record", str(mcap), "--json"]))
        out[name] = (mcap, printed)
    return out


@pytest.mark.parametrize("name", ["experiment", "sim"])
def test_score_equals_the_printed_summary(
        recorded: dict[str, tuple[Path, dict[str, Any]]], name: str) -> None:
    mcap, printed = recorded[name]
    assert json.loads(_run(["score", str(mcap), "--json"])) == printed


def test_the_experiment_recording_holds_the_isolation_and_resize(
        recorded: dict[str, tuple[Path, dict[str, Any]]]) -> None:
    mcap, printed = recorded["experiment"]
    # The short experiment does what the paper's does: every other robot isolates robot 5,
    # the team resizes; so the recording (and its figures) have something to show.
    assert {d["by"] for d in printed["isolations"] if d["robot"] == 5} == {1, 2, 3, 4}
    assert {r["robot"] for r in printed["resizes"] if r["removed"] == 5} == {1, 2, 3, 4}
    rec = read_mcap(mcap)
    assert [(d.by, d.robot) for d in rec.isolations] == [
        (d["by"], d["robot"]) for d in printed["isolations"]]
    events = read_channels(mcap, [sch.T_EVENTS])[sch.T_EVENTS]
    kinds = list(events.fields["kind"])
    assert kinds.count("isolate") == len(printed["isolations"])
    assert kinds.count("resize") == len(printed["resizes"])


def test_mcaps_own_reader_reads_every_message_with_its_schema(
        recorded: dict[str, tuple[Path, dict[str, Any]]]) -> None:
    mcap, printed = recorded["experiment"]
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        seen: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            assert channel.message_encoding == "json"
            assert json.loads(schema.data)["type"] == "object"
            json.loads(message.data)
            seen[channel.id] = seen.get(channel.id, 0) + 1
    assert seen == dict(counts)
    topics = {c.topic for c in summary.channels.values()}
    for i in printed["robots"]:
        assert {sch.t_residuals(i), sch.t_state(i), sch.t_estimate(i)} <= topics
    assert {sch.T_SCENE, sch.T_POSES, sch.T_DESIRED, sch.T_EVENTS,
            sch.T_FAULTS, sch.T_NETWORK, sch.T_LINKS} <= topics
    assert [a.name for a in summary.attachment_indexes] == [ARRAYS]
    names = {s.name for s in summary.schemas.values()}
    assert {"foxglove.SceneUpdate", "foxglove.PosesInFrame"} <= names


@pytest.mark.parametrize("name", ["experiment", "sim"])
def test_the_foxglove_layout_reads_channels_the_recording_has(
        recorded: dict[str, tuple[Path, dict[str, Any]]], name: str) -> None:
    """Every topic a panel of the shipped layout uses is a channel of the recording, with the
    schema that panel draws (3D: foxglove.SceneUpdate / PosesInFrame); every Plot and State
    Transitions path is a field of that channel's schema, and a message mid-run gives it a
    value of the kind the panel draws (a number; a scalar). The layout is `fdir layout
    FILE.mcap`'s (for the recording's team); the shipped one is the paper experiment's. The
    live server: see tests/test_record_foxglove.py."""
    mcap, _printed = recorded[name]
    assert _run(["layout", "paper_experiment"]) == json.dumps(load_layout(), indent=1) + "\n"
    refs = layout_refs(json.loads(_run(["layout", str(mcap)])))
    assert {r.panel.split("!")[0] for r in refs} == {"3D", "Plot", "StateTransitions",
                                                    "RawMessages"}
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in channels.values()}
        msgs: dict[str, list[dict[str, Any]]] = {}
        for _s, ch, m in reader.iter_messages(topics=sorted({r.topic for r in refs})):
            msgs.setdefault(ch.topic, []).append(json.loads(m.data))
    for ref in refs:
        assert ref.topic in channels, ref
        if ref.panel.startswith("3D"):
            assert schemas[ref.topic].name in THREE_D_SCHEMAS, ref
        assert msgs.get(ref.topic), f"{ref.topic}: no message"
        mid = msgs[ref.topic][len(msgs[ref.topic]) // 2]
        check_value(ref, json.loads(schemas[ref.topic].data), mid)


def test_replay_of_an_inprocess_run_reproduces_it(
        recorded: dict[str, tuple[Path, dict[str, Any]]]) -> None:
    mcap, _printed = recorded["experiment"]
    res = replay(read_mcap(mcap))
    assert res.reproduced, (res.first_u_mismatch, res.isolations_match, res.resizes_match)
    out = json.loads(_run(["replay", str(mcap), "--json"]))
    assert out["reproduced"] and out["inputs_match"]


def test_a_changed_recording_does_not_replay(
        recorded: dict[str, tuple[Path, dict[str, Any]]]) -> None:
    mcap, _printed = recorded["experiment"]
    rec = read_mcap(mcap)
    rec.robots[2].x_m[500:] += 1e-9  # one robot's measurements, slightly off
    res = replay(rec)
    # x_m(k) enters u through the estimate y_hat(k + 1): the first input off is step 501.
    assert not res.reproduced and res.first_u_mismatch == {2: 501}


def test_not_a_recording(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    res = runner.invoke(app, ["score", str(bad)])
    assert res.exit_code == 1 and "not a readable MCAP file" in " ".join(res.stderr.split())


EXPECTED_FIGURES = {
    "experiment": {"paths.png", "task_errors.png", "residuals_faulty_robot5.png",
                   "residuals_healthy_robot3.png"},
    "sim": {"paths.png", "phi.png", "task_errors.png", "residuals_faulty_robot1.png",
            "residuals_healthy_robot3.png"},
}


@pytest.mark.parametrize("name", ["experiment", "sim"])
def test_plot_writes_every_figure(recorded: dict[str, tuple[Path, dict[str, Any]]],
                                  name: str, tmp_path: Path) -> None:
    mcap, _ = recorded[name]
    out = _run(["plot", str(mcap), "--out", str(tmp_path)])
    made = {Path(line).name for line in out.split()}
    assert made == EXPECTED_FIGURES[name]
    for f in made:
        data = (tmp_path / f).read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 10_000


class _Checker(html.parser.HTMLParser):
    """Tags must nest and close (void elements aside); collects every URL-bearing attribute."""

    VOID = frozenset({"meta", "img", "br", "hr", "link", "input"})

    def __init__(self) -> None:
        super().__init__()
        self.stack: list[str] = []
        self.urls: list[str] = []
        self.errors: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for k, v in attrs:
            if k in ("src", "href") and v is not None:
                self.urls.append(v)
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag: str) -> None:
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()


def test_report_text_and_html(recorded: dict[str, tuple[Path, dict[str, Any]]],
                              tmp_path: Path) -> None:
    mcap, _ = recorded["experiment"]
    text = _run(["report", str(mcap)])
    assert re.search(r"robot 5 \(5:stop@10\): first isolated [\d.]+ s after the fault", text)
    assert "team resized" in text
    page = tmp_path / "report.html"
    _run(["report", str(mcap), "--html", str(page)])
    doc = page.read_text(encoding="utf-8")
    assert doc.startswith("<!DOCTYPE html>")
    chk = _Checker()
    chk.feed(doc)
    chk.close()
    assert not chk.errors and not chk.stack, (chk.errors, chk.stack)
    rest = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", doc)
    assert "//" not in rest and "url(" not in rest  # nothing from outside the page
    assert len(chk.urls) == len(EXPECTED_FIGURES["experiment"])
    for url in chk.urls:
        assert url.startswith("data:image/png;base64,")
        png = base64.b64decode(url.split(",", 1)[1], validate=True)
        assert png.startswith(b"\x89PNG\r\n\x1a\n")


def test_a_process_part_keeps_each_isolations_cause() -> None:
    """A robot process's part (what `fdir up --record` and the distributed runs merge) keeps
    why it isolated whom: a silence or liveliness exclusion stays a communication fault."""
    import numpy as np
    from fdir.agents.brain import Isolation
    from fdir.cli.engine.trace import RobotTrace

    tr = RobotTrace(2, (1, 2, 3), 2, 4, 1)
    tr.start(np.zeros(2))
    tr.isolations = [Isolation(2, 3, 0.5, "silence"), Isolation(2, 1, 0.7, "residual"),
                     Isolation(2, 1, 0.9, "liveliness"), Isolation(2, 3, 1.1, "agreement")]
    back = RobotTrace.from_npz(tr.to_npz())
    assert back.isolations == tr.isolations


def test_the_inprocess_sink_keeps_what_every_brain_had(tmp_path: Path) -> None:
    """The in-process sink (team-wide rows, cut per robot at the end) against the robot
    processes' one (RobotTrace.step copies each brain's arrays, step by step), through a
    run whose members change: rows, layouts after the resize, x_hat, t_fault."""
    sc = load_scenario(short_experiment(tmp_path))
    thresholds = resolve_thresholds(sc)
    steps = round(sc.duration / sc.dt)
    sink = RunTrace(sc.ids, sc.dim, sc.dt, steps)
    copies = {i: RobotTrace(i, sc.ids, sc.dim, steps, est_every(sc.dt)) for i in sc.ids}
    count = itertools.count()

    def copy(_t: float, brains: dict[int, Brain]) -> None:
        k = next(count)
        for i, b in brains.items():  # the inbox steps as a robot process snapshots them
            copies[i].step(k, np.zeros(sc.dim), dict(run.exchange.used(i)), b,
                           np.zeros(sc.dim))

    run = InProcessRun(sc, thresholds, recorder=Recorder(copy), sink=sink)
    run.advance()
    res = run.result()
    assert res.resizes  # the members change
    for i in sc.ids:
        got, want = sink.robots[i].trimmed(), copies[i].trimmed()
        assert got.count == want.count == steps
        for name in ("residual", "phi_hat", "x_hat", "used"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), name)
        assert got.t_fault == want.t_fault
        assert (got.used[steps // 2] >= 0).sum() == 2  # both ring neighbours' estimates
    assert any(tr.t_fault is not None for tr in sink.robots.values())


def test_packed_arrays_read_back_exactly() -> None:
    """The attachment's container: every dtype and shape back as it was (the inbox steps
    are stored as int32, read as int64), NaN kept; a damaged one is refused."""
    arrays = {
        "f": np.array([[1.5, np.nan], [-0.0, 1e-300]]),
        "steps": np.array([[-1, 7], [2**31 - 1, -(2**31)]], dtype=np.int64),
        "big": np.array([2**40, -1], dtype=np.int64),  # does not fit int32: stored as is
        "empty": np.empty((0, 3)),
        "one": np.array([3], dtype=np.int64),
        "odd": np.arange(3, dtype=np.int32),  # 12 bytes: the next array stays aligned
        "after": np.array([0.25, 0.5]),
    }
    buf = pack_arrays(arrays)
    assert len(buf) % 8 == 0
    back = unpack_arrays(bytes(buf))
    assert list(back) == list(arrays)
    for name, a in arrays.items():
        assert back[name].dtype == a.dtype and back[name].shape == a.shape, name
        np.testing.assert_array_equal(back[name], a, name)
        assert back[name].flags.writeable
    hlen = int.from_bytes(buf[:8], "little")
    head = json.loads(bytes(buf[8:8 + hlen]))
    head["arrays"][0][2] = [-1, 2]  # a shape that numpy would take as "whatever is left"
    negative = json.dumps(head, separators=(",", ":")).encode().ljust(hlen)
    for damaged in (bytes(buf[:4]), bytes(buf[:-8]), b"\xff" * 8 + bytes(buf[8:]),
                    bytes(buf[:8]) + negative + bytes(buf[8 + hlen:])):
        with pytest.raises(ValueError):
            unpack_arrays(damaged)


def test_a_format_1_recording_still_reads(
        recorded: dict[str, tuple[Path, dict[str, Any]]], tmp_path: Path) -> None:
    """A recording made before the packed attachment (format 1: the arrays as a .npz,
    int64 inbox steps) reads back to the same arrays, scores and replays."""
    mcap, printed = recorded["experiment"]
    old = tmp_path / "format1.mcap"
    with open(mcap, "rb") as f, open(old, "wb") as g:
        reader = make_reader(f)
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile="fdir", library="fdir")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                       schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id])
            w.add_message(channels[channel.id], message.log_time, message.data,
                          message.publish_time, message.sequence)
        for att in reader.iter_attachments():
            arrays = {k: v.astype(np.int64) if v.dtype.kind == "i" else v
                      for k, v in unpack_arrays(att.data).items()}
            buf = io.BytesIO()
            np.savez(buf, allow_pickle=False, **arrays)
            w.add_attachment(att.create_time, att.log_time, ARRAYS_NPZ, "application/x-npz",
                             buf.getvalue())
        for m in reader.iter_metadata():
            meta = json.loads(m.metadata["run"])
            meta["format"] = 1
            w.add_metadata(m.name, {"run": json.dumps(meta)})
        w.finish()  # type: ignore[no-untyped-call]
    new_rec, old_rec = read_mcap(mcap), read_mcap(old)
    np.testing.assert_array_equal(old_rec.x, new_rec.x)
    np.testing.assert_array_equal(old_rec.phi, new_rec.phi)
    for i, tr in new_rec.robots.items():
        for name in ("x_m0", "x_m", "u", "phi_hat", "residual", "used", "x_hat"):
            a, b = getattr(old_rec.robots[i], name), getattr(tr, name)
            assert a.dtype == b.dtype, name
            np.testing.assert_array_equal(a, b, name)
    assert json.loads(_run(["score", str(old), "--json"])) == printed
