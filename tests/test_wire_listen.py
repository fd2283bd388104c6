"""docs/examples/listen.py (zenoh + msgpack, nothing of fdir) reads every kind fdir encodes,
and docs/wire.md lists every kind's fields in their wire order."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest
from fdir.netem import keys
from fdir.netem.wire import FIELDS, KINDS, Limits, Message, encode
from fdir.netem.wire.codec import _ARRAYS
from fdir.netem.zconfig import Mode, ZenohSettings, free_port, loopback
from fdir.netem.zenoh_transport import ZenohTransport

from tests._wire import every_kind, plain

ROOT = Path(__file__).resolve().parent.parent
LISTEN = ROOT / "docs" / "examples" / "listen.py"
DOC = ROOT / "docs" / "wire.md"


@pytest.fixture(scope="module")
def listen() -> ModuleType:
    spec = importlib.util.spec_from_file_location("listen", LISTEN)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_it_imports_nothing_of_fdir() -> None:
    tree = LISTEN.read_text()
    assert not re.search(r"^\s*(from|import)\s+fdir\b", tree, re.MULTILINE)


def test_it_knows_every_kind_and_field(listen: ModuleType) -> None:
    assert {k: (cls.__name__, FIELDS[cls]) for k, cls in KINDS.items()} == listen.KINDS
    assert set().union(*_ARRAYS.values()) == listen.ARRAYS
    assert {k: cls.APPENDED for k, cls in KINDS.items() if cls.APPENDED} == listen.APPENDED


@pytest.mark.parametrize(("key", "msg"), every_kind(), ids=lambda v: type(v).__name__
                         if not isinstance(v, str | None) else "")
def test_it_decodes_every_kind(listen: ModuleType, key: str | None, msg: Message) -> None:
    got = listen.decode(encode(msg))
    assert got == plain(msg) and got["type"] == type(msg).__name__


def test_it_reads_a_yhat_without_team_info(listen: ModuleType) -> None:
    import msgpack

    _, y = every_kind()[0]
    short = msgpack.packb(msgpack.unpackb(encode(y))[:8])
    assert listen.decode(short) == {**plain(y), "verdicts": [], "heard": [], "links": []}


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x93\x01\x02", b"\x95\x02\x01\x02\x00\x00",
                                     b"\x95\x01\x63\x00\x00\x00", b"\x96\x01\x03\x03\x07\x00\x07"])
def test_what_it_cannot_read_is_a_value_error(listen: ModuleType, payload: bytes) -> None:
    """Not msgpack, not a message, another version, an unknown kind, too few fields."""
    with pytest.raises(ValueError):
        listen.decode(payload)


def _doc_fields() -> dict[str, list[str]]:
    """Per ``### Name (kind K)`` section of docs/wire.md, the field column of its table."""
    out: dict[str, list[str]] = {}
    name = None
    for row in DOC.read_text().splitlines():
        head = re.match(r"^### (\w+) \(kind (\d+)\)", row)
        if head:
            name = head.group(1)
            out[name] = []
            continue
        cell = re.match(r"^\| (\d+) \| `(\w+)` \|", row)
        if name is not None and cell:
            out[name].append(cell.group(2))
        elif row.startswith("#"):
            name = None
    return out


def test_the_doc_lists_every_field_in_wire_order() -> None:
    header = ["sender", "seq", "stamp"]  # (version and kind: the same in every kind)
    assert _doc_fields() == {cls.__name__: [*header, *FIELDS[cls]] for cls in KINDS.values()}


@pytest.mark.multiprocess
@pytest.mark.timeout(60)
def test_it_decodes_a_live_session(listen: ModuleType) -> None:
    """The script, as a process, subscribed through a router: one message of each kind a
    team publishes, printed back as JSON."""
    port = free_port()
    published = [(k, m) for k, m in every_kind("live") if k is not None
                 and keys.parse(k) is not None and "/proc/" not in k and "/fault" not in k]
    with ZenohTransport.open(ZenohSettings(mode=Mode.ROUTER, listen=(loopback(port),)),
                             limits=Limits(5, 2)) as router:
        child = subprocess.Popen(
            [sys.executable, str(LISTEN), "--connect", loopback(port), "--team", "live",
             "--json", "--count", str(len(published))],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            for key, _ in published:  # readiness: its subscription has reached us
                assert router.wait_matching(key, timeout=30), key
            for key, msg in published:
                router.publish(key, msg)
            out, err = child.communicate(timeout=30)
        finally:
            if child.poll() is None:
                child.kill()
            child.wait(timeout=10)
    assert child.returncode == 0, err
    got = [json.loads(line) for line in out.splitlines()]
    want = [{"key": k, **plain(m)} for k, m in published]
    assert sorted(got, key=json.dumps) == sorted(want, key=json.dumps)  # (keys: no order)
