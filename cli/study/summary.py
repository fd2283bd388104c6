"""The run summary: one JSON-ready dict, the same for every run mode, and its readable form."""

from __future__ import annotations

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
    # A fault scheduled after the end of the run cannot be missed.
    started = {f.robot for f in sc.faults if f.t_start < sc.duration}
    faulty = [r for r in expected_faulty(sc) if r in started]
    healthy = sorted(set(healthy_ids(sc)) | (set(expected_faulty(sc)) - started))
    isolations = [
        {"by": d.by, "robot": d.robot, "t": round(d.t, 6), "cause": d.cause,
         "fault": "communication" if d.cause in COMM_CAUSES else "motion"}
        for d in res.isolations
    ]
    # Robots left without any neighbour (the graph was cut around them): they park, and the
    # others lose them as a communication fault, which is neither a false alarm nor a wrong
    # exclusion but a cut (reported below).
    cut_off = sorted({n.by for n in res.notes if n.kind == "cut"})
    false_alarms = [d for d in isolations if d["robot"] not in faulty
                    and not (d["robot"] in cut_off and d["fault"] == "communication")]
    found = {(d.by, d.robot) for d in res.isolations}
    missed = [[h, f] for h in healthy for f in faulty if h != f and (h, f) not in found]
    centroid_rms, formation_rms = task_errors(sc, res)
    phi_rms: dict[str, list[float]] = {}
    for robot, (t_from, err) in res.phi_err.items():
        k0 = round(t_from / sc.dt)
        seg = err[k0:]
        seg = seg[~np.isnan(seg).any(axis=1)]
        if len(seg):
            phi_rms[str(robot)] = [round(float(v), 6) for v in np.sqrt(np.mean(seg**2, axis=0))]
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
    # Communication faults (silence, liveliness), whoever they hit.
    comm: dict[str, dict[str, Any]] = {}
    for d in res.isolations:
        if d.cause in COMM_CAUSES:
            c = comm.setdefault(str(d.robot), {"by": [], "causes": []})
            c["by"].append(d.by)
            if d.cause not in c["causes"]:
                c["causes"].append(d.cause)
    finals = {i: tuple(res.final_members[i]) for i in healthy if i not in cut_off}
    sets = sorted({m for m in finals.values()})
    agree = len(sets) <= 1
    # A healthy robot dropped by a healthy one: a wrong exclusion.
    wrong = sorted({(r.by, r.removed) for r in res.resizes
                    if r.removed in hset and r.by in hset and r.removed not in cut_off})
    notes = [{"by": n.by, "kind": n.kind, "robots": list(n.robots), "t": round(n.t, 6)}
             for n in res.notes]
    excluded_told = sorted({n.by for n in res.notes if n.kind == "excluded"})
    graph = _graph(sc, res, healthy)
    started_faults = [f for f in sc.faults if f.t_start < sc.duration]
    undetectable = [
        {"robot": f.robot, "kind": f.kind.value, "t_start": f.t_start,
         "why": _UNDETECTABLE_WHY.get(f.kind.value, "the scheme cannot see this fault")}
        for f in started_faults if sc.expect(f) == "undetectable"
    ]
    problems: list[str] = []
    if not agree:
        problems.append("healthy robots disagree on the members: "
                        + " vs ".join(str(list(m)) for m in sets))
    if wrong:
        problems.append("healthy robots excluded: "
                        + ", ".join(f"{b} dropped {r}" for b, r in wrong))
    if false_alarms:
        problems.append(f"{len(false_alarms)} false alarms")
    if missed:
        problems.append(f"{len(missed)} missed isolations")
    unresolved = [h for h in healthy for f in faulty
                  if h != f and f in finals.get(h, ()) and h not in excluded_told]
    if unresolved:
        problems.append("faulty robots still members at healthy robots "
                        + str(sorted(set(unresolved))))
    if cut_off:
        problems.append(f"robots {cut_off} were cut off from the team (no neighbour left)")
    if not graph["connected"]:
        problems.append("the communication graph is cut: components "
                        + ", ".join(str(c) for c in graph["components"]))
    for u in undetectable:
        problems.append(f"robot {u['robot']}: {u['kind']} is undetectable by this scheme")
    full_queues = tail_drop_problem(res.link_counters, overloads_of(sc))
    if full_queues:
        problems.append(full_queues)
    if any(n["kind"] == "ambiguous" for n in notes) and (missed or not agree):
        problems.append("ambiguous detections left unresolved (see notes)")
    code = EXIT_DISAGREE if not agree else (EXIT_NOT_CLEAN if problems else EXIT_CLEAN)
    # Which thresholds the smaller teams ran with: their own (after_resize = "calibrate",
    # teams of N - 1 ... N - depth), or the full team's, carried over.
    th = sc.thresholds
    rule = th.after_resize if isinstance(th, CalibratedThresholds) else "carry"
    depth = th.depth_for(len(res.ids)) if isinstance(th, CalibratedThresholds) else 0
    reached = sorted({tuple(sorted(set(res.ids) - set(r.members))) for r in res.resizes},
                     key=lambda t: (len(t), t))
    own = after_teams(sc) if depth > 0 else set()
    carried = [list(t) for t in reached if frozenset(t) not in own]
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
        "detection_latency": detection,
        "resize_policy": sc.detection.resize,
        "final_members": {str(i): list(res.final_members[i]) for i in healthy},
        "members_agree": agree,
        "member_sets": [list(m) for m in sets],
        "wrong_exclusions": [[b, r] for b, r in wrong],
        "communication_faults": comm,
        "excluded_told": excluded_told,
        "cut_off": cut_off,
        "notes": notes,
        "graph": graph,
        "undetectable": undetectable,
        "outcome": "disagree" if not agree else ("not_clean" if problems else "clean"),
        "problems": problems,
        "hints": [h.text() for h in silence_hints(sc, false_alarms, graph)],
        "exit_code": code,
        "thresholds_after_resize": {
            "rule": rule,
            # Teams of N - 1 ... N - depth that stay connected have thresholds of their own.
            "depth": depth,
            "teams_reached": [list(t) for t in reached],  # the removed robots, per team
            "own_thresholds": [list(t) for t in reached if frozenset(t) in own],
            "carried_over": carried,
        },
        "task_error": {
            "window_s": 20.0,
            "centroid_rms": round(centroid_rms, 6),
            "formation_rms": round(formation_rms, 6),
        },
        "phi_hat_rms": phi_rms,
        "links": res.link_counters,
        "messages": message_totals(res.link_counters),
        **_lateness(sc, res),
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
    """The communication graph left among the final members (of the first healthy robot),
    with the links each robot ended with (healing adds some): connected or cut."""
    ref = healthy[0] if healthy else res.ids[0]
    members = tuple(res.final_members.get(ref, res.ids))
    nbrs = res.final_neighbours or {i: sc.topology().neighbours(i) for i in res.ids}
    edges = frozenset(
        (min(a, b), max(a, b)) for a in members for b in nbrs.get(a, ())
        if b in members and a != b
    )
    comps = Topology(tuple(sorted(members)), edges).components()
    return {
        "heal": sc.team.heal,
        "members": list(members),
        "connected": len(comps) <= 1,
        "components": [list(c) for c in comps],
        "edges": [list(e) for e in sorted(edges)],
    }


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
            "ambiguous": "residuals about robots {r} over at once: ambiguous",
            "unconfirmed": "its isolation of robot {r} was not confirmed by a majority: kept",
            "excluded": "learnt it was excluded: parked",
            "cut": "has no neighbour left: the graph is cut",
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
    if not s["graph"]["connected"]:
        lines.append("communication graph cut: components "
                     + ", ".join(str(c) for c in s["graph"]["components"])
                     + ("" if s["graph"]["heal"] else "  ([team] heal = true reconnects it)"))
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
