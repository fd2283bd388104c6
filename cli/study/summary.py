"""The run summary: one JSON-ready dict, the same for every run mode, and its readable form."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from fdir.agents.brain import COMM_CAUSES
from fdir.agents.params import CalibratedThresholds
from fdir.agents.topology import Topology
from fdir.cli.engine.result import RunResult, expected_faulty, healthy_ids, task_errors
from fdir.cli.scenario.model import Scenario, overloads_of
from fdir.cli.study.calibrate import after_teams
from fdir.netem.emulator import message_totals
from fdir.netem.load import tail_drop_problem

#: ``fdir run``'s exit codes (also ``exit_code`` in the summary). 1 and 2 are errors (the run
#: could not be done, bad input).
EXIT_CLEAN = 0
EXIT_DISAGREE = 3  # the healthy robots ended with different member lists
EXIT_NOT_CLEAN = 4  # they agree, but something went wrong (see ``problems``)

_UNDETECTABLE_WHY = {
    "sensor_bias": (
        "a constant sensor bias b cannot be told from a healthy robot b away: x + b obeys "
        "dx/dt = u and is measured exactly, so no residual and no local observer sees it; "
        "the robot settles b away from its slot"
    ),
}


def summarise(sc: Scenario, res: RunResult, mode: str = "inprocess") -> dict[str, Any]:
    """The run's summary (JSON-ready): what was decided, against what the faults asked for,
    and whether the run was clean (``exit_code``, ``problems``, each problem saying why)."""
    faulty, healthy = _parties(sc)
    isolations = [
        {"by": d.by, "robot": d.robot, "t": round(d.t, 6), "cause": d.cause,
         "fault": "communication" if d.cause in COMM_CAUSES else "motion"}
        for d in res.isolations
    ]
    graph = _graph(sc, res, healthy)
    false_alarms = _false_alarms(isolations, faulty, graph)
    found = {(d.by, d.robot) for d in res.isolations}
    missed = [[h, f] for h in healthy for f in faulty if h != f and (h, f) not in found]
    centroid_rms, formation_rms = task_errors(sc, _as_seen_by(res, graph, healthy))
    finals = {i: tuple(res.final_members[i]) for i in healthy if i not in graph["cut_off"]}
    sets = sorted({m for m in finals.values()})
    hset = set(healthy)
    # A healthy robot dropped by a healthy one: a wrong exclusion.
    wrong = sorted({(r.by, r.removed) for r in res.resizes
                    if r.removed in hset and r.by in hset and r.removed not in graph["cut_off"]})
    notes = [{"by": n.by, "kind": n.kind, "robots": list(n.robots), "t": round(n.t, 6)}
             for n in res.notes]
    excluded_told = sorted({n.by for n in res.notes if n.kind == "excluded"})
    started_faults = [f for f in sc.faults if f.t_start < sc.duration]
    undetectable = [
        {"robot": f.robot, "kind": f.kind.value, "t_start": f.t_start,
         "why": _UNDETECTABLE_WHY.get(f.kind.value, "the scheme cannot see this fault")}
        for f in started_faults if sc.expect(f) == "undetectable"
    ]
    lateness = _lateness(sc, res)
    problems = _problems(sc, res, faulty, healthy, finals, graph, false_alarms, missed, wrong,
                         excluded_told, undetectable) + _not_kept_up(sc, lateness)
    agree = len(sets) <= 1
    code = (EXIT_DISAGREE if not graph["members_agree_within_components"] else
            EXIT_NOT_CLEAN if problems else EXIT_CLEAN)
    outcome = ("disagree" if code == EXIT_DISAGREE else "not_clean" if problems else "clean")
    return {
        "scenario": sc.name,
        "mode": mode,
        "seed": res.seed,
        "robots": list(res.ids),
        "topology": sc.team.topology.value,
        "plant": sc.plant.summary(),
        "dim": sc.dim,
        "duration_s": sc.duration,
        "dt_s": sc.dt,
        "thresholds": res.thresholds_source,
        "faults": [
            {
                "robot": f.robot,
                "kind": f.kind.value,
                "t_start": f.t_start,
                "t_end": f.t_end,
                "expect": sc.expect(f),
            }
            for f in sc.faults
        ],
        "isolations": isolations,
        "resizes": [
            {"robot": r.by, "removed": r.removed, "t": round(r.t, 6), "members": list(r.members)}
            for r in res.resizes
        ],
        "false_alarms": false_alarms,
        "missed": missed,
        "detection_latency": _detection(sc, res, faulty, healthy),
        "resize_policy": sc.detection.resize,
        "final_members": {str(i): list(res.final_members[i]) for i in healthy},
        "members_agree": agree,
        "member_sets": [list(m) for m in sets],
        "wrong_exclusions": [[b, r] for b, r in wrong],
        "communication_faults": _communication_faults(res),
        "excluded_told": excluded_told,
        "cut_off": graph["cut_off"],
        "notes": notes,
        "graph": graph,
        "undetectable": undetectable,
        "outcome": outcome,
        "problems": problems,
        "hints": ([h.text() for h in silence_hints(sc, false_alarms, graph)]
                  + _cut_hints(sc, graph)),
        "exit_code": code,
        "thresholds_after_resize": _after_resize(sc, res, healthy),
        "task_error": {
            "window_s": 20.0,
            "centroid_rms": round(centroid_rms, 6),
            "formation_rms": round(formation_rms, 6),
        },
        "phi_hat_rms": _phi_rms(sc, res),
        "links": res.link_counters,
        "messages": message_totals(res.link_counters),
        **lateness,
        "wall_s": round(res.wall_s, 4),
        "rtf": round(sc.duration / res.wall_s, 2) if res.wall_s > 0 else None,
        # Which path stepped the team: in process the batch or the reference (and how many
        # robot-steps the batch left to the Brains); the processes always run each Brain.
        "engine": dict(res.engine) if res.engine else {"path": "processes"},
    }


def _engine_text(engine: dict[str, Any] | None) -> str:
    """Which in-process path ran (cli/engine/batch.py), for the wall-time line."""
    if not engine or engine.get("path") == "processes":
        return ""
    if engine.get("path") == "batch":
        steps, brain = engine.get("robot_steps", 0), engine.get("brain_steps", 0)
        share = f"{100 * brain / steps:.1f} %" if steps else "none"
        return (f", batch path ({share} of the robot-steps by their Brains; "
                "--reference for each Brain alone)")
    return f", reference path ({engine.get('why', '')})"


def _as_seen_by(res: RunResult, graph: dict[str, Any], healthy: list[int]) -> RunResult:
    """``res`` with the team over time as the healthy robot of the largest component sees
    it (the task error's team), when the usual reference (the lowest healthy id) ended cut
    off: a parked robot's member list is no team."""
    ref = min(healthy) if healthy else None
    if ref is None or ref not in graph["cut_off"]:
        return res
    comps: list[list[int]] = [[h for h in c if h in healthy and h not in graph["cut_off"]]
                              for c in graph["components"]]
    comps = [c for c in comps if c]
    if not comps:
        return res
    other = min(max(comps, key=lambda c: (len(c), -min(c))))
    team = [(0.0, res.ids)] + [(z.t, z.members) for z in res.resizes if z.by == other]
    return dataclasses.replace(res, team_members=team)


def _parties(sc: Scenario) -> tuple[list[int], list[int]]:
    """(faulty, healthy): the robots whose faults the scheme should isolate (and that start
    within the run: one scheduled after its end cannot be missed), and the others."""
    started = {f.robot for f in sc.faults if f.t_start < sc.duration}
    faulty = [r for r in expected_faulty(sc) if r in started]
    healthy = sorted(set(healthy_ids(sc)) | (set(expected_faulty(sc)) - started))
    return faulty, healthy


def _false_alarms(isolations: list[dict[str, Any]], faulty: list[int],
                  graph: dict[str, Any]) -> list[dict[str, Any]]:
    """Isolations of robots that are not faulty. Not counted: a communication fault of a
    robot cut off from the team (no neighbour left: it parks), or in another component of
    the graph than the robot that isolated it (unreachable, not silent): that is the cut,
    reported as such."""
    where = {r: n for n, comp in enumerate(graph["components"]) for r in comp}
    out = []
    for d in isolations:
        if d["robot"] in faulty:
            continue
        if d["fault"] == "communication" and (
                d["robot"] in graph["cut_off"]
                or where.get(d["robot"], -1) != where.get(d["by"], -2)):
            continue
        out.append(d)
    return out


def _detection(sc: Scenario, res: RunResult, faulty: list[int],
               healthy: list[int]) -> dict[str, dict[str, Any]]:
    """Per faulty robot: how long after its fault the healthy robots isolated and dropped it."""
    detection: dict[str, dict[str, Any]] = {}
    hset = set(healthy)
    for f in faulty:
        t0 = min(x.t_start for x in sc.faults if x.robot == f)
        times = [d.t - t0 for d in res.isolations if d.robot == f and d.by in hset]
        if times:
            detection[str(f)] = {
                "first_s": round(min(times), 3),
                "last_s": round(max(times), 3),
                "by": len(times),
            }
        drops = [r.t - t0 for r in res.resizes if r.removed == f and r.by in hset]
        if drops and str(f) in detection:
            detection[str(f)] |= {
                "resized_first_s": round(min(drops), 3),
                "resized_last_s": round(max(drops), 3),
                "resized_by": len(drops),
                # From the last healthy robot's own isolation to the last healthy resize.
                "resize_after_last_isolation_s": round(max(drops) - max(times), 3),
            }
    return detection


def _communication_faults(res: RunResult) -> dict[str, dict[str, Any]]:
    """Communication faults (silence, liveliness), whoever they hit."""
    comm: dict[str, dict[str, Any]] = {}
    for d in res.isolations:
        if d.cause in COMM_CAUSES:
            c = comm.setdefault(str(d.robot), {"by": [], "causes": []})
            c["by"].append(d.by)
            if d.cause not in c["causes"]:
                c["causes"].append(d.cause)
    return comm


def _phi_rms(sc: Scenario, res: RunResult) -> dict[str, list[float]]:
    phi_rms: dict[str, list[float]] = {}
    for robot, (t_from, err) in res.phi_err.items():
        k0 = round(t_from / sc.dt)
        seg = err[k0:]
        seg = seg[~np.isnan(seg).any(axis=1)]
        if len(seg):
            phi_rms[str(robot)] = [round(float(v), 6) for v in np.sqrt(np.mean(seg**2, axis=0))]
    return phi_rms


def _problems(sc: Scenario, res: RunResult, faulty: list[int], healthy: list[int],
              finals: dict[int, tuple[int, ...]], graph: dict[str, Any],
              false_alarms: list[dict[str, Any]], missed: list[list[int]],
              wrong: list[tuple[int, int]], excluded_told: list[int],
              undetectable: list[dict[str, Any]]) -> list[str]:
    """What went wrong, each with why where the run shows it."""
    problems: list[str] = []
    sets = sorted({m for m in finals.values()})
    if not graph["members_agree_within_components"]:
        problems.append("healthy robots disagree on the members: "
                        + " vs ".join(str(list(m)) for m in sets))
    elif len(sets) > 1:
        problems.append("the members agree within each component of the cut graph, not "
                        "across it: " + "; ".join(
                            f"{c['robots']} hold {' or '.join(map(str, c['member_sets']))}"
                            for c in graph["holding"]))
    if wrong:
        problems.append("healthy robots excluded: "
                        + ", ".join(f"{b} dropped {r}" for b, r in wrong))
    if false_alarms:
        problems.append(f"{len(false_alarms)} false alarms")
    if missed:
        problems.append(f"{len(missed)} missed isolations" + _why_missed(res, missed, graph))
    unresolved = [h for h in healthy for f in faulty
                  if h != f and f in finals.get(h, ()) and h not in excluded_told]
    if unresolved:
        problems.append("faulty robots still members at healthy robots "
                        + str(sorted(set(unresolved))))
    if graph["cut_off"]:
        problems.append(f"robots {graph['cut_off']} were cut off from the team "
                        "(no neighbour left that they hear)")
    if not graph["connected"]:
        problems.append("the communication graph is cut: components "
                        + ", ".join(str(c) for c in graph["components"])
                        + (f" ({graph['cut_by_text']})" if graph["cut_by_text"] else ""))
    for u in undetectable:
        problems.append(f"robot {u['robot']}: {u['kind']} is undetectable by this scheme")
    full_queues = tail_drop_problem(res.link_counters, overloads_of(sc))
    if full_queues:
        problems.append(full_queues)
    ambiguous = any(n.kind == "ambiguous" for n in res.notes)
    if ambiguous and (missed or len(sets) > 1):
        problems.append("ambiguous detections left unresolved (see notes)")
    half = _half_isolated(res, healthy, graph)
    if half:
        problems.append(half)
    return problems


def _why_missed(res: RunResult, missed: list[list[int]], graph: dict[str, Any]) -> str:
    """Why the missed isolations were missed, where the run says: the faulty robot was in
    another component (unreachable), or the robot's own isolation stayed unconfirmed."""
    where = {r: n for n, comp in enumerate(graph["components"]) for r in comp}
    apart = [(h, f) for h, f in missed
             if f in where and h in where and where[h] != where[f]]
    cut = sorted({h for h, _ in missed if h in graph["cut_off"]})
    why = []
    if apart:
        why.append("unreachable across the cut: " + ", ".join(f"{h} of {f}" for h, f in apart))
    if cut:
        why.append(f"robots {cut} were cut off")
    return f" ({'; '.join(why)})" if why else ""


def _half_isolated(res: RunResult, healthy: list[int], graph: dict[str, Any]) -> str:
    """A robot some healthy robots isolated and others of its component kept as a member at
    the end: say so (the run ends with a fault half-isolated, whatever the fault was meant to
    be). Across a cut, robots cannot agree: not counted (the cut is reported)."""
    hset = set(healthy) - set(graph["cut_off"])
    where = {r: n for n, comp in enumerate(graph["components"]) for r in comp}
    out = []
    for l in sorted({d.robot for d in res.isolations if d.by in hset}):
        same = [h for h in hset if where.get(h, -1) == where.get(l, -2)]
        by = sorted({d.by for d in res.isolations if d.robot == l and d.by in same})
        keep = sorted(h for h in same if h != l and h not in by
                      and l in res.final_members.get(h, ()))
        if by and keep:
            out.append(f"robot {l} isolated by {by} but kept as a member by {keep}")
    return ("half-isolated: " + "; ".join(out)) if out else ""


def _after_resize(sc: Scenario, res: RunResult, healthy: list[int]) -> dict[str, Any]:
    """Which thresholds the smaller teams ran with: their own (after_resize = "calibrate",
    teams of N - 1 ... N - depth), or the full team's, carried over."""
    th = sc.thresholds
    rule = th.after_resize if isinstance(th, CalibratedThresholds) else "carry"
    depth = th.depth_for(len(res.ids)) if isinstance(th, CalibratedThresholds) else 0
    hset = set(healthy)
    reached = sorted({tuple(sorted(set(res.ids) - set(r.members))) for r in res.resizes
                      if r.by in hset}, key=lambda t: (len(t), t))
    own = after_teams(sc) if depth > 0 else set()
    return {
        "rule": rule,
        # Teams of N - 1 ... N - depth that stay connected have thresholds of their own.
        "depth": depth,
        "teams_reached": [list(t) for t in reached],  # the removed robots, per team
        "own_thresholds": [list(t) for t in reached if frozenset(t) in own],
        "carried_over": [list(t) for t in reached if frozenset(t) not in own],
    }


@dataclass(frozen=True)
class SilenceHint:
    """A healthy robot isolated for silence because the network, not the member, is slow:
    robot ``by`` isolated robot ``robot`` at ``t``, ``hops`` hops away, each hop ``per_hop_s``
    (the largest delay plus jitter on the team's links, plus a step), against
    ``[detection] silence_s``. :meth:`text` is the summary's ``hints`` line."""

    by: int
    robot: int
    t: float
    hops: int
    per_hop_s: float
    silence_s: float

    @property
    def stale_s(self) -> float:
        """How old the member's heartbeats are when they arrive: about hops x per hop."""
        return self.hops * self.per_hop_s

    def text(self) -> str:
        return (f"robot {self.by} isolated robot {self.robot} for silence at {self.t:.2f} s: "
                f"it is {self.hops} hops away over the team's links at the end, so its "
                f"heartbeats arrive about {self.hops} x {self.per_hop_s:.2f} s = "
                f"{self.stale_s:.2f} s old, against [detection] silence_s = "
                f"{self.silence_s:g} s; set silence_s above that")


def silence_hints(sc: Scenario, false_alarms: list[dict[str, Any]],
                  graph: dict[str, Any]) -> list[SilenceHint]:
    """Why a healthy robot was isolated for silence, when the network explains it: the
    heartbeats that say a member is alive are relayed hop by hop, so over h hops of delay d
    they are about h (d + jitter + dt) old; when that reaches ``silence_s``, a live member
    looks silent (the paper's experiment at 1000 ms: the line 1-2-3-4 left after robot 5)."""
    silence = sc.detection.silence_s
    if silence <= 0:
        return []
    adj: dict[int, set[int]] = {}
    for a, b in graph["edges"]:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    net = sc.network
    links = [(a, b) for e in graph["edges"] for a, b in ((e[0], e[1]), (e[1], e[0]))]
    per_hop = max((net.settings_for(a, b).delay + net.settings_for(a, b).jitter
                   for a, b in links), default=0.0)
    hints = []
    for d in false_alarms:
        if d["cause"] != "silence":
            continue
        seen, frontier, hops = {d["by"]}, {d["by"]}, 0
        while frontier and d["robot"] not in seen:
            frontier = {n for f in frontier for n in adj.get(f, ()) if n not in seen}
            seen |= frontier
            hops += 1
        if d["robot"] not in seen:
            continue
        hint = SilenceHint(d["by"], d["robot"], d["t"], hops, per_hop + sc.dt, silence)
        if hint.stale_s >= silence:
            hints.append(hint)
    return hints


def _graph(sc: Scenario, res: RunResult, healthy: list[int]) -> dict[str, Any]:
    """The communication graph the run left: the robots still in the team (members at a
    healthy robot, not parked), linked by the links each robot ended with (healing adds
    some) less the links that are down. Connected, or cut: its components, whether the
    healthy robots' member lists agree within each, and what cut it (the exclusions, the
    links down, or both)."""
    topo = sc.topology()
    nbrs = res.final_neighbours or {i: topo.neighbours(i) for i in res.ids}
    cut_noted = sorted({n.by for n in res.notes if n.kind == "cut"})
    told = {n.by for n in res.notes if n.kind == "excluded"}
    hset = set(healthy)
    present = {k for h in healthy for k in res.final_members.get(h, ())}
    nodes = sorted((present - told) | (hset - told))
    node_set = set(nodes)

    def down(a: int, b: int) -> bool:
        net = sc.network
        return net.settings_for(a, b).down or net.settings_for(b, a).down

    linked = {(min(a, b), max(a, b)) for a in nodes for b in nbrs.get(a, ())
              if b in node_set and a != b}
    links_down = sorted(e for e in linked | set(topo.edges) if down(*e))
    edges = frozenset(e for e in linked if e not in links_down)
    comps = Topology(tuple(nodes), edges).components() if nodes else []
    where = {r: n for n, c in enumerate(comps) for r in c}
    # Cut off: a robot that noted a cut and ended alone (no live link left: it parks).
    # Recordings without final neighbours: any robot that noted a cut.
    alone = {c[0] for c in comps if len(c) == 1}
    cut_off = ([i for i in cut_noted if i in alone or not nbrs.get(i)]
               if res.final_neighbours else cut_noted)
    holding = []
    within = True
    for c in comps:
        lists = sorted({tuple(res.final_members[h]) for h in c
                        if h in hset and h not in cut_off})
        within = within and len(lists) <= 1
        holding.append({"robots": [h for h in c if h in hset],
                        "member_sets": [list(m) for m in lists]})
    excluded = sorted({r.removed for r in res.resizes if r.by in hset} - node_set)
    cut_by: dict[str, Any] = {"exclusions": [], "links": []}
    if len(comps) > 1:
        # A link down cuts it when it joins two components. The exclusions cut it when the
        # configured graph less the excluded robots (with the links healing made) is cut
        # among these robots, or when the graph with its links down but every robot in it
        # (the excluded ones too) is whole: then they cut it together with the links.
        design = {e for e in topo.edges if e[0] in node_set and e[1] in node_set} | set(linked)
        cut_by["links"] = [list(e) for e in links_down
                           if e[0] in where and e[1] in where and where[e[0]] != where[e[1]]]
        whole = frozenset(e for e in topo.edges if e not in links_down)
        if len(Topology(tuple(nodes), frozenset(design)).components()) > 1 or (
                excluded and len(Topology(topo.ids, whole).components()) <= 1):
            cut_by["exclusions"] = excluded
    text = []
    if cut_by["exclusions"]:
        text.append(f"cut by the exclusion of robots {cut_by['exclusions']}")
    if cut_by["links"]:
        text.append(("with" if text else "cut by") + " link"
                    + ("s " if len(cut_by["links"]) > 1 else " ")
                    + ", ".join(f"{a}-{b}" for a, b in cut_by["links"]) + " down")
    ref = healthy[0] if healthy else res.ids[0]
    return {
        "heal": sc.team.heal,
        "members": list(res.final_members.get(ref, res.ids)),
        "connected": len(comps) <= 1,
        "components": [list(c) for c in comps],
        "edges": [list(e) for e in sorted(edges)],
        "links_down": [list(e) for e in links_down],
        "cut_off": cut_off,
        "cut_by": cut_by,
        "cut_by_text": " ".join(text),
        "members_agree_within_components": within,
        "holding": holding,
    }


def _cut_hints(sc: Scenario, graph: dict[str, Any]) -> list[str]:
    """What would have kept a cut graph whole."""
    hints = []
    if graph["cut_by"]["exclusions"] and not sc.team.heal:
        hints.append("excluding robots " + str(graph["cut_by"]["exclusions"]) + " cut the "
                     "communication graph: --heal ([team] heal = true) connects the "
                     "neighbours of an excluded robot to each other and keeps it whole")
    if graph["cut_by"]["links"]:
        hints.append("links " + ", ".join(f"{a}-{b}" for a, b in graph["cut_by"]["links"])
                     + " are down and cut the graph: bring them up (fdir net SPEC) or add "
                     "links (--topology)")
    return hints


def _lateness(sc: Scenario, res: RunResult) -> dict[str, Any]:
    """Realtime runs: how late the robots' ticks were, and whether the machine kept up."""
    if not res.lateness:
        return {}
    worst_p99 = max(v[1] for v in res.lateness.values())
    return {
        "lateness_ms": {
            str(i): {"p50": round(v[0] * 1e3, 3), "p99": round(v[1] * 1e3, 3),
                     "max": round(v[2] * 1e3, 3)}
            for i, v in sorted(res.lateness.items())
        },
        # Ticks later than a step: the robots acted on stale data, the loop's delay grew.
        "kept_up": worst_p99 <= sc.dt,
    }


#: How the problem of a realtime run whose ticks ran late begins (tests/_realtime.py looks
#: for it: the one problem a loaded machine alone explains).
NOT_KEPT_UP = "the machine did not keep up"


def _not_kept_up(sc: Scenario, lateness: dict[str, Any]) -> list[str]:
    """A realtime run whose worst robot's p99 tick lateness exceeds one step acted on stale
    data: a problem (exit 4 at least), whatever its decisions were."""
    if lateness.get("kept_up", True):
        return []
    worst = max(v["p99"] for v in lateness["lateness_ms"].values())
    return [f"{NOT_KEPT_UP}: realtime tick lateness p99 {worst:.1f} ms > one step "
            f"({1e3 * sc.dt:g} ms); try a lower --speed or --mode lockstep"]


def render(summary: dict[str, Any]) -> str:
    """A short human summary of :func:`summarise`'s dict."""
    s = summary
    lines = [
        f"scenario {s['scenario']}  mode {s['mode']}  seed {s['seed']}  "
        f"robots {s['robots']}  {s['topology']}  n={s['dim']}  "
        f"{s['duration_s']:g} s at dt={s['dt_s']:g} s  thresholds: {s['thresholds']}",
    ]
    plant = s.get("plant", {"model": "integrator"})
    if plant["model"] != "integrator":
        lines.append(f"plant: {plant['model']} " + ", ".join(
            f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
            for k, v in plant.items() if k != "model"))
    if s["faults"]:
        lines.append("faults:")
        for f in s["faults"]:
            end = "" if f["t_end"] is None else f" until {f['t_end']:g} s"
            lines.append(
                f"  robot {f['robot']}: {f['kind']} from {f['t_start']:g} s{end} "
                f"(expect: {f['expect']})"
            )
    if s["isolations"]:
        lines.append("isolations:")
        for d in s["isolations"]:
            why = {"silence": "  (communication fault: silent)",
                   "liveliness": "  (communication fault: process gone)",
                   "agreement": "  (ambiguous detection, confirmed by the team)"}
            lines.append(f"  t={d['t']:8.2f} s  robot {d['by']} isolates robot {d['robot']}"
                         + why.get(d.get("cause", "residual"), ""))
    else:
        lines.append("isolations: none")
    if s["resizes"]:
        lines.append("resizes:")
    for r in s["resizes"]:
        lines.append(f"  t={r['t']:8.2f} s  robot {r['robot']} drops robot {r['removed']}")
    for f, lat in s["detection_latency"].items():
        lines.append(
            f"robot {f} isolated by {lat['by']} healthy robots, "
            f"{lat['first_s']:.2f} to {lat['last_s']:.2f} s after its fault"
            + (f"; dropped by {lat['resized_by']}, {lat['resized_first_s']:.2f} to "
               f"{lat['resized_last_s']:.2f} s after it ({s['resize_policy']})"
               if "resized_by" in lat else "")
        )
    for n in s["notes"]:
        text = {
            "ambiguous": "suspects robots {r}: silent, maybe cut off behind silent robots",
            "unconfirmed": "its isolation of robot {r} was not confirmed by a majority: kept",
            "excluded": "learnt it was excluded: parked",
            "cut": "cannot reach robots {r}: the graph is cut (unreachable, not silent)",
            "healed": "connected to robots {r} (healing)",
            "rejoined": "counts robots {r} as members again (rejoin rule)",
        }[n["kind"]]
        lines.append(f"  t={n['t']:8.2f} s  robot {n['by']} " + text.format(r=n["robots"]))
    undet = s["undetectable"]
    if s["detection_latency"] or s["missed"] or not undet:
        lines.append(
            f"false alarms: {len(s['false_alarms'])}   missed: {len(s['missed'])}"
            + (f" {s['missed']}" if s["missed"] else "")
        )
    else:
        lines.append(f"false alarms: {len(s['false_alarms'])}")
    for u in undet:
        lines.append(f"undetectable: robot {u['robot']} {u['kind']} from {u['t_start']:g} s, "
                     f"not isolated by design: {u['why']}")
    members = {tuple(v) for v in s["final_members"].values()}
    lines.append("final members: " + ", ".join(str(list(m)) for m in sorted(members))
                 + ("" if s["members_agree"] else "   (THE HEALTHY ROBOTS DISAGREE)"))
    after = s["thresholds_after_resize"]
    if after["teams_reached"]:
        own, carried = after["own_thresholds"], after["carried_over"]
        lines.append(
            "thresholds after a resize: "
            + (f"own for the teams without {own}" if own else "")
            + ("; " if own and carried else "")
            + (f"carried over from the full team for the teams without {carried}"
               if carried else "")
            + (f" ([thresholds] after_resize = {after['rule']!r})"))
    g = s["graph"]
    if not g["connected"]:
        lines.append("communication graph cut: components "
                     + ", ".join(str(c) for c in g["components"])
                     + (f", {g['cut_by_text']}" if g.get("cut_by_text") else "")
                     + ("" if g["heal"] or not g.get("cut_by", {}).get("exclusions")
                        else "  (--heal keeps it whole)"))
    te = s["task_error"]
    lines.append(
        f"task error (last {te['window_s']:g} s): centroid {te['centroid_rms']:.4f} m, "
        f"formation {te['formation_rms']:.4f} m"
    )
    msgs = s.get("messages")
    if msgs and msgs["lost"]:
        lines.append(f"messages: {msgs['lost']} of {msgs['sent']} lost ({msgs['loss_pct']:.2f} %)"
                     + (f", {msgs['lost_radio']} by the radio" if msgs["lost_radio"] else ""))
    for robot, rms in s["phi_hat_rms"].items():
        lines.append(
            f"phi_hat tracking, robot {robot}: RMS " + ", ".join(f"{v:.4f}" for v in rms) + " m/s"
        )
    if "kept_up" in s:
        worst = max(v["p99"] for v in s["lateness_ms"].values())
        lines.append(
            f"realtime tick lateness p99 up to {worst:.1f} ms"
            + ("" if s["kept_up"] else
               " (more than one step: the machine did not keep up; results may not be meaningful)")
        )
    if s["rtf"] is not None:
        lines.append(f"wall {s['wall_s']:.2f} s, {s['rtf']:.0f}x real time"
                     + _engine_text(s.get("engine")))
    if s.get("calibration_s"):
        lines.append(f"calibrating the thresholds took {s['calibration_s']:.1f} s before the run "
                     "(not in wall_s)")
    for h in s.get("hints", ()):
        lines.append(f"hint: {h}")
    if s["problems"]:
        lines.append(f"outcome: {s['outcome'].upper()} (exit {s['exit_code']}): "
                     + "; ".join(s["problems"]))
    else:
        lines.append("outcome: clean")
    return "\n".join(lines)
