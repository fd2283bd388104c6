"""The run summary: one JSON-ready dict, the same for every run mode, and its readable form."""

from __future__ import annotations

from typing import Any

import numpy as np
from fdir.cli.runners.result import RunResult, expected_faulty, healthy_ids, task_errors
from fdir.cli.scenario.model import Scenario


def summarise(sc: Scenario, res: RunResult, mode: str = "inprocess") -> dict[str, Any]:
    # A fault scheduled after the end of the run cannot be missed.
    started = {f.robot for f in sc.faults if f.t_start < sc.duration}
    faulty = [r for r in expected_faulty(sc) if r in started]
    healthy = sorted(set(healthy_ids(sc)) | (set(expected_faulty(sc)) - started))
    isolations = [{"by": d.by, "robot": d.robot, "t": round(d.t, 6)} for d in res.isolations]
    false_alarms = [d for d in isolations if d["robot"] not in faulty]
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
    detection = {}
    for f in faulty:
        t0 = min(x.t_start for x in sc.faults if x.robot == f)
        times = [d.t - t0 for d in res.isolations if d.robot == f and d.by in healthy]
        if times:
            detection[str(f)] = {
                "first_s": round(min(times), 3),
                "last_s": round(max(times), 3),
                "by": len(times),
            }
    return {
        "scenario": sc.name,
        "mode": mode,
        "seed": res.seed,
        "robots": list(res.ids),
        "topology": sc.team.topology.value,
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
                "expect": f.expected_with(sc.speed_limit),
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
        "final_members": {str(i): list(res.final_members[i]) for i in healthy},
        "task_error": {
            "window_s": 20.0,
            "centroid_rms": round(centroid_rms, 6),
            "formation_rms": round(formation_rms, 6),
        },
        "phi_hat_rms": phi_rms,
        "links": res.link_counters,
        **_lateness(sc, res),
        "wall_s": round(res.wall_s, 4),
        "rtf": round(sc.duration / res.wall_s, 2) if res.wall_s > 0 else None,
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
            lines.append(f"  t={d['t']:8.2f} s  robot {d['by']} isolates robot {d['robot']}")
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
        )
    lines.append(
        f"false alarms: {len(s['false_alarms'])}   missed: {len(s['missed'])}"
        + (f" {s['missed']}" if s["missed"] else "")
    )
    members = {tuple(v) for v in s["final_members"].values()}
    lines.append("final members: " + ", ".join(str(list(m)) for m in sorted(members)))
    te = s["task_error"]
    lines.append(
        f"task error (last {te['window_s']:g} s): centroid {te['centroid_rms']:.4f} m, "
        f"formation {te['formation_rms']:.4f} m"
    )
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
        lines.append(f"wall {s['wall_s']:.2f} s, {s['rtf']:.0f}x real time")
    if s.get("calibration_s"):
        lines.append(f"calibrating the thresholds took {s['calibration_s']:.1f} s before the run "
                     "(not in wall_s)")
    return "\n".join(lines)
