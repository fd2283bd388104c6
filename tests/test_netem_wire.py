"""The codec: round trips, each hand decoder == the schema, and a flood of malformed payloads."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from fdir.netem import keys
from fdir.netem.errors import WireError
from fdir.netem.transport import MemoryBus
from fdir.netem.wire import (
    DECODERS,
    REASONS,
    FaultAck,
    FaultCommand,
    Input,
    Limits,
    Measurement,
    Message,
    NetCommand,
    Status,
    Truth,
    YHat,
    check_key,
    decode,
    encode,
    trusted_yhat,
)
from fdir.netem.wire.base import wire_array
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from tests._wire import by_schema, outcome

LIM = Limits(max_robot=5, dim=2)
T = "w"


def _y(sender: int = 2, members: tuple[int, ...] = (1, 2, 3, 4, 5), seq: int = 7) -> YHat:
    y = np.arange(2.0 * len(members)).reshape(len(members), 2)
    return YHat(sender=sender, seq=seq, stamp=0.25, step=25, members=members, y_hat=y)


def _y_team() -> YHat:
    """A YHat carrying verdicts (agreement; with who saw a communication fault), heartbeats
    (silence) and links (healing)."""
    y = np.arange(8.0).reshape(4, 2)
    return YHat(sender=2, seq=9, stamp=41.0, step=4100, members=(1, 2, 3, 4), y_hat=y,
                verdicts=((3, (1, 2), (2,)), (5, (2, 3, 4), ())),
                heard=(40.9, 41.0, 40.95, 40.8),
                links=(1, 3))


SAMPLES: list[tuple[str, Message]] = [
    (keys.yhat(T, 2), _y()),
    (keys.meas(T, 4), Measurement(seq=3, stamp=0.1, step=10, robot=4, x_m=[0.5, -1.0])),
    (keys.input_(T, 3), Input(sender=3, seq=1, stamp=0.1, step=10, u=[0.1, 0.2])),
    (keys.truth(T), Truth(step=1, ids=(1, 2, 3), x=np.ones((3, 2)), phi=np.zeros((3, 2)))),
    (keys.fault(T), FaultCommand(action="inject", robot=5, fault={"kind": "stop", "t_start":
                                                                   60.0, "value": [1.0, 2.0]})),
    (keys.fault(T), FaultAck(ok=False, message="no such robot")),
    (keys.net_cmd(T), NetCommand.from_spec("1>2:loss=5%,delay=20ms")),
    (keys.status(T, 1), Status(sender=1, robot=1, step=3, members=(1, 2, 3), isolated=(3,),
                               ratio=[0.1, 0.2, 1.5], counters={"rejected": 0, "mode": "rt"})),
    (keys.yhat(T, 2), _y_team()),
]


@pytest.mark.parametrize(("key", "msg"), SAMPLES, ids=[type(m).__name__ for _, m in SAMPLES])
def test_round_trip_and_the_schema_agree(key: str, msg: Message) -> None:
    data = encode(msg)
    back = decode(data, key, LIM)
    assert back == msg and type(back) is type(msg)
    assert by_schema(msgpack.unpackb(data), LIM) == back
    # A decoded array is read-only: the message is frozen all the way down.
    for v in back.__dict__.values():
        if isinstance(v, np.ndarray):
            assert not v.flags.writeable


@pytest.mark.parametrize(
    ("index", "value"),
    [
        (8, [[3, [2, 1], []]]),  # confirmers not sorted
        (8, [[5, [1], []], [3, [1], []]]),  # verdicts not sorted by robot
        (8, [[9, [1], []]]),  # robot out of range
        (8, [3]),  # not [robot, [ids], [comm ids]]
        (8, [[3, [1]]]),  # no comm ids
        (8, [[3, [1, 2], [4]]]),  # comm ids not among the confirmers
        (8, [[3, [1, 2], [2, 1]]]),  # comm ids not sorted
        (9, [1.0, 2.0]),  # one heartbeat per member
        (9, [1.0, 2.0, float("nan"), 4.0]),
        (10, [2, 3]),  # links name the sender
        (10, [3, 1]),
    ],
)
def test_bad_team_info_is_rejected(index: int, value: object) -> None:
    o = msgpack.unpackb(encode(_y_team()))
    o[index] = value
    with pytest.raises(WireError):
        decode(msgpack.packb(o), keys.yhat(T, 2), LIM)


def _f8(*values: float) -> bytes:
    return np.array(values, dtype="<f8").tobytes()


# One fault each, on the arrays robots 2 (YHat, with heartbeats and links), the plant
# (Measurement, Measurements) and robot 3 (Input) send: (kind, item, value, reason).
_TICK = {
    1: [1, 1, 2, 7, 0.25, 25, [1, 2, 3, 4, 5], [[5, 2], _f8(*range(10))], [],
        [0.25, 0.24, 0.25, 0.2, 0.25], [1, 3]],
    2: [1, 2, 0, 3, 0.1, 10, 4, [[2], _f8(0.5, -1.0)]],
    13: [1, 13, 0, 3, 0.03, 3, [1, 2, 5], [[3, 2], _f8(*range(6))]],
    3: [1, 3, 3, 1, 0.1, 10, [[2], _f8(0.1, 0.2)]],
}
_FAULTS = [
    (1, 2, "2", "bad_field"), (1, 2, True, "bad_field"), (1, 2, 70000, "bad_field"),
    (1, 2, 0, "id_out_of_range"), (1, 2, 9, "id_out_of_range"),
    (1, 3, -1, "bad_field"), (1, 3, 2**63, "bad_field"), (1, 3, 0.5, "bad_field"),
    (1, 4, math.nan, "not_finite"), (1, 4, -math.inf, "not_finite"), (1, 4, "0", "bad_field"),
    (1, 4, None, "bad_field"), (1, 5, -1, "bad_field"), (1, 5, 2**63, "bad_field"),
    (1, 6, [], "bad_field"), (1, 6, (1, 2), "size_mismatch"), (1, 6, "12345", "bad_field"),
    (1, 6, [1, 2.0, 3, 4, 5], "bad_field"), (1, 6, [2, 1, 3, 4, 5], "id_out_of_range"),
    (1, 6, [1, 3, 4, 5, 6], "id_out_of_range"), (1, 6, [1, 3, 4, 5], "sender_mismatch"),
    (1, 7, [[5, 3], _f8(*range(15))], "size_mismatch"),
    (1, 7, [[4, 2], _f8(*range(8))], "size_mismatch"),
    (1, 7, [[10], _f8(*range(10))], "size_mismatch"),
    (1, 7, [[5, 2], _f8(*range(9))], "size_mismatch"),
    (1, 7, [[5, 2, 1], _f8(*range(10))], "bad_field"),
    (1, 7, [[5, -2], b""], "bad_field"), (1, 7, [[5, 2.0], _f8(*range(10))], "bad_field"),
    (1, 7, [[5, 2], list(range(10))], "bad_field"), (1, 7, [[5, 2]], "bad_field"),
    (1, 7, [[5, 2], _f8(*range(9), math.inf)], "not_finite"),
    (1, 8, [[3, [1], [1]], [3, [2], []]], "bad_field"), (1, 8, {}, "bad_field"),
    (1, 9, [0.25] * 4, "size_mismatch"), (1, 9, [0.25, True, 0.25, 0.2, 0.25], "bad_field"),
    (1, 9, [0.25, math.inf, 0.25, 0.2, 0.25], "not_finite"), (1, 9, "abcde", "bad_field"),
    (1, 10, [2, 3], "bad_field"), (1, 10, [3, 1], "id_out_of_range"),
    (1, 10, [1, 6], "id_out_of_range"), (1, 10, {"a": 3}, "bad_field"),
    (2, 2, 1, "sender_mismatch"), (2, 2, 70000, "sender_mismatch"), (2, 2, -1, "sender_mismatch"),
    (13, 2, 2**64 - 1, "sender_mismatch"), (3, 2, 70000, "bad_field"), (3, 2, -1, "bad_field"),
    (3, 2, "3", "bad_field"), (2, 5, "10", "bad_field"), (2, 6, 0, "id_out_of_range"),
    (2, 6, 6, "id_out_of_range"), (2, 6, 4.0, "bad_field"),
    (2, 7, [[3], _f8(1, 2, 3)], "size_mismatch"), (2, 7, [[1, 2], _f8(1, 2)], "size_mismatch"),
    (2, 7, [[0], b""], "size_mismatch"), (2, 7, [[2], _f8(math.nan, 0)], "not_finite"),
    (13, 2, 1, "sender_mismatch"), (13, 6, [], "bad_field"), (13, 6, [2, 1, 5], "id_out_of_range"),
    (13, 6, [1, 2], "size_mismatch"), (13, 6, [1, 2, 7], "id_out_of_range"),
    (13, 7, [[3, 1], _f8(1, 2, 3)], "size_mismatch"), (13, 7, [[6], _f8(*range(6))], "size_mismatch"),
    (3, 2, 0, "id_out_of_range"), (3, 2, 6, "id_out_of_range"),
    (3, 6, [[3], _f8(1, 2, 3)], "size_mismatch"), (3, 6, [[2], _f8(0, math.inf)], "not_finite"),
]


@pytest.mark.parametrize(("kind", "item", "value", "reason"), _FAULTS)
def test_each_fault_of_the_tick_kinds_is_named(kind: int, item: int, value: Any,
                                               reason: str) -> None:
    """The hand decoders name a lone fault as the schema does (ids are 1..5, dim 2)."""
    o = list(_TICK[kind])
    assert not isinstance(outcome(DECODERS[kind], o, LIM), str)  # the base is valid
    o[item] = list(value) if isinstance(value, tuple) else value
    assert outcome(by_schema, o, LIM) == reason
    assert outcome(DECODERS[kind], o, LIM) == reason
    with pytest.raises(WireError) as info:
        decode(msgpack.packb(o), None, LIM)
    assert info.value.reason == reason


@pytest.mark.parametrize(("kind", "items"), [(1, 9), (1, 12), (2, 7), (2, 9), (13, 9), (3, 8)])
def test_a_tick_kind_of_another_length_is_refused(kind: int, items: int) -> None:
    o = (_TICK[kind] + [[]] * 3)[:items]
    assert outcome(DECODERS[kind], o, LIM) == outcome(by_schema, o, LIM) == "bad_field"


def test_a_yhat_without_team_info_is_read_as_one_with_none() -> None:
    """Eight items (the form before heartbeats, verdicts and links were added)."""
    got = DECODERS[1](_TICK[1][:8], LIM)
    assert isinstance(got, YHat) and (got.verdicts, got.heard, got.links) == ((), (), ())
    assert got == by_schema(_TICK[1][:8], LIM)


def test_heartbeats_sent_as_ints_are_floats() -> None:
    o = list(_TICK[1])
    o[9] = [1, 2, 3, 4, 5]
    got = DECODERS[1](o, LIM)
    assert isinstance(got, YHat) and got.heard == (1.0, 2.0, 3.0, 4.0, 5.0)
    assert all(type(h) is float for h in got.heard) and got == by_schema(o, LIM)


def _finite(data: bytes, count: int) -> bool:
    try:
        wire_array([[count], data], "a")
    except WireError as exc:
        assert exc.reason == "not_finite"
        return False
    return True


def test_an_array_is_finite_when_isfinite_says_so() -> None:
    """The arrays' finiteness (on the payload's bits up to 64 values, numpy beyond) against
    math.isfinite: every NaN and inf at the first, middle and last position, beside the
    extreme finite values."""
    special = [math.nan, -math.nan, math.inf, -math.inf]
    finite = [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308,
              -1.7976931348623157e308, 1.0, -2.5]
    raw_nans = [b"\x01\0\0\0\0\0\xf0\x7f", b"\xff" * 8, b"\0\0\0\0\0\0\xf8\xff"]
    rng = np.random.default_rng(7)
    for count in [*range(1, 66), 80, 200]:
        values = rng.choice(finite, size=count)
        assert all(map(math.isfinite, values))
        data = values.astype("<f8").tobytes()
        assert _finite(data, count)
        for at in {0, count // 2, count - 1}:
            for bad in special:
                v = values.copy()
                v[at] = bad
                assert not _finite(v.astype("<f8").tobytes(), count), (count, at, bad)
            for raw in raw_nans:
                b = bytearray(data)
                b[8 * at: 8 * at + 8] = raw
                assert not _finite(bytes(b), count), (count, at, raw)
        edge = bytearray(data)  # the largest exponent below inf's, every mantissa bit set
        edge[0:8] = b"\xff\xff\xff\xff\xff\xff\xef\x7f"
        assert _finite(bytes(edge), count)


def test_arrays_are_raw_little_endian_float64() -> None:
    o = msgpack.unpackb(encode(_y()))
    shape, data = o[7]
    assert shape == [5, 2] and data == np.arange(10.0).astype("<f8").tobytes()


@pytest.mark.parametrize(
    ("payload", "key", "reason"),
    [
        (b"", None, "truncated"),
        (encode(_y())[:-3], None, "truncated"),
        (encode(_y()) + b"\x00", None, "trailing_data"),
        (b"\xc1", None, "not_msgpack"),
        (msgpack.packb({"a": 1}), None, "not_message"),
        (msgpack.packb([2, 1, 2, 0, 0.0, 0, [2], [[1, 2], b"\0" * 16]]), None, "bad_version"),
        (msgpack.packb([1, 99, 2, 0, 0.0]), None, "unknown_kind"),
        (msgpack.packb([1, 1, 2, -1, 0.0, 0, [2], [[1, 2], b"\0" * 16]]), None, "bad_field"),
        (msgpack.packb([1, 1, 9, 0, 0.0, 0, [2, 9], [[2, 2], b"\0" * 32]]), None,
         "id_out_of_range"),
        (msgpack.packb([1, 1, 2, 0, 0.0, 0, [2, 1], [[2, 2], b"\0" * 32]]), None,
         "id_out_of_range"),
        (msgpack.packb([1, 1, 2, 0, 0.0, 0, [1, 2], [[2, 2], b"\0" * 24]]), None,
         "size_mismatch"),
        (msgpack.packb([1, 1, 2, 0, 0.0, 0, [1, 2], [[1, 2], b"\0" * 16]]), None,
         "size_mismatch"),
        (msgpack.packb([1, 1, 2, 0, 0.0, 0, [2], [[1, 3], b"\0" * 24]]), None, "size_mismatch"),
        (msgpack.packb([1, 1, 2, 0, math.nan, 0, [2], [[1, 2], b"\0" * 16]]), None,
         "not_finite"),
        (msgpack.packb([1, 1, 2, 0, 0.0, 0, [2], [[1, 2], np.array([1, np.inf]).tobytes()]]),
         None, "not_finite"),
        (encode(_y(sender=3, members=(1, 3))), keys.yhat(T, 2), "sender_mismatch"),
        (msgpack.packb([1, 1, 2, 0, 0.0, 0, [1, 3], [[2, 2], b"\0" * 32]]), None,
         "sender_mismatch"),
        (encode(SAMPLES[1][1]), keys.meas(T, 3), "sender_mismatch"),
        (encode(_y()), keys.input_(T, 2), "kind_mismatch"),
        (msgpack.packb([1, 7, 0, 0, 0.0, {"loss": 3.0}, None, False]), None, "bad_field"),
        (msgpack.packb([1, 8, 1, 0, 0.0, 0, 1, [1, 2], [], [[3], b"\0" * 24], {}, [], [], []]),
         None, "size_mismatch"),
        # (a Status from before it named the unreachable members: one item fewer)
        (msgpack.packb([1, 8, 1, 0, 0.0, 0, 1, [1, 2], [], [[3], b"\0" * 24], {}, [], []]), None,
         "size_mismatch"),
    ],
)
def test_each_reason(payload: bytes, key: str | None, reason: str) -> None:
    assert reason in REASONS
    with pytest.raises(WireError) as info:
        decode(payload, key, LIM)
    assert info.value.reason == reason


def _mutations() -> st.SearchStrategy[bytes]:
    good = [encode(m) for _, m in SAMPLES]
    header_junk = st.one_of(st.integers(-(2**63), 2**64 - 1), st.floats(),
                            st.booleans(), st.none(), st.text(max_size=4),
                            st.binary(max_size=16))
    raw = st.binary(max_size=200)
    truncated = st.tuples(st.sampled_from(good), st.integers(0, 200)).map(
        lambda t: t[0][: t[1] % max(len(t[0]), 1)])
    flipped = st.tuples(st.sampled_from(good), st.integers(0, 10_000), st.integers(0, 255)).map(
        lambda t: t[0][: t[1] % len(t[0])] + bytes([t[2]]) + t[0][t[1] % len(t[0]) + 1:])

    def replace_item(t: tuple[bytes, int, object]) -> bytes:
        o = msgpack.unpackb(t[0])
        o[t[1] % len(o)] = t[2]
        return bytes(msgpack.packb(o))

    replaced = st.tuples(st.sampled_from(good), st.integers(0, 20), header_junk).map(
        replace_item)
    nonfinite = st.tuples(st.integers(1, 5), st.sampled_from([math.nan, math.inf, -math.inf]),
                          st.integers(0, 9)).map(
        lambda t: bytes(msgpack.packb([1, 1, t[0], 0, 0.0, 0, [1, 2, 3, 4, 5],
                                       [[5, 2], np.where(np.arange(10) == t[2], t[1],
                                                         0.0).tobytes()]])))
    wrong_sizes = st.tuples(st.lists(st.integers(-3, 9), max_size=6), st.integers(0, 4),
                            st.integers(0, 80)).map(
        lambda t: bytes(msgpack.packb([1, 1, 2, 0, 0.0, 0, t[0], [[len(t[0]), t[1]],
                                                                   b"\0" * t[2]]])))
    return st.one_of(raw, truncated, flipped, replaced, nonfinite, wrong_sizes)


_KEYS = [keys.yhat(T, 2), keys.yhat(T, 3), keys.meas(T, 4), keys.input_(T, 3),
         keys.truth(T), keys.net_cmd(T), keys.status(T, 1), "fdir/w/robot/2/other"]


def _with_verdicts(verdicts: list[Any]) -> bytes:
    """_y_team()'s payload with its verdicts (item 8) replaced."""
    o = msgpack.unpackb(encode(_y_team()))
    o[8] = verdicts
    return bytes(msgpack.packb(o))


# 7000 examples and the two below reach every line and branch of fdir.netem (wire.py, its
# fast and pydantic paths, units.py, transport) that 10_000 examples alone reached, and every
# rejection reason (measured with coverage.py, derandomized as here); 10_000 alone took 16 s.
@settings(max_examples=7000, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(payload=_mutations(), key=st.sampled_from(_KEYS))
@example(payload=encode(_y_team()), key=keys.yhat(T, 2))  # verdicts through the fast path
@example(payload=_with_verdicts([[0, [], []]]), key=keys.yhat(T, 2))  # verdict robot 0: refused
def test_malformed_payloads_never_escape(payload: bytes, key: str) -> None:
    """Decoder: WireError or a valid message, nothing else. Receiving path: the same
    payload injected on the bus is either delivered (valid) or counted, never raised."""
    try:
        msg: Message | None = decode(payload, key, LIM)
    except WireError as exc:
        assert exc.reason in REASONS
        msg = None
    bus = MemoryBus()
    rx = bus.transport(wire=True, limits=LIM)
    got: list[Message] = []
    rx.subscribe("fdir/**", lambda _k, m: got.append(m))
    bus.transport().inject(key, payload)
    if msg is None:
        assert got == [] and sum(rx.rejected().values()) == 1
    else:
        assert got == [msg] and rx.rejected() == {}
        assert decode(encode(msg), key, LIM) == msg


def _hot_arrays() -> st.SearchStrategy[list[Any]]:
    """Unpacked YHat / Measurement / Input arrays with one to three items replaced by values
    near the edges of what is valid (ids, sizes, finiteness, types)."""
    good = [msgpack.unpackb(encode(m)) for _, m in SAMPLES[:3]]
    good += [msgpack.unpackb(encode(_y(sender=s, members=m))) for s, m in
             [(2, (2,)), (1, (1, 3)), (5, (1, 2, 3, 4, 5))]]
    # With team info: verdicts (one with an empty id list), heartbeats and links.
    team = _y_team()
    good += [msgpack.unpackb(encode(team)),
             msgpack.unpackb(encode(team.model_copy(
                 update={"verdicts": ((1, (), ()), (4, (2,), (2,)))})))]

    def array(t: tuple[list[int], float]) -> list[Any]:
        shape, value = t
        return [shape, np.full(max(math.prod(shape), 0), value).tobytes()]

    arrays = st.tuples(st.lists(st.integers(-1, 6), max_size=3),
                       st.sampled_from([0.5, -1e300, math.nan, math.inf])).map(array)
    # Verdict lists near validity: robots unsorted or out of range, id lists likewise, comm
    # ids outside the confirmers, entries of the wrong length or type.
    ids = st.lists(st.integers(-1, 7), max_size=4)
    verdict = st.one_of(
        st.tuples(st.integers(-1, 7), ids, ids).map(list),
        st.tuples(st.integers(1, 5), st.lists(st.integers(1, 5), max_size=4, unique=True)
                  .map(sorted)).map(lambda t: [t[0], t[1], t[1][: len(t[1]) // 2]]),
        st.tuples(st.integers(-1, 7), ids).map(list),
        st.lists(st.one_of(st.integers(0, 6), st.booleans(), st.none()), max_size=3))
    verdicts = st.lists(verdict, max_size=3)
    junk = st.one_of(st.integers(-2, 7), st.integers(-(2**63), 2**64 - 1),
                     st.floats(), st.booleans(), st.none(), st.binary(max_size=24),
                     st.lists(st.integers(-1, 7), max_size=6), arrays, verdicts)

    def replace(t: tuple[list[Any], list[tuple[int, Any]]]) -> list[Any]:
        o = list(t[0])
        for i, v in t[1]:
            o[2 + i % (len(o) - 2)] = v
        return o

    def big(t: tuple[int, int, float, int]) -> list[Any]:
        # A 40-robot y_hat (80 values: the numpy finiteness check) with one value set.
        n, at, value, sender = t
        y = np.arange(2.0 * n)
        y[at % (2 * n)] = value
        return [1, 1, sender, 0, 0.0, 0, list(range(1, n + 1)), [[n, 2], y.tobytes()]]

    large = st.tuples(st.integers(33, 40), st.integers(0, 79),
                      st.sampled_from([1e300, -0.0, math.nan, math.inf, -math.inf]),
                      st.integers(0, 41)).map(big)
    def with_verdicts(v: list[Any]) -> list[Any]:
        o = list(good[-1])
        o[8] = v
        return o

    return st.one_of(
        st.tuples(st.sampled_from(good),
                  st.lists(st.tuples(st.integers(0, 10), junk), min_size=1, max_size=3)
                  ).map(replace),
        large, verdicts.map(with_verdicts))


@settings(max_examples=2000, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(o=_hot_arrays())
def test_hand_decoders_accept_exactly_what_the_schema_accepts(o: list[Any]) -> None:
    """The tick kinds' decoders and the models' validators agree, message for message: a
    decoder never lets through what the schema refuses, nor refuses what it accepts (under
    the small test limits and under a 40-robot team without a fixed dimension). Of a payload
    with several faults each may name a different one first (pydantic checks every field's
    type before any rule); test_each_fault_of_the_tick_kinds_is_named pins each lone fault."""
    for lim in (LIM, Limits(max_robot=40)):
        hand, ref = outcome(DECODERS[o[1]], o, lim), outcome(by_schema, o, lim)
        if isinstance(ref, str):
            assert isinstance(hand, str) and hand in REASONS, (lim, hand, ref)
        else:
            assert hand == ref, lim


def test_reject_counter_logs_once_per_reason(caplog: pytest.LogCaptureFixture) -> None:
    bus = MemoryBus()
    rx = bus.transport(wire=True, limits=LIM)
    rx.subscribe("fdir/**", lambda _k, _m: None)
    tx = bus.transport()
    for _ in range(5):
        tx.inject(keys.yhat(T, 2), b"\xc1")
        tx.inject(keys.yhat(T, 2), encode(_y(sender=3, members=(3,))))
    assert rx.rejected() == {"not_msgpack": 5, "sender_mismatch": 5}
    assert len([r for r in caplog.records if "dropped a message" in r.message]) == 2


def test_any_bytes_like_decodes_and_check_key_names_a_mismatch() -> None:
    key, msg = keys.yhat(T, 2), _y()
    data = encode(msg)
    assert decode(bytearray(data), key, LIM) == decode(memoryview(data), key, LIM) == msg
    check_key(msg, key)
    for bad, reason in ((keys.yhat(T, 3), "sender_mismatch"), (keys.input_(T, 2), "kind_mismatch"),
                        ("fdir/w/alive/robot/2", "kind_mismatch")):
        with pytest.raises(WireError, match=reason):
            check_key(msg, bad)
    m = Measurement(seq=3, stamp=0.1, step=10, robot=4, x_m=[0.5, -1.0])
    check_key(m, keys.meas(T, 4))
    with pytest.raises(WireError, match="sender_mismatch"):
        check_key(m, keys.meas(T, 3))


def test_trusted_yhat_is_the_validated_yhat() -> None:
    m = _y_team()
    built = trusted_yhat(m.sender, m.seq, m.stamp, m.step, m.members, m.y_hat, m.verdicts,
                         m.heard, m.links)
    assert built == m and encode(built) == encode(m)


def test_constructing_a_bad_message_raises_a_value_error() -> None:
    with pytest.raises(ValueError, match="not_finite"):
        Input(sender=1, step=0, u=[math.nan, 0.0])
    with pytest.raises(ValueError, match="sender_mismatch"):
        Measurement(sender=3, step=0, robot=1, x_m=[0.0])


def test_a_status_without_its_unreachable_members_still_decodes() -> None:
    """Status.unreachable (the members in another component of a cut graph) came last: a
    sender from before it sends one item fewer, read with no unreachable member."""
    s = Status(sender=1, robot=1, step=3, members=(1, 2, 3), ratio=np.zeros(3),
               unreachable=(3,))
    back = decode(encode(s), keys.status(T, 1), LIM)
    assert isinstance(back, Status) and back.unreachable == (3,)
    old = msgpack.unpackb(encode(s))[:-1]
    got = decode(msgpack.packb(old), keys.status(T, 1), LIM)
    assert isinstance(got, Status) and got.unreachable == () and got.members == (1, 2, 3)
