"""Link emulation as a wrapper around any transport (receiver side).

Robot ``i``'s :class:`EmulatedTransport` applies link ``j -> i`` (fdir.netem.links) to the YHat
messages that arrive on robot ``j``'s yhat key; every other message passes untouched, at once.
Delayed copies come out through the run's :class:`~fdir.netem.clock.Clock`: virtual time in
lockstep (optionally quantised to the step ``dt``, so delays are whole steps), a
:class:`~fdir.netem.clock.RealtimeClock` in real time. With ``clock="arrival"`` a copy due now
is delivered from inside the arrival callback; with ``clock="stamp"`` every copy goes through
the clock (delivered by ``run_until``).

Per link it counts (see :class:`LinkStats`) what the sender sent (from its sequence numbers),
what arrived at the emulator, what the emulation did with it, and separately the sequence
gaps: messages the transport itself lost, which are never counted as emulated drops.

Each link is a :class:`~fdir.netem.links.LinkModel` (the seam): a
:class:`~fdir.netem.links.NetemLink`, or with a ``[network.radio]`` a
:class:`~fdir.netem.radio.RadioLink`, which asks the radio, as each copy leaves the link,
whether it is received at the robots' current true positions (``radio.positions``, handed to
the emulator by the process, from the plant; never seen by a brain). Radio losses count in
``dropped`` (and ``dropped_radio``).

Lockstep: the receiver of step ``k`` waits until :meth:`EmulatedTransport.has_step` says every
neighbour's raw step-``k`` message has arrived (whatever the emulation then does to it), then
runs its clock to ``t_k``; with ``clock="stamp"`` the delivery time depends only on
the message's stamp and the link's draws, never on when the raw message happened to arrive.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Literal

from fdir.netem import keys
from fdir.netem.clock import Clock, quantise
from fdir.netem.config import NetworkConfig
from fdir.netem.errors import NetSpecError, TransportClosedError
from fdir.netem.links import LinkModel, LinkSettings, NetemLink, link_rng
from fdir.netem.radio import RadioChannel, RadioLink, radio_rng
from fdir.netem.transport import (
    Callback,
    LivelinessCallback,
    Mailbox,
    QueryHandler,
    RingMailbox,
    Subscription,
    Transport,
    TransportBase,
    TransportState,
    keyexpr_matches,
)
from fdir.netem.wire import Message, NetCommand, YHat, encode
from pydantic import BaseModel, ConfigDict

_log = logging.getLogger(__name__)
_EPS = 1e-9
# poll=True: y_hat kept per source between pumps; a reader that stalls longer than this many
# of a source's messages loses the oldest (counted as seq_gaps: they never reached the links).
POLL_KEEP = 64


class LinkStats(BaseModel):
    """A snapshot of one link's counters.

    ``sent``: from the sender's sequence numbers (highest seen - first seen + 1);
    ``arrived``: reached the emulator; ``seq_gaps``: sent but never arrived (the transport's
    own losses); ``dropped``: dropped by emulation (``dropped_down`` of them: link down;
    ``dropped_radio``: lost by the radio as they left the link);
    ``tail_drops``: copies dropped because the link already held its ``limit`` of messages
    (a full queue, netem's tail drop; not in ``dropped``);
    ``duplicated``/``reordered``: emulation decisions; ``out_of_order``: delivered after a
    message with a higher seq; ``in_flight``: scheduled, not yet delivered. Every copy is
    accounted for: ``arrived + duplicated = delivered + dropped + tail_drops + in_flight``.
    """

    model_config = ConfigDict(frozen=True)

    sent: int = 0
    arrived: int = 0
    delivered: int = 0
    dropped: int = 0
    dropped_down: int = 0
    dropped_radio: int = 0
    tail_drops: int = 0
    duplicated: int = 0
    reordered: int = 0
    out_of_order: int = 0
    seq_gaps: int = 0
    in_flight: int = 0


LINK_STATS_FIELDS: tuple[str, ...] = tuple(LinkStats.model_fields)
#: The counters of each link that a robot's Status carries (``"j>i.<name>"``) and the live
#: view and ``fdir net --show`` print.
STATUS_LINK_FIELDS: tuple[str, ...] = ("sent", "delivered", "dropped", "tail_drops", "seq_gaps",
                                       "duplicated", "reordered")


def message_totals(counters: Mapping[str, Mapping[str, int]]) -> dict[str, float]:
    """The team's messages over every link, from per-link counters (:class:`LinkStats`
    fields): sent, delivered, lost (dropped by the emulation, the radio's included, plus the
    copies a full queue dropped and the transport's own sequence gaps), lost_radio, and lost
    as a percentage of sent."""
    sent = sum(int(c.get("sent", 0)) for c in counters.values())
    delivered = sum(int(c.get("delivered", 0)) for c in counters.values())
    lost = sum(int(c.get("dropped", 0)) + int(c.get("tail_drops", 0)) + int(c.get("seq_gaps", 0))
               for c in counters.values())
    radio = sum(int(c.get("dropped_radio", 0)) for c in counters.values())
    return {"sent": sent, "delivered": delivered, "lost": lost, "lost_radio": radio,
            "loss_pct": round(100.0 * lost / sent, 3) if sent else 0.0}


@dataclass(slots=True)
class _Link:
    src: int
    dst: int
    model: LinkModel
    first_seq: int | None = None
    max_seq: int = -1
    max_step: int = -1
    arrived: int = 0
    delivered: int = 0
    dropped: int = 0
    dropped_down: int = 0
    dropped_radio: int = 0
    tail_drops: int = 0
    duplicated: int = 0
    reordered: int = 0
    out_of_order: int = 0
    in_flight: int = 0
    max_delivered_seq: int = -1
    ideal: bool = False
    extra: dict[str, int] = field(default_factory=dict)

    def values(self) -> tuple[int, ...]:
        """:meth:`stats` as a plain tuple, in :class:`LinkStats`' field order."""
        sent = 0 if self.first_seq is None else self.max_seq - self.first_seq + 1
        return (sent, self.arrived, self.delivered, self.dropped, self.dropped_down,
                self.dropped_radio, self.tail_drops, self.duplicated, self.reordered,
                self.out_of_order, max(0, sent - self.arrived), self.in_flight)

    def stats(self) -> LinkStats:
        return LinkStats(**self.stats_dict())

    def stats_dict(self) -> dict[str, int]:
        """:meth:`stats` as ``LinkStats.model_dump()`` gives it, without building the model
        (a robot's Status carries these 5 times a second)."""
        return dict(zip(LINK_STATS_FIELDS, self.values(), strict=True))


class _LocalSub:
    __slots__ = ("_owner", "callback", "inner", "keyexpr")

    def __init__(self, owner: EmulatedTransport, keyexpr: str, callback: Callback) -> None:
        self._owner = owner
        self.keyexpr = keyexpr
        self.callback = callback
        self.inner: Subscription | None = None

    def close(self) -> None:
        self._owner._remove(self)

    def __enter__(self) -> _LocalSub:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


LinkRef = str | tuple[int, int]


class EmulatedTransport(TransportBase):
    """``inner`` with link emulation on the y_hat traffic into robot ``robot``.

    ``clock="arrival"``: a message enters the link when it arrives (real time, netem's
    reading); ``clock="stamp"``: at its sender's stamp (lockstep: the step time, so delivery
    does not depend on arrival timing). ``quantum``: deliver at the first multiple of it at or
    after the computed time. ``seed``: with (src, dst), the seed of each link's generator.
    ``listen_commands``: apply NetCommands arriving on ``fdir/<team>/net/cmd``.
    ``poll`` (with ``sources``): the sources' y_hat wait in mailboxes until :meth:`pump`
    (no callback per arrival; a realtime robot pumps once per tick). ``radio``: the radio
    channel the links go through (several emulators of one process may share one); by
    default one of its own when ``config.radio`` is set (its ``positions`` are then fed by
    the owner, see :attr:`radio`).
    """

    _closed = "this emulated transport is closed"

    def __init__(
        self,
        inner: Transport,
        *,
        team: str,
        robot: int,
        scheduler: Clock,
        config: NetworkConfig | None = None,
        seed: int = 0,
        quantum: float | None = None,
        clock: Literal["arrival", "stamp"] = "arrival",
        listen_commands: bool = True,
        size_of: Callable[[Message], int] | None = None,
        sources: Iterable[int] | None = None,
        poll: bool = False,
        radio: RadioChannel | None = None,
    ) -> None:
        if quantum is not None and not quantum > 0:
            raise ValueError(f"quantum = {quantum!r}: must be > 0")
        self._inner = inner
        self.team = team
        self.robot = robot
        self._scheduler = scheduler
        self._config = config or NetworkConfig()
        self._seed = seed
        if radio is None and self._config.radio is not None:
            radio = RadioChannel(self._config.radio, seed, dt=quantum)
        self.radio = radio
        self._quantum = quantum
        self._use_stamp = clock == "stamp"
        self._size_of = size_of or (lambda m: len(encode(m)))
        self._links: dict[int, _Link] = {}
        self._subs: list[_LocalSub] = []
        self._routes: dict[str, tuple[_LocalSub, ...]] = {}  # key -> matching subs
        self._lock = threading.Lock()
        self._state = TransportState.OPEN
        # A tuple, replaced on change: the hot path iterates it without the lock.
        self._listeners: tuple[Callable[[int, Message], None], ...] = ()
        self._yhat_expr = keys.all_robots(team, keys.Channel.YHAT)
        # ``sources``: listen to these robots' y_hat only (a robot's neighbours), so a team
        # of N does not carry N^2 y_hat streams; None: every robot's.
        self._source_subs: dict[int, Subscription] = {}
        self._from_step: dict[int, int] = {}  # src -> first step taken (add_source)
        self._poll = poll and sources is not None
        self._boxes: dict[int, Mailbox] = {}
        self._own: list[Subscription] = []
        if sources is None:
            self._own.append(inner.subscribe(self._yhat_expr, self._arrive))
        else:
            for src in sources:
                self.add_source(src)
        if listen_commands:
            self._own.append(inner.subscribe(keys.net_cmd(team), self._on_command))

    # ---- Transport -----------------------------------------------------------------------

    @property
    def inner(self) -> Transport:
        return self._inner

    @property
    def config(self) -> NetworkConfig:
        return self._config

    def publish(self, key: str, msg: Message) -> None:
        self._open()
        self._inner.publish(key, msg)

    def add_source(self, src: int, from_step: int = 0) -> None:
        """Start receiving robot ``src``'s y_hat (only with an explicit ``sources`` list).

        ``from_step``: its messages of earlier steps are ignored, as if never subscribed
        (not counted, not emulated). A link made at run time (healing) takes ``src``'s
        messages from the first step that every runner can be sure to receive, so that an
        in-process run and a lockstep run of processes see the very same messages."""
        self._open()
        if from_step > 0:
            self._from_step[src] = from_step
        if self._poll:
            if src not in self._boxes:
                self._boxes[src] = self._inner.mailbox(keys.yhat(self.team, src), POLL_KEEP)
            return
        if src not in self._source_subs:
            # (the source given: no parse of the key per arrival)
            self._source_subs[src] = self._inner.subscribe(keys.yhat(self.team, src),
                                                           partial(self._arrive, src=src))

    def drop_source(self, src: int) -> None:
        """Stop receiving robot ``src``'s y_hat (an excluded teammate)."""
        sub = self._source_subs.pop(src, None) or self._boxes.pop(src, None)
        if sub is not None:
            with contextlib.suppress(TransportClosedError):
                sub.close()

    def subscribe(self, keyexpr: str, callback: Callback) -> Subscription:
        self._open()
        sub = _LocalSub(self, keyexpr, callback)
        with self._lock:
            self._subs.append(sub)
            self._routes.clear()
        # Non-y_hat traffic comes straight from the inner transport; y_hat only through the
        # links, from the emulator's own single subscription, so one arrival is one decision.
        # An expression that can only match y_hat keys needs no inner subscription at all.
        parts = keyexpr.split("/")
        only_yhat = (len(parts) == 5 and parts[:3] == [keys.ROOT, self.team, "robot"]
                     and parts[4] == keys.Channel.YHAT.value and "**" not in parts[3])
        if not only_yhat:
            sub.inner = self._inner.subscribe(keyexpr, partial(self._passthrough, sub))
        return sub

    def mailbox(self, keyexpr: str, capacity: int = 1) -> Mailbox:
        # What comes out of the links (y_hat) as well as what passes: a ring on ourselves.
        self._open()
        return RingMailbox(self, keyexpr, capacity)

    def pump(self) -> int:
        """``poll=True``: take every y_hat that arrived since the last pump through the
        links now (its arrival time is now: a realtime robot pumps once per tick). Returns
        how many."""
        n = 0
        for src, box in tuple(self._boxes.items()):
            for key, msg in box.drain():
                self._arrive(key, msg, src)  # its box is on src's key: no parse per message
                n += 1
        return n

    def rejected(self) -> dict[str, int]:
        return self._inner.rejected()

    # Liveliness and queries are not y_hat traffic: the inner transport's, untouched.
    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        self._open()
        return self._inner.declare_queryable(key, handler)

    def query(self, key: str, msg: Message, timeout: float = 5.0) -> Message:
        self._open()
        return self._inner.query(key, msg, timeout)

    def query_all(self, keyexpr: str, msg: Message, timeout: float = 5.0
                  ) -> tuple[list[tuple[str, Message]], list[str]]:
        self._open()
        return self._inner.query_all(keyexpr, msg, timeout)

    def wait_matching(self, key: str, timeout: float = 5.0) -> bool:
        self._open()
        return self._inner.wait_matching(key, timeout)

    def alive(self, keyexpr: str, timeout: float = 2.0) -> list[str]:
        self._open()
        return self._inner.alive(keyexpr, timeout)

    def wait_alive(self, keyexprs: list[str], timeout: float = 10.0) -> bool:
        self._open()
        return self._inner.wait_alive(keyexprs, timeout)

    def links(self) -> tuple[str, ...]:
        self._open()
        return self._inner.links()

    def declare_token(self, key: str) -> Subscription:
        self._open()
        return self._inner.declare_token(key)

    def subscribe_liveliness(self, keyexpr: str, callback: LivelinessCallback, *,
                             history: bool = True) -> Subscription:
        self._open()
        return self._inner.subscribe_liveliness(keyexpr, callback, history=history)

    def close(self) -> None:
        if self._state is TransportState.CLOSED:
            return
        self._state = TransportState.CLOSED
        for s in (*self._own, *self._source_subs.values(), *self._boxes.values(),
                  *(x.inner for x in self._subs if x.inner is not None)):
            with contextlib.suppress(TransportClosedError):
                s.close()
        self._subs.clear()
        self._source_subs.clear()
        self._boxes.clear()
        self._inner.close()

    def _remove(self, sub: _LocalSub) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)
                self._routes.clear()
        if sub.inner is not None:
            sub.inner.close()
            sub.inner = None

    def _passthrough(self, sub: _LocalSub, key: str, msg: Message) -> None:
        if keyexpr_matches(self._yhat_expr, key):
            return
        sub.callback(key, msg)

    # ---- emulation -----------------------------------------------------------------------

    def _link(self, src: int) -> _Link:
        link = self._links.get(src)
        if link is None:
            dst = self.robot
            netem = NetemLink(self._config.settings_for(src, dst), link_rng(self._seed, src, dst),
                              self._quantum)
            model: LinkModel = netem
            if self.radio is not None:
                model = RadioLink(netem, self.radio, src, dst, radio_rng(self._seed, src, dst))
            link = _Link(src, dst, model, ideal=model.is_ideal)
            self._links[src] = link
        return link

    def _dispatch(self, key: str, msg: Message) -> None:
        with self._lock:
            targets = self._routes.get(key)
            if targets is None:
                targets = tuple(s for s in self._subs if keyexpr_matches(s.keyexpr, key))
                self._routes[key] = targets
        for s in targets:
            s.callback(key, msg)

    def _arrive(self, key: str, msg: Message, src: int | None = None) -> None:
        """A raw arrival on ``key`` (``src``: the robot it is from, when the caller knows
        it from its subscription) enters its link."""
        if self._state is not TransportState.OPEN:
            return
        if src is None:
            src = keys.robot_id(key)
        if type(msg) is not YHat or src is None or src == self.robot:
            self._dispatch(key, msg)  # own loopback (or not y_hat): no link in between
            return
        if self._from_step and msg.step < self._from_step.get(src, 0):
            return  # from before this link was made (add_source)
        seq = msg.seq
        with self._lock:
            link = self._links.get(src) or self._link(src)
            link.arrived += 1
            if link.first_seq is None or seq < link.first_seq:
                link.first_seq = seq
            if seq > link.max_seq:
                link.max_seq = seq
            if msg.step > link.max_step:
                link.max_step = msg.step
            ideal = link.ideal
            targets: tuple[_LocalSub, ...] | None = None
            if ideal and self._use_stamp:
                # The common case: no draws (an ideal link consumes no random numbers, so
                # runs stay reproducible), one delivery at the stamp's step.
                when = msg.stamp if self._quantum is None else quantise(msg.stamp, self._quantum)
                link.in_flight += 1
                self._scheduler.call_at(when, partial(self._deliver, link, key, msg, True, when),
                                        (src,))
            elif ideal:
                # Delivered now, from here (_deliver's bookkeeping, under the same lock).
                link.delivered += 1
                if seq < link.max_delivered_seq:
                    link.out_of_order += 1
                else:
                    link.max_delivered_seq = seq
                targets = self._routes.get(key)
        if ideal:
            if not self._use_stamp:
                if targets is None:
                    self._dispatch(key, msg)
                else:
                    for sub in targets:
                        sub.callback(key, msg)
            for fn in self._listeners:
                fn(src, msg)
            return
        deliver_now = 0
        now = self._scheduler.now()  # (an ideal link, above, needs no time)
        with self._lock:
            t = msg.stamp if self._use_stamp else now
            size = self._size_of(msg) if link.model.settings.rate is not None else 0
            d = link.model.transmit(t, size)
            if d.lost:
                link.dropped += 1
                link.dropped_down += d.down
            link.tail_drops += d.tail_dropped
            link.duplicated += d.duplicated
            link.reordered += d.reordered
            for when in d.times:
                if self._quantum is not None:
                    when = quantise(when, self._quantum)
                # With stamp time nothing is delivered from inside the arrival callback: the
                # run's clock (run_until) decides, whatever the arrival timing was.
                if when <= now + _EPS and not self._use_stamp:
                    deliver_now += 1
                else:
                    link.in_flight += 1
                    self._scheduler.call_at(when, partial(self._deliver, link, key, msg, True, when),
                                            (src,))
        for _ in range(deliver_now):
            self._deliver(link, key, msg, False)
        for fn in self._listeners:
            fn(src, msg)

    def _deliver(self, link: _Link, key: str, msg: Message, scheduled: bool,
                 when: float | None = None) -> None:
        """A copy leaves the link: at ``when``, the time it was scheduled for (its clock
        may run it later: a lockstep robot runs late arrivals at its next step), else now."""
        if self._state is not TransportState.OPEN:
            return
        with self._lock:
            link.in_flight -= scheduled
            if link.model.exit_stage and not link.model.arrives(
                    self._scheduler.now() if when is None else when):
                link.dropped += 1
                link.dropped_radio += 1
                return
            link.delivered += 1
            if msg.seq < link.max_delivered_seq:
                link.out_of_order += 1
            else:
                link.max_delivered_seq = msg.seq
            targets = self._routes.get(key)
        if targets is None:
            self._dispatch(key, msg)
            return
        for sub in targets:
            sub.callback(key, msg)

    # ---- control -------------------------------------------------------------------------

    def apply(
        self,
        settings: LinkSettings | Mapping[str, Any],
        links: Iterable[LinkRef] | None = None,
        *,
        replace: bool = False,
    ) -> None:
        """Change the settings of ``links`` (``"j>i"``, ``"j-i"``, ``(j, i)``; None: all).

        A :class:`LinkSettings` replaces the links' settings wholesale; a mapping changes
        only the fields it names (unless ``replace``). Takes effect for the next arrival;
        generators and burst state carry on, so a change does not reseed anything.
        """
        if isinstance(settings, LinkSettings):
            changes: Mapping[str, Any] = settings.model_dump()
            replace = True
        else:
            changes = settings
        selectors: list[str | None]
        if links is None:
            selectors = [None]
        else:
            selectors = [f"{x[0]}>{x[1]}" if isinstance(x, tuple) else x for x in links]
        with self._lock:
            config = self._config
            for sel in selectors:
                config = config.with_change(changes, sel, replace=replace)
            self._config = config
            for link in self._links.values():
                link.model.settings = config.settings_for(link.src, link.dst)
                link.ideal = link.model.is_ideal

    def _on_command(self, _key: str, msg: Message) -> None:
        if not isinstance(msg, NetCommand):
            return
        try:
            self.apply(msg.changes, msg.links, replace=msg.replace)
        except NetSpecError as exc:
            _log.warning("robot %d: ignored a net command: %s", self.robot, exc)

    # ---- counters and lockstep -----------------------------------------------------------

    def counters(self) -> dict[str, LinkStats]:
        """Counters per link ``"j>i"`` that has seen traffic."""
        with self._lock:
            return {f"{k.src}>{k.dst}": k.stats() for k in self._links.values()}

    def counters_dict(self) -> dict[str, dict[str, int]]:
        """:meth:`counters` as plain dicts (``LinkStats.model_dump()``)."""
        with self._lock:
            return {f"{k.src}>{k.dst}": k.stats_dict() for k in self._links.values()}

    def counter_rows(self) -> list[tuple[str, tuple[int, ...]]]:
        """:meth:`counters` as plain tuples (:data:`LINK_STATS_FIELDS` order), without a
        pydantic model or a dict per link: what a recording samples every simulated second."""
        with self._lock:
            return [(f"{k.src}>{k.dst}", k.values()) for k in self._links.values()]

    def settings_for(self, src: int) -> LinkSettings:
        return self._config.settings_for(src, self.robot)

    def link_states(self) -> dict[str, dict[str, float]]:
        """What each link that has seen traffic is like now, ``"j>i"`` -> its model's
        state (the radio: ``distance`` in m, ``loss`` the PER at the current positions)."""
        with self._lock:
            links = list(self._links.values())
        out = {}
        for k in links:
            st = k.model.state()
            if st:
                out[f"{k.src}>{k.dst}"] = st
        return out

    def arrived_step(self, src: int) -> int:
        """The highest step of a raw y_hat from ``src`` that reached the emulator (-1: none)."""
        with self._lock:
            link = self._links.get(src)
            return -1 if link is None else link.max_step

    def has_step(self, step: int, sources: Iterable[int]) -> bool:
        """True once every source's raw y_hat of ``step`` (or later) has arrived. (Asked at
        every arrival in lockstep: the links' newest steps are read without the lock, each
        an int the arrival writes whole; an arrival after the read pokes again.)"""
        links, robot = self._links, self.robot
        for s in sources:
            if s != robot:
                link = links.get(s)
                if link is None or link.max_step < step:
                    return False
        return True

    def add_arrival_listener(self, fn: Callable[[int, Message], None]) -> None:
        """Call ``fn(src, msg)`` after every raw y_hat arrival (e.g. to wake a lockstep loop
        waiting on :meth:`has_step`); runs on the inner transport's callback thread."""
        with self._lock:
            self._listeners = (*self._listeners, fn)
