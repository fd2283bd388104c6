"""The in-process team stepped as one batch: every robot's arithmetic as arrays over robots.

The per-robot :class:`~fdir.agents.brain.Brain` stays the reference (lockstep, the robot
processes and replay run it, and ``fdir run --reference`` runs it in process). This module
computes the same numbers for the whole team at once, with the same IEEE operations in the
same order, so that each robot's state is the reference's bit for bit:

- (6), (22)-(23): ``r_i = sum_{j in N_i} (^j y_hat - ^i y_hat)`` (a left fold over the
  neighbours in id order, then ``- |N_i| ^i y_hat``), plus ``x_{i,m} - x_hat_i`` on the own
  block; ``y_hat <- y_hat + k_o dt r``; the heartbeats merged as the element-wise maximum;
- (13): ``u_hat = k_c x_d + x_d_dot - k_c x_hat`` for every robot at once (one shared
  :class:`~fdir.agents.formation.Reference`), ``U <- U + dt u_hat``;
- (15)-(18): ``e = x_m - z``, its low-pass, ``z <- (z + dt u_nom) + dt K e``, the local
  fault test on ``|e_f|^2`` (screened as the Brain screens it), and once it holds
  ``int e``, ``phi_raw``, ``phi_hat`` and ``u = u_nom - phi_hat``;
- the links: each ideal link delivers the step's estimate at the next step; each netem link
  asks its own :class:`~fdir.netem.links.NetemLink` (the emulator's, with the same seeded
  generator and the same calls in the same order) and counts as the emulator does.

**The decisions are never computed here.** Isolation (24), silence, verdicts, agreement,
the resize, healing and rejoining are the Brain's own code. For each robot and step the
batch checks, on its outputs, whether any of them could change anything; where one could, that
robot's step is done by ``Brain.step`` itself, on the robot's exact state written back into
its Brain and on the estimates its inbox holds. A robot's step goes to its Brain when:

- it is not in the batch's group: parked (excluded or cut off), expecting a robot back or
  rejoined, or holding other members than the group (a resize in progress);
- some estimate it receives holds other members (the consensus aligns blocks by id), would
  teach it a verdict, or has not arrived yet from a neighbour;
- a residual is within ``_SCREEN`` (relative) of its threshold, or a streak of (24) is
  running, or an ambiguous set is suspected;
- a member has not been heard of for close to ``silence_s``, a resize is due, or under
  ``agreement`` some isolation or verdict is still open;
- its local fault test is too close to call on the screen.

So every decision is the reference's by construction, and the batch inherits whatever rule
the Brain implements. The summary says how many robot-steps went to the Brain.

What the batch does not do (the whole run then takes the reference path, and says why): an
exchange given by the caller, rate-limited links (their delays depend on each message's
encoded size), the radio ([network.radio]: its losses follow the true positions), brains
that do not share one Reference or one set of gains. The plant is the runner's, whatever its
model (plant/models.py: the integrator, the unicycle): the batch sees only the measurements
and gives the inputs, as each Brain does.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from fdir.agents.brain import (
    Brain,
    EstimateLike,
    Isolation,
    Note,
    Resize,
    StepResult,
    Verdicts,
)
from fdir.agents.topology import Topology
from fdir.cli.scenario.model import Scenario
from fdir.netem.emulator import LINK_STATS_FIELDS
from fdir.netem.links import LinkSettings, NetemLink, link_rng
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: The residual screen: a robot with a component r_c of some watched member's residual whose
#: square comes within this fraction of mu_k^2 / dim has its step done by its Brain (any
#: ||r_k|| >= mu_k has one). Far wider than the Brain's own screening (1e-9) and than any
#: difference of summation order, so no decision is ever made here.
_SCREEN = 1e-6
#: The local fault test is decided here only when it is clear by the Brain's own margin.
_LOCAL_SCREEN = 1e-9
#: Silence: a robot whose oldest heartbeat is within this many seconds of silence_s goes to
#: its Brain (the Brain compares the very same floats; the margin only keeps clear of them).
_SILENCE_MARGIN = 1e-6
_EPS = 1e-9  # netem.clock's slack: an event at k dt is run by run_until(k dt)
_FF_BLOCK = 128  # steps of the feed-forward computed at once

#: The LinkSettings fields this module knows how to emulate (rate needs each message's
#: encoded size: such links make the run take the reference path).
_KNOWN_SETTINGS = frozenset({"delay", "jitter", "jitter_dist", "loss", "ge_p", "ge_r",
                             "ge_bad", "ge_good", "reorder", "duplicate", "rate", "limit",
                             "down"})
#: The link counters this module keeps (LinkStats' fields, whatever their order).
_KNOWN_COUNTERS = frozenset({"sent", "arrived", "delivered", "dropped", "dropped_down",
                             "dropped_radio", "tail_drops", "duplicated", "reordered", "out_of_order",
                             "seq_gaps", "in_flight"})


def unsupported(sc: Scenario, topology: Topology) -> str | None:
    """Why the batch cannot run ``sc`` (None: it can)."""
    if sc.network.radio is not None:
        return ("[network.radio] (the radio's losses follow the robots' true positions, "
                "step by step)")
    if set(LinkSettings.model_fields) - _KNOWN_SETTINGS:
        return "link settings this batch does not know"
    if set(LINK_STATS_FIELDS) != _KNOWN_COUNTERS:
        return "link counters this batch does not know"
    for i in topology.ids:
        for j in topology.neighbours(i):
            s = sc.network.settings_for(j, i)
            if s.rate is not None:
                return "rate-limited links (delays depend on each message's size)"
    return None


def brains_unsupported(brains: Mapping[int, Brain]) -> str | None:
    """Why the batch cannot step these brains together (None: it can)."""
    first = next(iter(brains.values()))
    for b in brains.values():
        if b.reference is not first.reference:
            return "brains without one shared Reference"
        if (b.gains != first.gains or b.dt != first.dt
                or b.detection.local_threshold != first.detection.local_threshold
                or b.detection.local_filter_tau != first.detection.local_filter_tau
                or b.dim != first.dim):
            return "brains with different gains"
    return None


# ------------------------------------------------------------------------ publications
class _Msg:
    """One published estimate, read from the batch's arrays (an EstimateLike). The
    heartbeats become a tuple only when a Brain reads them."""

    __slots__ = ("_h", "_heard", "links", "members", "verdicts", "y_hat")

    def __init__(self, members: tuple[int, ...], y_hat: FloatArray, verdicts: Verdicts,
                 links: tuple[int, ...], h: FloatArray) -> None:
        self.members = members
        self.y_hat = y_hat
        self.verdicts = verdicts
        self.links = links
        self._h = h
        self._heard: tuple[float, ...] | None = None

    @property
    def heard(self) -> tuple[float, ...]:
        if self._heard is None:
            self._heard = tuple(self._h.tolist())
        return self._heard


@dataclass(frozen=True, slots=True)
class _Version:
    """What an estimate carries besides its arrays (the same for many steps)."""

    members: tuple[int, ...]
    verdicts: Verdicts
    links: tuple[int, ...]


class _Step:
    """Every robot's estimate published for one step. ``y`` (members, members, dim) and
    ``h`` (members, members) hold, row by row, the estimates of the group's members
    ``members`` (``index``: id -> row), ``ver`` each row's version; ``objs`` the estimates of
    the robots stepped by their Brains, which stand for those robots (a row's arrays also
    hold one when its members are the group's)."""

    __slots__ = ("h", "index", "members", "msgs", "objs", "ver", "y")

    def __init__(self, members: tuple[int, ...], index: dict[int, int], y: FloatArray,
                 h: FloatArray, ver: IntArray, objs: dict[int, EstimateLike]) -> None:
        self.members = members
        self.index = index
        self.y = y
        self.h = h
        self.ver = ver
        self.objs = objs
        self.msgs: dict[int, EstimateLike] = {}


@dataclass(slots=True)
class _Link:
    """Link ``src -> dst`` as the receiver's emulator sees it (its counters and, for a netem
    link, its model and the copies in flight)."""

    src: int
    dst: int
    index: int
    from_step: int
    ideal: bool
    model: NetemLink | None = None
    # netem links only:
    first_seq: int | None = None
    max_seq: int = -1
    arrived: int = 0
    delivered: int = 0
    dropped: int = 0
    dropped_down: int = 0
    tail_drops: int = 0
    duplicated: int = 0
    reordered: int = 0
    out_of_order: int = 0
    in_flight: int = 0
    max_delivered_seq: int = -1
    newest: int = -1
    first: int = -1  # the step of its first delivery
    cur: _Step | None = None
    heap: list[tuple[int, int, int, _Step]] | None = None


class _Inbox(Mapping[int, EstimateLike]):
    """Robot ``dst``'s inbox as the reference's would hold it: the newest estimate that
    arrived from each source (made into an estimate object only when read)."""

    __slots__ = ("_batch", "_links")

    def __init__(self, batch: TeamBatch, links: list[_Link]) -> None:
        self._batch = batch
        self._links = links

    def _rec(self, j: object) -> _Step | None:
        for link in self._links:
            if link.src == j:
                return self._batch._current(link)
        return None

    def __getitem__(self, j: int) -> EstimateLike:
        rec = self._rec(j)
        if rec is None:
            raise KeyError(j)
        return self._batch._message(rec, j)

    def __contains__(self, j: object) -> bool:
        return self._rec(j) is not None

    def __iter__(self) -> Iterator[int]:
        return (ln.src for ln in self._links if self._batch._current(ln) is not None)

    def __len__(self) -> int:
        return sum(1 for _ in self)


# ------------------------------------------------------------------------ the batch
class TeamBatch:
    """The team's brains, the links and their counters, stepped as arrays.

    The brains (``brains``, id order) hold every decision. The batch holds the arithmetic
    state of the robots in its group (those that hold the most common member list), one row
    per member, and writes it back into their Brains (:meth:`sync`) before anything reads
    them. It offers what the runner reads of an exchange: ``inbox``, ``counters``,
    ``counter_rows``.
    """

    def __init__(self, sc: Scenario, topology: Topology, brains: Mapping[int, Brain],
                 net_seed: int) -> None:
        self.ids = ids = topology.ids
        self.brains = [brains[i] for i in ids]
        self.by_id = {i: brains[i] for i in ids}
        self.row = {i: p for p, i in enumerate(ids)}  # robot id -> plant row
        self.n = len(ids)
        b0 = self.brains[0]
        self.dim = b0.dim
        self.dt = b0.dt
        self.reference = b0.reference
        self._network = sc.network
        self._net_seed = net_seed
        # Links: one per (source, receiver), as each receiver's emulator subscribes.
        self.links: list[_Link] = []
        self._into: dict[int, list[_Link]] = {i: [] for i in ids}
        self._by_pair: dict[tuple[int, int], _Link] = {}
        self._lossy = False
        for i in ids:
            for j in topology.neighbours(i):
                self._add_link(j, i, 0)
        # Counts for the summary.
        self.robot_steps = 0
        self.brain_steps = 0
        self.parked_steps = 0  # steps of a parked robot that were its last one again
        self.regroups = 0
        self._parked: dict[int, tuple[tuple[int, ...], EstimateLike]] = {}
        self._versions: list[_Version] = []
        self._version_ids: dict[_Version, int] = {}
        self._last_ver: dict[int, tuple[Verdicts, tuple[int, ...], tuple[int, ...], int]] = {}
        self._seq = 0  # insertion order of the copies in flight (the clock's tie-break)
        self._used_maps: dict[int, dict[int, int]] | None = None  # see used()
        self._published = 0  # the newest step published (the initial estimates: step 0)
        self._delivered = -1  # the newest step delivered (none yet)
        self._form([b.estimate() for b in self.brains])
        self._used = self._rec  # what the inboxes hold (step k's estimates, during step k)
        self._transmit(self._rec, 0, 0.0)

    # ---------------------------------------------------------------- links
    def _add_link(self, src: int, dst: int, from_step: int) -> _Link:
        settings = self._network.settings_for(src, dst)
        link = _Link(src, dst, len(self.links), from_step, settings.is_ideal)
        if not link.ideal:
            link.model = NetemLink(settings, link_rng(self._net_seed, src, dst), self.dt)
            link.heap = []
            self._lossy = True
        self.links.append(link)
        self._into[dst].append(link)
        self._by_pair[(src, dst)] = link
        return link

    def listen(self, robot: int, neighbours: tuple[int, ...], from_step: int) -> None:
        """Healing: ``robot`` receives the new ``neighbours``' estimates from ``from_step``
        on (as TransportExchange.listen)."""
        for j in neighbours:
            if (j, robot) not in self._by_pair:
                self._add_link(j, robot, from_step)

    def _transmit(self, rec: _Step, s: int, stamp: float) -> None:
        """Step ``s``'s estimates (``rec``) enter the netem links, as the emulator's arrival
        does (an ideal link needs nothing: it delivers at step ``s``, see :meth:`_current`)."""
        if not self._lossy:
            return
        dt = self.dt
        for link in self.links:
            if link.ideal or s < link.from_step:
                continue
            assert link.model is not None and link.heap is not None
            link.arrived += 1
            if link.first_seq is None or s < link.first_seq:
                link.first_seq = s
            if s > link.max_seq:
                link.max_seq = s
            d = link.model.transmit(stamp, 0)
            if d.lost:
                link.dropped += 1
                link.dropped_down += d.down
            link.tail_drops += d.tail_dropped
            link.duplicated += d.duplicated
            link.reordered += d.reordered
            for when in d.times:
                kq = -int(-(when - _EPS) // dt)  # netem.clock.quantise, as a step
                link.in_flight += 1
                self._seq += 1
                heapq.heappush(link.heap, (kq, self._seq, s, rec))

    def _deliver(self, k: int) -> None:
        """Step ``k``'s deliveries on the netem links (the reference's run_until(k dt))."""
        for link in self.links:
            heap = link.heap
            if not heap:
                continue
            while heap and heap[0][0] <= k:
                _, _, s, rec = heapq.heappop(heap)
                link.in_flight -= 1
                link.delivered += 1
                if s < link.max_delivered_seq:
                    link.out_of_order += 1
                else:
                    link.max_delivered_seq = s
                if s > link.newest:
                    if link.cur is None:
                        link.first = k
                        if link.index in self._absent_lossy:
                            self._presence_changed = True
                    link.newest = s
                    link.cur = rec
                    self._load_link(link)

    def _load_link(self, link: _Link) -> None:
        """A netem link's current estimate into the receive arrays (or marked unusable)."""
        rec = link.cur
        li = link.index
        if rec is None:
            self._rv[li] = -1
            return
        r = rec.index.get(link.src)
        if rec.members == self.members and r is not None and link.src not in rec.objs:
            self._ry[li] = rec.y[r]
            self._rh[li] = rec.h[r]
            self._rv[li] = rec.ver[r]
            return
        msg = self._message(rec, link.src)
        if msg.members == self.members:
            self._ry[li] = msg.y_hat
            self._rh[li] = msg.heard
        self._rv[li] = self._version(msg.members, msg.verdicts, msg.links)

    def _current(self, link: _Link) -> _Step | None:
        """The step whose estimate from link's source is in its receiver's inbox now."""
        if link.ideal:
            return self._used if self._delivered >= link.from_step else None
        return link.cur

    def _message(self, rec: _Step, robot: int) -> EstimateLike:
        """Robot ``robot``'s estimate of step ``rec`` as an estimate object."""
        obj = rec.objs.get(robot)
        if obj is not None:
            return obj
        msg = rec.msgs.get(robot)
        if msg is None:
            r = rec.index[robot]
            v = self._versions[int(rec.ver[r])]
            msg = _Msg(v.members, rec.y[r], v.verdicts, v.links, rec.h[r])
            rec.msgs[robot] = msg
        return msg

    def inbox(self, robot: int) -> Mapping[int, EstimateLike]:
        """Robot ``robot``'s inbox (what it used at the last step taken)."""
        return _Inbox(self, self._into[robot])

    def used(self, robot: int) -> dict[int, int]:
        """The step of each source's estimate in ``robot``'s inbox, in the order first heard
        (as TransportExchange.used: the same mapping for the rest of the run, updated in
        place at each step's delivery)."""
        if self._used_maps is None:
            self._used_maps = {}
        d = self._used_maps.get(robot)
        if d is None:
            heard = []
            for link in self._into[robot]:
                if link.ideal and self._delivered >= link.from_step:
                    heard.append((link.from_step, link.src, self._delivered))
                elif not link.ideal and link.cur is not None:
                    heard.append((link.first, link.src, link.newest))
            d = self._used_maps[robot] = {src: newest for _, src, newest in sorted(heard)}
        return d

    def _update_used(self, k: int) -> None:
        """Step k's deliveries into the inbox-step maps handed out by :meth:`used` (a
        source first heard now goes last, the step's new ones in id order, as the clock
        delivers them)."""
        assert self._used_maps is not None
        for dst, d in self._used_maps.items():
            new = []
            for link in self._into[dst]:
                if link.ideal:
                    if k < link.from_step:
                        continue
                    newest = k
                elif link.cur is None:
                    continue
                else:
                    newest = link.newest
                if link.src in d:
                    d[link.src] = newest
                else:
                    new.append((link.src, newest))
            for src, newest in sorted(new):
                d[src] = newest

    def counter_rows(self) -> list[tuple[str, tuple[int, ...]]]:
        """As TransportExchange.counter_rows: (link, values) sorted, links with traffic."""
        rows: list[tuple[str, tuple[int, ...]]] = []
        for link in self.links:
            vals = self._values(link)
            if vals is not None:
                rows.append((f"{link.src}>{link.dst}", vals))
        rows.sort(key=_first)
        return rows

    def counters(self) -> dict[str, dict[str, int]]:
        return {k: dict(zip(LINK_STATS_FIELDS, v, strict=True)) for k, v in self.counter_rows()}

    def _values(self, link: _Link) -> tuple[int, ...] | None:
        """The link's counters in LINK_STATS_FIELDS' order (None: no traffic yet)."""
        if link.ideal:
            s0, last = link.from_step, self._published
            if last < s0:
                return None
            arrived = last - s0 + 1
            delivered = max(0, self._delivered - s0 + 1)
            v = dict.fromkeys(LINK_STATS_FIELDS, 0)
            v.update(sent=arrived, arrived=arrived, delivered=delivered,
                     in_flight=arrived - delivered)
        else:
            if link.first_seq is None:
                return None
            sent = link.max_seq - link.first_seq + 1
            v = {"sent": sent, "arrived": link.arrived, "delivered": link.delivered,
                 "dropped": link.dropped, "dropped_down": link.dropped_down,
                 "dropped_radio": 0,
                 "tail_drops": link.tail_drops, "duplicated": link.duplicated,
                 "reordered": link.reordered, "out_of_order": link.out_of_order,
                 "seq_gaps": max(0, sent - link.arrived), "in_flight": link.in_flight}
        return tuple(v[name] for name in LINK_STATS_FIELDS)

    # ---------------------------------------------------------------- versions
    def _version(self, members: tuple[int, ...], verdicts: Verdicts,
                 links: tuple[int, ...]) -> int:
        v = _Version(members, verdicts, links)
        vid = self._version_ids.get(v)
        if vid is None:
            vid = len(self._versions)
            self._versions.append(v)
            self._version_ids[v] = vid
        return vid

    def _robot_version(self, robot: int, est: EstimateLike) -> int:
        """The version of robot's estimate, cheaply when nothing changed since its last."""
        last = self._last_ver.get(robot)
        verdicts, links, members = est.verdicts, est.links, est.members
        if (last is not None and last[0] is verdicts and last[1] is links
                and last[2] == members):
            return last[3]
        vid = self._version(members, verdicts, links)
        self._last_ver[robot] = (verdicts, links, members, vid)
        return vid

    def _compatible(self, b: Brain, vid: int) -> bool:
        """Whether Brain b, taking an estimate of version ``vid`` from a neighbour, would do
        nothing the batch does not: the same members (no alignment by id), no verdict new
        to it."""
        v = self._versions[vid]
        if v.members != self.members:
            return False
        known, comm = b.known, b.known_comm
        for l, conf, cm in v.verdicts:
            mine = known.get(l)
            if mine is None or not mine.issuperset(conf):
                return False
            if cm:
                mc = comm.get(l)
                if mc is None or not mc.issuperset(cm):
                    return False
        return True

    # ---------------------------------------------------------------- the group
    def _form(self, ests: list[EstimateLike]) -> None:
        """(Re)build the arrays for the member list that most of the robots the batch can
        hold share. ``ests``: every robot's newest estimate (id order); the brains hold the
        rest of their state."""
        self.regroups += 1
        counts = Counter(b.members for b in self.brains if _batchable(b))
        members = (max(counts, key=lambda m: (counts[m], len(m), m)) if counts
                   else self.brains[0].members)
        self.members = members
        m, d = len(members), self.dim
        self.m = m
        self.index = index = {k: r for r, k in enumerate(members)}
        self._full = members == self.ids
        self._mrows = np.array([self.row[k] for k in members], dtype=np.int64)
        y = np.zeros((m, m, d))
        h = np.zeros((m, m))
        ver = np.zeros(m, dtype=np.int64)
        objs: dict[int, EstimateLike] = {}
        self.group = np.zeros(m, dtype=bool)
        for b, est in zip(self.brains, ests, strict=True):
            vid = self._robot_version(b.id, est)
            r = index.get(b.id)
            if r is not None:
                ver[r] = vid
                if est.members == members:
                    y[r] = est.y_hat
                    h[r] = est.heard
            if r is not None and self._fits(b):
                self.group[r] = True
            else:
                objs[b.id] = est
        self._rec = _Step(members, index, y, h, ver, objs)
        self._ver_seen: IntArray | None = None
        self._ff_k0 = 0
        self._ff: FloatArray = np.zeros((0, m, d))  # the feed-forward from step _ff_k0 on
        self.U = np.zeros((m, m, d))
        self.R = np.zeros((m, m, d))
        self.Z = np.zeros((m, d))
        self.EF = np.zeros((m, d))
        self.EI = np.zeros((m, d))
        self.PR = np.zeros((m, d))
        self.PH = np.zeros((m, d))
        self.TF = np.full(m, np.nan)
        self._pend = np.full(m, math.inf)
        self._isol_from = np.full(m, math.inf)
        self._silence = np.zeros(m)
        self._mu2 = np.full((m, m), math.inf)
        self._mu_c = np.zeros((m, m))
        self._mu_a = np.zeros((m, m))
        self._watch = np.zeros((m, m), dtype=bool)
        self._decay = np.zeros(m)
        self._tr_end = np.full(m, -math.inf)
        self._flag_keys: dict[int, tuple[Any, ...]] = {}
        self._links_rows: set[int] = set()  # rows whose Brain must run its links check
        self._group_changed = self._flags_changed = self._presence_changed = False
        self._slots()
        for r in np.flatnonzero(self.group).tolist():
            self._pull(r)
            self._flags(r)
        # Receive arrays of the links (netem links and, beside them, ideal ones): one row
        # per link, and one more that padding slots point at (no heartbeat, no estimate).
        nl = len(self.links)
        self._ry = np.zeros((nl + 1, m, d))
        self._rh = np.full((nl + 1, m), -math.inf)
        self._rv = np.full(nl + 1, -1, dtype=np.int64)
        for link in self.links:
            if not link.ideal:
                self._load_link(link)
        self._params()
        self._summarise_flags()

    def _params(self) -> None:
        b = self.brains[0]
        self._kodt = b._kodt
        self._kc = b._kc
        self._a_ef = b._ef_alpha
        self._dtK = b._dtK
        self._ginv = b._ginv
        self._K = b.gains.K
        self._a_phi = b._phi_alpha
        self._lt_sq = b._lt_sq
        self._warmup = b._warmup

    def _slots(self) -> None:
        """Each group robot's neighbours that it has heard from (its Brain's, in id order:
        the consensus leaves out a neighbour whose estimate has not arrived yet, and so does
        the Brain) as index arrays (row, slot), padded: ``_nidx`` into the rows, ``_lidx``
        into the links' receive arrays (padding: the row itself, and a row of no heartbeat)."""
        m = self.m
        pad = len(self.links)
        present: list[list[_Link]] = []
        self._absent_at = math.inf  # the first step an ideal link absent now delivers
        self._absent_lossy: set[int] = set()
        # The oldest direct heartbeat (Brain._direct) of a neighbour not heard from yet, by
        # row: it stays as it is until that neighbour's first estimate arrives.
        self._absent_direct = np.full(m, math.inf)
        for r, k in enumerate(self.members):
            row: list[_Link] = []
            if self.group[r]:
                b = self.by_id[k]
                for j in b.neighbours:
                    link = self._by_pair[(j, k)]
                    if self._current(link) is not None:
                        row.append(link)
                        continue
                    if link.ideal:
                        self._absent_at = min(self._absent_at, link.from_step)
                    else:
                        self._absent_lossy.add(link.index)
                    self._absent_direct[r] = min(self._absent_direct[r],
                                                 b._direct.get(j, 0.0))
            present.append(row)
        self._dir_next = -math.inf  # when the links screen looks next
        deg = [len(x) for x in present]
        width = max(deg) if deg else 0
        w1 = max(width, 1)
        self._width = width
        nidx = np.repeat(np.arange(m), w1).reshape(m, w1)
        lidx = np.full((m, w1), pad, dtype=np.int64)
        self._valid = np.zeros((m, w1), dtype=bool)
        for r, links in enumerate(present):
            for s, link in enumerate(links):
                nidx[r, s] = self.index[link.src]
                lidx[r, s] = link.index
                self._valid[r, s] = True
        self._slot_links = present
        self._nidx = nidx
        self._lidx = lidx
        grows = np.flatnonzero(self.group).tolist()
        degs = {deg[r] for r in grows}
        self._uniform = len(degs) <= 1
        self._deg_scalar = float(next(iter(degs))) if len(degs) == 1 else 0.0
        self._deg = np.array(deg, dtype=np.float64)[:, None, None]
        self._valid_cols = [self._valid[:, s][:, None, None] for s in range(width)]
        self._watched = self._valid & self.group[:, None]
        # Group robots that have heard from no neighbour yet: their Brains step them.
        self._lonely = [r for r in grows if deg[r] == 0]
        # The version each slot was last found compatible at (-2: none yet; -1 is "nothing
        # received", which is never compatible).
        self._checked = np.full((m, w1), -2, dtype=np.int64)
        self._recheck = True

    def _fits(self, b: Brain) -> bool:
        """Whether the batch steps Brain b's robot: it holds the group's members, is not
        parked, expects nobody back, has no decision open that may move with time alone
        (:func:`_must_step`), and has a link from each of its neighbours."""
        return (_batchable(b) and b.members == self.members and not _must_step(b)
                and all((j, b.id) in self._by_pair for j in b.neighbours))

    def _flags(self, r: int) -> bool:
        """What the screens need of group row r's Brain (read again after each of its Brain
        steps, and before each advance: a caller may have changed it). True if any of it
        changed (the Brain makes new threshold arrays whenever it changes them)."""
        b = self.by_id[self.members[r]]
        if b._links_changed and b._graph_known and b._silence > 0:
            self._links_rows.add(r)  # its next links check (Brain._check_links) is due
        else:
            self._links_rows.discard(r)
        key = (min(b._pending.values()) if b._pending else math.inf,
               max(b._warmup, b._quiet_until), b._silence, b._mu_sq_watch, b._decay,
               b._transient_end)
        last = self._flag_keys.get(r)
        if (last is not None and last[0] == key[0] and last[1] == key[1]
                and last[2] == key[2] and last[3] is key[3] and last[4] == key[4]
                and last[5] == key[5]):
            return False
        self._flag_keys[r] = key
        self._pend[r], self._isol_from[r], self._silence[r] = key[0], key[1], key[2]
        self._mu2[r] = b._mu_sq_watch
        self._mu_c[r] = b._mu_c
        self._mu_a[r] = b._mu_a
        self._watch[r] = b._watch
        self._decay[r] = b._decay
        self._tr_end[r] = b._transient_end
        if b._self != r:
            raise AssertionError(f"robot {b.id}: own block {b._self}, row {r}")
        return True

    def _summarise_flags(self) -> None:
        """The screens' constants, from the rows' flags: which robots always step by their
        Brains, when the next resize is due, the thresholds in force."""
        group = self.group
        always = [self.row[k] for r, k in enumerate(self.members) if not group[r]]
        always += [self.row[b.id] for b in self.brains if b.id not in self.index]
        self._always = sorted(always)
        g = np.flatnonzero(group)
        self._pend_min = float(self._pend[g].min()) if g.size else math.inf
        self._gmask2 = None if group.all() else np.repeat(group, self.m).reshape(self.m, self.m)
        sil = self._silence[g]
        on = sil[sil > 0]
        self._sil_any = bool(on.size)
        self._sil = float(on.min()) if on.size else 0.0  # the shortest: the screen is wide
        self._sil_next = -math.inf  # when the silence screen looks next
        # Links down (Brain._check_links, with the graph): a neighbour not heard from
        # directly for close to silence_s.
        dsil = [b._silence for b in (self.by_id[self.members[r]] for r in g.tolist())
                if b._graph_known and b._silence > 0]
        self._dir_any = bool(dsil)
        self._dir_sil = min(dsil) if dsil else 0.0  # the shortest: the screen is wide
        self._dir_next = -math.inf
        # Local fault test: rows still unnoticed (nan t_fault) and batched.
        unnoticed = group & np.isnan(self.TF)
        lt = self._lt_sq
        self._lf_lo_sum = lt * (1.0 - 2.0 * _LOCAL_SCREEN)
        self._lf_lo = np.where(unnoticed, self._lf_lo_sum / self.dim, math.inf)[:, None]
        self._lf_hi = lt * (1.0 + 2.0 * _LOCAL_SCREEN)
        self._n_unnoticed = int(unnoticed.sum())
        # Rows that noticed a local fault: (17)-(18) run for them (batched ones only: the
        # Brains do it for the others).
        self._faulted_rows = np.flatnonzero(group & ~np.isnan(self.TF)).tolist()
        self._whole = self._full and bool(group.all())
        self._mu_until = -math.inf  # the residual screen's thresholds, remade at the next step

    def _screen_thresholds(self, t: float) -> None:
        """mu^2 (1 - _SCREEN) for the batched rows that run (24) at t (+inf elsewhere),
        valid until ``_mu_until``: past the transient of (28) they are constant; within it
        mu falls with time, so its value at the end of the next half second is a lower
        bound until then (a screen may be low, never high)."""
        group = self.group
        live = group & (self._isol_from <= t)
        later = self._isol_from[group & (self._isol_from > t)]
        until = float(later.min()) if later.size else math.inf
        if t < float(self._tr_end[group].max(initial=-math.inf)):
            horizon = t + 0.5
            mu = self._mu_c + self._mu_a * np.exp(-self._decay * horizon)[:, None]
            mu2 = np.where(self._watch, mu * mu, math.inf)
            mu2 = np.where((self._tr_end > t)[:, None], mu2, self._mu2)
            until = min(until, horizon)
        else:
            mu2 = self._mu2
        lo = (1.0 - _SCREEN) / self.dim
        self._mu2lo = np.where(live[:, None], mu2 * lo, math.inf)[:, :, None]
        self._mu_live = bool(live.any())
        self._mu_until = until

    def refresh(self) -> None:
        """Read the Brains' decision state again before an advance (a caller may have
        changed it: ``Brain.drop``, a fork's resize policy, ``Brain.expect``)."""
        self._params()
        if any(bool(self.group[r]) != self._fits(self.by_id[k])
               for r, k in enumerate(self.members)):
            self._regroup()
            return
        for r in np.flatnonzero(self.group).tolist():
            self._flags(r)
        self._checked[:] = -2
        self._ver_seen = None
        self._summarise_flags()

    def decisions(self) -> list[tuple[object, ...]]:
        """What a caller can change of the Brains' decisions between two steps (a recorder
        that calls ``force_isolation``, ``drop``, ``expect``): compared before and after,
        a change makes the batch read the Brains again (:meth:`refresh`)."""
        return [(b._verdicts, len(b.isolated), len(b._pending), len(b.expected),
                 len(b.suspects), b.excluded_at, b.members, b.neighbours)
                for b in self.brains]

    def _pull(self, r: int) -> None:
        """Row r's Brain's arithmetic state into the arrays (its estimate is in _rec)."""
        b = self.by_id[self.members[r]]
        self.U[r] = b.U
        self.R[r] = b.last_residual
        self.Z[r] = b._z
        self.EF[r] = b._e_filt
        self.EI[r] = b._e_int
        self.PR[r] = b._phi_raw
        self.PH[r] = b.phi_hat
        self.TF[r] = math.nan if b.t_fault is None else b.t_fault

    def _push(self, r: int) -> None:
        """The arrays' state of row r into its Brain, exactly (before its Brain steps, and
        for whoever reads the brains)."""
        b = self.by_id[self.members[r]]
        rec = self._rec
        b.y_hat = rec.y[r]
        b.U = self.U[r].copy()
        b.last_residual = self.R[r]
        b._z = self.Z[r].tolist()
        b._e_filt = self.EF[r].tolist()
        b._e_int = self.EI[r].copy()
        b._phi_raw = self.PR[r].copy()
        b.phi_hat = self.PH[r]
        tf = float(self.TF[r])
        b.t_fault = None if math.isnan(tf) else tf
        b.heard.update(zip(self.members, rec.h[r].tolist(), strict=True))
        direct = b._direct
        for link in self._slot_links[r]:
            if link is not None:
                got = self._current(link)
                if got is not None:
                    msg = self._message(got, link.src)
                    links = msg.links
                    if links:
                        if b.links.get(link.src) != links:
                            b._links_changed = True  # as Brain._listen notes it
                        b.links[link.src] = links
                    # The neighbour's own heartbeat as it came from it (Brain._listen):
                    # the newest estimate on a link carries the newest, so it is the maximum.
                    j, hb = link.src, msg.heard
                    if j in msg.members and len(hb) == len(msg.members):
                        own = hb[msg.members.index(j)]
                        if own > direct.get(j, -math.inf):
                            direct[j] = own

    def sync(self, light: bool = False) -> None:
        """Write the group's state into its brains. ``light``: only what is an array (y_hat,
        U, the residuals, phi_hat) and t_fault, as views: what recorders read each step."""
        rec = self._rec
        for r in np.flatnonzero(self.group).tolist():
            if light:
                b = self.by_id[self.members[r]]
                b.y_hat = rec.y[r]
                b.U = self.U[r]
                b.last_residual = self.R[r]
                b.phi_hat = self.PH[r]
                tf = float(self.TF[r])
                b.t_fault = None if math.isnan(tf) else tf
            else:
                self._push(r)

    def team_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None:
        """Every brain's phi_hat, residuals, y_hat and U after the step, as the batch's
        arrays (id order), when every robot holds every member and is in the group (what
        RunTrace.team_step reads, without writing them into the brains); None otherwise."""
        if not self._whole:
            return None
        return self.PH, self.R, self._rec.y, self.U

    def phi_hat(self, robot: int) -> FloatArray:
        r = self.index.get(robot)
        return self.PH[r] if r is not None and self.group[r] else self.by_id[robot].phi_hat

    # ---------------------------------------------------------------- the step
    def step(self, k: int, t: float, xm: FloatArray, u: FloatArray,
             isolations: list[Isolation], resizes: list[Resize], notes: list[Note]) -> None:
        """Step every robot from ``t = k dt`` on the measurements ``xm`` (plant rows, id
        order): their inputs into ``u``, their decisions onto the lists, their estimates
        published for step k + 1."""
        dt = self.dt
        if self._lossy:
            self._deliver(k)
        self._delivered = k
        if self._used_maps is not None:
            self._update_used(k)
        if k >= self._absent_at or self._presence_changed:
            self._presence_changed = False
            self._slots()  # a neighbour heard from for the first time
        rec = self._used = self._rec
        Y, H = rec.y, rec.h
        m, d, width = self.m, self.dim, self._width
        diag = m + 1
        dyn: list[int] = list(self._lonely)  # member rows whose Brains step this time

        Yg, Hg = self._receive(k, rec, dyn)

        # Heartbeats: the element-wise maximum with the neighbours', then the own one.
        if Hg is not None:
            Hn = np.maximum(H, Hg[:, 0])
            for s in range(1, width):
                np.maximum(Hn, Hg[:, s], out=Hn)
        else:
            Hn = H.copy()
        Hn.reshape(-1)[::diag] = t + dt

        # (13), the feed-forward of a block of steps at a time (the Reference's values)
        q = k - self._ff_k0
        if not 0 <= q < len(self._ff):
            self._ff_k0, q = k, 0
            self._ff = self.reference.feedforward_block(
                [s * dt for s in range(k, k + _FF_BLOCK)], self.members)
        XH = Y + self.U
        UH = self._ff[q] - self._kc * XH
        UN = UH.reshape(-1, d)[::diag]
        # (16)-(18)
        xg = xm if self._full else xm.take(self._mrows, 0)
        E = xg - self.Z
        EF = self.EF + self._a_ef * (E - self.EF)
        Z = (self.Z + dt * UN) + self._dtK * E
        TF = self.TF
        if self._n_unnoticed and t >= self._warmup:
            TF = self._local_screen(t, EF, TF, dyn)
        if self._faulted_rows:
            EI, PR, PH, uo = self._accommodate(E, UN)
        else:
            EI, PR, PH, uo = self.EI, self.PR, self.PH, UN

        # (22): the consensus, a left fold over the neighbours, then the own block.
        R = self._consensus(Y, Yg)
        R.reshape(-1, d)[::diag] += xg - XH.reshape(-1, d)[::diag]
        self._screens(t, R, Hn, Hg, dyn)

        Yn = Y + self._kodt * R
        Un = self.U + dt * UH
        if self._full:
            u[:] = uo
        else:
            u[self._mrows] = uo
        self.robot_steps += self.n
        objs: dict[int, EstimateLike] = {}
        ver = rec.ver
        regroup = False
        if dyn or self._always:
            rows = set(self._always)
            group = self.group
            mrows = self._mrows
            rows.update(int(mrows[r]) for r in dyn if group[r])
            if dyn:
                # Fresh arrays for the rows the Brains replace (the old ones may be held).
                EI, PR, PH, TF = EI.copy(), PR.copy(), PH.copy(), TF.copy()
            regroup, ver = self._brain_steps(sorted(rows), k, t, xm, u,
                                             (Yn, Hn, Un, R, Z, EF, EI, PR, PH, TF), objs, ver,
                                             isolations, resizes, notes)
        self.U, self.R, self.Z, self.EF = Un, R, Z, EF
        self.EI, self.PR, self.PH = EI, PR, PH
        self.TF = TF
        if self._flags_changed or self._group_changed:
            if self._group_changed:
                self._slots()
            self._group_changed = self._flags_changed = False
            self._summarise_flags()
        new = _Step(self.members, self.index, Yn, Hn, ver, objs)
        self._rec = new
        self._published = k + 1
        self._transmit(new, k + 1, t + dt)
        if regroup:
            self._regroup()

    def _receive(self, k: int, rec: _Step, dyn: list[int]
                 ) -> tuple[FloatArray | None, FloatArray | None]:
        """What the neighbours sent, all slots at once: step k's estimates (ideal links), or
        the newest each netem link delivered, as (m, width, m, d) and (m, width, m) arrays
        (None: no robot has heard from a neighbour yet); new versions checked."""
        width = self._width
        if self._lossy:
            Y, H = rec.y, rec.h
            for ln in self.links:
                if ln.ideal and k >= ln.from_step:
                    r = rec.index.get(ln.src)
                    if r is not None and ln.src not in rec.objs:
                        self._ry[ln.index] = Y[r]
                        self._rh[ln.index] = H[r]
                        self._rv[ln.index] = rec.ver[r]
                    else:
                        ln.cur = rec
                        self._load_link(ln)
            if not width:
                return None, None
            self._check(self._rv.take(self._lidx), dyn)
            return self._ry.take(self._lidx, 0), self._rh.take(self._lidx, 0)
        if not width:
            return None, None
        if rec.ver is not self._ver_seen or self._recheck:
            self._check(rec.ver.take(self._nidx), dyn)
            self._ver_seen = rec.ver
        return rec.y.take(self._nidx, 0), rec.h.take(self._nidx, 0)

    def _local_screen(self, t: float, EF: FloatArray, TF: FloatArray,
                      dyn: list[int]) -> FloatArray:
        """The local fault test of the unnoticed rows on the screen: rows clear of it by the
        Brain's margin are decided here (t_fault set: TF, a new array), rows too close to
        call go to their Brains."""
        # |e_f|^2 >= lt^2 (1 - 2 screen) needs some e_c^2 >= that / dim: then the sum.
        near = np.greater_equal(EF * EF, self._lf_lo)
        if True not in near.reshape(-1).tolist():
            return TF
        noticed = []
        for r in np.flatnonzero(near.any(axis=1)).tolist():
            ef2 = 0.0
            for v in EF[r].tolist():
                ef2 += v * v  # the Brain's own sum (Brain._local_fault)
            if ef2 > self._lf_hi:
                noticed.append(r)  # (18) from now on, as the Brain would
            elif ef2 >= self._lf_lo_sum:
                dyn.append(r)  # too close to call here: the Brain's own test
        if noticed:
            TF = TF.copy()
            TF[noticed] = t
            for r in noticed:  # what its Brain holds from now on (readers watch it)
                self.by_id[self.members[r]].t_fault = t
            self._flags_changed = True
            self._faulted_rows = sorted(set(self._faulted_rows) | set(noticed))
        return TF

    def _consensus(self, Y: FloatArray, Yg: FloatArray | None) -> FloatArray:
        """(22) without the own block: a left fold over the neighbours' estimates in id
        order, then ``- |N_i| ^i y_hat`` (Brain._consensus's operations, in its order)."""
        if Yg is None:
            return np.zeros_like(Y)
        width = self._width
        tot = Yg[:, 0]
        if self._uniform:
            for s in range(1, width):
                tot = tot + Yg[:, s]
            out: FloatArray = tot - self._deg_scalar * Y
            return out
        for s in range(1, width):
            tot = np.where(self._valid_cols[s], tot + Yg[:, s], tot)
        out = tot - self._deg * Y
        return out

    def _screens(self, t: float, R: FloatArray, Hn: FloatArray, Hg: FloatArray | None,
                 dyn: list[int]) -> None:
        """The rows whose Brains must step at t onto ``dyn``: a residual near its threshold
        (24'), a member close to silence, a link that may be down, a links change to take
        in, a resize due."""
        dt = self.dt
        if t >= self._mu_until:
            self._screen_thresholds(t)
        if self._mu_live:
            # ||r_k||^2 >= mu_k^2 needs some component with r_c^2 >= mu_k^2 / dim.
            over = np.greater_equal(R * R, self._mu2lo)
            if True in over.reshape(-1).tolist():
                dyn.extend(np.flatnonzero(over.any(axis=(1, 2))).tolist())
        if self._sil_any and t >= self._sil_next:
            # A batched robot's heartbeats only grow (the maximum of its own and what it
            # hears), so its oldest one tells when the next silence could start.
            oldest = (Hn if self._gmask2 is None
                      else np.where(self._gmask2, Hn, math.inf)).min(axis=1)
            limit = t - self._sil + _SILENCE_MARGIN
            late = np.flatnonzero(oldest < limit).tolist()
            if late:
                dyn.extend(late)
                self._sil_next = t + dt
            else:
                self._sil_next = float(oldest.min()) + self._sil - _SILENCE_MARGIN
        if self._dir_any and t >= self._dir_next:
            self._links_screen(t, Hg, dyn)
        if self._links_rows:
            # A links change to take in at its Brain's first links check (after warmup).
            isol_from = self._isol_from
            dyn.extend(r for r in self._links_rows if t >= isol_from[r])
        if t + dt + 1e-6 >= self._pend_min:
            dyn.extend(np.flatnonzero(self.group & (self._pend <= t + dt + 1e-6)).tolist())

    def _links_screen(self, t: float, Hg: FloatArray | None, dyn: list[int]) -> None:
        """Rows that may find a link down at t (Brain._check_links: a neighbour heard of
        only through others for silence_s) step by their Brains: those with a neighbour
        whose own heartbeat, as it came directly (the newest estimate on its link carries
        the newest), is within the margin of silence_s old. Such heartbeats only grow, so
        the oldest one tells when to look next."""
        dmin = self._absent_direct
        if Hg is not None:
            m, w = Hg.shape[0], Hg.shape[1]
            own = Hg[np.arange(m)[:, None], np.arange(w)[None, :], self._nidx]  # (m, w)
            dmin = np.minimum(np.where(self._watched, own, math.inf).min(axis=1), dmin)
        late = np.flatnonzero(dmin < t - self._dir_sil + _SILENCE_MARGIN).tolist()
        if late:
            dyn.extend(late)
            self._dir_next = t + self.dt
        else:
            self._dir_next = float(dmin.min()) + self._dir_sil - _SILENCE_MARGIN

    def _accommodate(self, E: FloatArray, UN: FloatArray
                     ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(17)-(18) and (15) for the rows that noticed a local fault (a few), on Python
        floats as the Brain's element-wise numpy: e_int += dt e; phi_raw = G^-1 (e + K
        e_int); phi_hat += alpha (phi_raw - phi_hat); u = u_nom - phi_hat. New arrays (the
        old ones may be held by a Brain or a message)."""
        dt, ginv, K, a = self.dt, self._ginv, self._K, self._a_phi
        EI, PR, PH, uo = self.EI.copy(), self.PR.copy(), self.PH.copy(), UN.copy()
        for r in self._faulted_rows:
            e = E[r].tolist()
            ei = [x + dt * y for x, y in zip(EI[r].tolist(), e, strict=True)]
            pr = [ginv * (y + K * x) for x, y in zip(ei, e, strict=True)]
            ph = [p + a * (q - p) for p, q in zip(PH[r].tolist(), pr, strict=True)]
            EI[r], PR[r], PH[r] = ei, pr, ph
            uo[r] = [x - y for x, y in zip(UN[r].tolist(), ph, strict=True)]
        return EI, PR, PH, uo

    def _check(self, got: IntArray, dyn: list[int]) -> None:
        """The estimate versions the group robots receive: each new one checked once
        (:meth:`_compatible`); a robot with one it cannot take steps by its Brain."""
        self._recheck = False
        diff = (got != self._checked) & self._watched
        if True not in diff.reshape(-1).tolist():
            return
        for r, s in zip(*np.nonzero(diff), strict=True):
            r, s = int(r), int(s)
            link = self._slot_links[r][s]
            vid = int(got[r, s])
            b = self.by_id[self.members[r]]
            if link is None or vid < 0 or self._current(link) is None:
                dyn.append(r)  # nothing from this neighbour yet: its Brain leaves it out
                self._recheck = True
            elif self._compatible(b, vid):
                self._checked[r, s] = vid
                links = self._versions[vid].links
                if links:
                    if b.links.get(link.src) != links:
                        # What Brain._listen notes: the components follow at the step's
                        # links check (Brain._check_links), which its Brain then runs.
                        b._links_changed = True
                        if b._graph_known and b._silence > 0:
                            self._links_rows.add(r)
                    b.links[link.src] = links  # what Brain._listen records
            else:
                dyn.append(r)
                self._recheck = True

    def _brain_steps(self, rows: list[int], k: int, t: float, xm: FloatArray, u: FloatArray,
                     arrays: tuple[FloatArray, ...], objs: dict[int, EstimateLike],
                     ver: IntArray, isolations: list[Isolation], resizes: list[Resize],
                     notes: list[Note]) -> tuple[bool, IntArray]:
        """The robots of plant rows ``rows`` (id order) step by their Brains; the results
        of the group's replace the batch's in ``arrays`` (the step's new state). Returns
        whether the group must be remade (some robot's members, neighbours or standing
        changed), and the rows' versions (``ver``, or a new array if one changed)."""
        Yn, Hn, Un, R, Z, EF, EI, PR, PH, TF = arrays
        regroup = False
        members, index, group = self.members, self.index, self.group
        fresh = False  # ver copied already
        for p in rows:
            b = self.brains[p]
            r = index.get(b.id)
            in_group = r is not None and bool(group[r])
            parked = b.excluded_at is not None or b.cut
            if parked:
                # A parked Brain's step reads nothing but its neighbours' verdicts (it
                # passes them on: Brain._relay) and returns u = 0 and its estimate, which
                # does not change while it is parked: with the same verdicts in its inbox
                # as at its last step, that step is its last one again.
                seen = self._inbox_versions(b)
                last = self._parked.get(b.id)
                if last is not None and last[0] == seen:
                    self.parked_steps += 1
                    u[p] = 0.0
                    est = last[1]
                    objs[b.id] = est
                    if r is not None and est.members == members:
                        Yn[r] = est.y_hat
                        Hn[r] = est.heard
                    continue
            if in_group:
                assert r is not None
                self._push(r)
            res: StepResult = b.step(t, xm[p], _Inbox(self, self._into[b.id]))
            self.brain_steps += 1
            u[p] = res.u
            if parked:
                if _frozen(b):
                    self._parked[b.id] = (seen, res.estimate)
                else:
                    self._parked.pop(b.id, None)
            if res.isolations:
                isolations.extend(res.isolations)
            if res.resizes:
                resizes.extend(res.resizes)
            if res.notes:
                notes.extend(res.notes)
            if res.neighbours_changed:
                self.listen(b.id, b.neighbours, k + 2)
                regroup = True
            est = res.estimate
            vid = self._robot_version(b.id, est)
            if r is not None:
                if ver[r] != vid:
                    if not fresh:
                        ver, fresh = ver.copy(), True
                    ver[r] = vid
                if est.members == members:
                    Yn[r] = est.y_hat
                    Hn[r] = est.heard
            fits = r is not None and self._fits(b)
            if fits:
                assert r is not None
                Un[r] = b.U
                R[r] = b.last_residual
                Z[r] = b._z
                EF[r] = b._e_filt
                EI[r] = b._e_int
                PR[r] = b._phi_raw
                PH[r] = b.phi_hat
                if math.isnan(TF[r]) != (b.t_fault is None):
                    self._flags_changed = True  # it noticed a local fault in this step
                TF[r] = math.nan if b.t_fault is None else b.t_fault
                if self._flags(r):
                    self._flags_changed = True
                self._checked[r] = -2
                self._recheck = True
                if not in_group:
                    group[r] = True  # its open decisions are settled: back into the batch
                    self._group_changed = True
            else:
                objs[b.id] = est
                if in_group:
                    assert r is not None
                    group[r] = False  # a decision open for some steps: its Brain steps it
                    self._group_changed = True
                    if not (_batchable(b) and b.members == members):
                        regroup = True  # its members or standing changed
        return regroup, ver

    def _inbox_versions(self, b: Brain) -> tuple[int, ...]:
        """The versions (members, verdicts, links) of what Brain b's neighbours' estimates
        in its inbox carry now (-1: none yet)."""
        out = []
        for j in b.neighbours:
            link = self._by_pair.get((j, b.id))
            rec = None if link is None else self._current(link)
            if rec is None:
                out.append(-1)
                continue
            obj = rec.objs.get(j)
            out.append(self._robot_version(j, obj) if obj is not None
                       else int(rec.ver[rec.index[j]]))
        return tuple(out)

    def _regroup(self) -> None:
        """Remake the group (after a resize, healing, or a change made by a caller) from
        every robot's newest estimate."""
        rec = self._rec
        for r in np.flatnonzero(self.group).tolist():
            if self.members[r] not in rec.objs:  # one that left the group holds its own
                self._push(r)
        self._form([self._message(rec, i) for i in self.ids])

    def stats(self) -> dict[str, Any]:
        """What ran: the robot-steps done by the batch and by the Brains."""
        return {"path": "batch", "robot_steps": self.robot_steps,
                "brain_steps": self.brain_steps, "parked_steps": self.parked_steps,
                "regroups": self.regroups}


def _batchable(b: Brain) -> bool:
    """Whether the batch can hold Brain b's arithmetic state at all."""
    return b.excluded_at is None and not b.cut and not b.expected and not b.rejoined


def _frozen(b: Brain) -> bool:
    """Whether parked Brain b's next step, with the same verdicts in its inbox, is its last
    one again: it is parked and does not relay (Brain._relay: an excluded robot under
    'agreement' keeps its observer running while the verdicts it knows name other robots;
    a wider test than the Brain's, which also asks them to be members), nor listens (a
    robot cut off by links known down: Brain._cut_step)."""
    if b.excluded_at is None and not b.cut:
        return False
    if b.excluded_at is not None and b._agreement:
        return not any(l != b.id for l in b.known)
    # Cut off by links known down, it keeps its heartbeat and listens (Brain._cut_step).
    return b.excluded_at is not None or not b.listens_while_cut()


def _must_step(b: Brain) -> bool:
    """Whether Brain b's next step may change a decision whatever the residuals do: a streak
    of (24') running, a suspicion open, a link down (it may come back: Brain._check_links),
    or under 'agreement' an isolation or verdict it has not settled (every one that
    :meth:`Brain._agree` would look at)."""
    if b._streaking or b.suspects or b.links_down:
        return True
    if b._agreement:
        if b.id in b.known:
            return True
        index, pending, unconfirmed = b._index, b._pending, b.unconfirmed
        for l in (*b.isolated, *b.suspects, *b.known):
            if l != b.id and l in index and l not in pending and l not in unconfirmed:
                return True
    return False


def _first(row: tuple[str, tuple[int, ...]]) -> str:
    return row[0]
