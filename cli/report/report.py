"""`fdir report`: what happened in a recorded run, when, who isolated whom, how long the
recovery took; as text, or as one self-contained HTML page (figures embedded as base64, no
external resource)."""

from __future__ import annotations

import base64
import html
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from fdir.cli.record.recording import Recording
from fdir.cli.report.figures import plot_all, task_error_series
from fdir.cli.study.summary import render


@dataclass(frozen=True)
class Happening:
    t: float
    text: str


def timeline(rec: Recording) -> list[Happening]:
    out = [Happening(float(f["t_start"]), f"fault injected: {f['label']} (the scheme should "
                     f"{f.get('expect', '?')} it)") for f in rec.faults
           if float(f["t_start"]) < rec.steps * rec.dt]
    for i, tr in rec.robots.items():
        if tr.t_fault is not None:
            out.append(Happening(tr.t_fault, f"robot {i} notices a local fault and starts "
                                 "compensating it (phi_hat)"))
        for k, r in tr.silent:
            out.append(Happening(k * rec.dt, f"robot {i} loses robot {r}'s liveliness: "
                                 "excludes it"))
    for d in rec.isolations:
        out.append(Happening(d.t, f"robot {d.by} isolates robot {d.robot}"))
    for z in rec.resizes:
        out.append(Happening(z.t, f"robot {z.by} drops robot {z.removed}: members "
                             f"{list(z.members)}"))
    for t, cfg in rec.network[1:]:
        out.append(Happening(t, f"network changed: {cfg}"))
    return sorted(out, key=lambda h: h.t)


def recovery(rec: Recording) -> list[str]:
    """One line per unrecoverable fault: detection spread, team resize, formation settled."""
    lines: list[str] = []
    t, _e1, e2 = task_error_series(rec)
    for f in rec.faults:
        if f.get("expect") != "isolate":
            continue
        r, t0 = int(f["robot"]), float(f["t_start"])
        if t0 >= rec.steps * rec.dt:
            continue
        by = sorted((d.t, d.by) for d in rec.isolations if d.robot == r and d.by != r)
        others = [i for i in rec.ids if i != r]
        missed = [i for i in others if i not in {b for _t, b in by}]
        if not by:
            lines.append(f"robot {r} ({f['label']}): nobody isolated it")
            continue
        first, last = by[0][0], by[-1][0]
        text = (f"robot {r} ({f['label']}): first isolated {first - t0:.2f} s after the fault "
                f"(by robot {by[0][1]}), by every other robot {last - t0:.2f} s after it"
                if not missed else
                f"robot {r}: isolated by {len(by)} robots, never by {missed}")
        drops = sorted(z.t for z in rec.resizes if z.removed == r)
        if drops:
            text += (f"; team resized (last robot dropped it) {drops[-1] - t0:.2f} s after "
                     "the fault")
            # Formation settled: from the resize on, the formation error stays under 2x
            # its level before the fault.
            pre = e2[(t > max(0.0, t0 - 20.0)) & (t < t0)]
            tol = max(0.01, 2.0 * float(np.nanmax(pre))) if len(pre) else 0.02
            after = np.flatnonzero(t >= drops[-1])
            bad = after[e2[after] > tol]
            if not len(after):
                pass
            elif not len(bad):
                text += f"; formation within {tol:.3f} m at once"
            elif bad[-1] + 1 < len(t):
                text += (f"; formation back within {tol:.3f} m at t = {t[bad[-1] + 1]:.2f} s "
                         f"({t[bad[-1] + 1] - t0:.2f} s after the fault)")
            else:
                text += f"; formation not yet within {tol:.3f} m when the run ended"
        else:
            text += "; the team had not resized when the run ended"
        lines.append(text)
    return lines


def text_report(rec: Recording, summary: dict[str, Any]) -> str:
    sc = rec.scenario
    lines = [f"recording of an fdir run ({rec.mode}): {sc.name}, {len(rec.ids)} robots "
             f"({sc.team.topology.value}), {rec.steps * rec.dt:g} s at dt = {rec.dt:g} s, "
             f"seed {rec.seed}"]
    if not rec.complete:
        lines.append("INCOMPLETE recording: " + "; ".join(rec.notes))
    lines.append("")
    lines.append("what happened:")
    events = timeline(rec)
    if not events:
        lines.append("  nothing: no fault, no isolation")
    for h in events:
        lines.append(f"  t={h.t:8.2f} s  {h.text}")
    rec_lines = recovery(rec)
    if rec_lines:
        lines.append("")
        lines.append("recovery:")
        lines += [f"  {x}" for x in rec_lines]
    lines.append("")
    lines.append(render(summary))
    return "\n".join(lines)


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.25em .6em;
text-align:left;font-size:.92em}th{background:#f2f2f2}
pre{background:#f7f7f7;padding:.8em;overflow-x:auto;font-size:.85em}
figure{margin:1em 0}figure img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{font-size:.9em;color:#555}.warn{color:#a40;font-weight:bold}
"""

_CAPTIONS = {
    "paths": "Robot paths, the desired centroid path and the team at the fault times "
             "(paper Figs. 1 and 5).",
    "phi": "Each compensated fault phi and its estimate phi_hat (paper Fig. 2).",
    "task_errors": "Centroid and formation errors, fault times marked (paper Figs. 3 and 7).",
    "residuals_faulty": "Residual norms about the faulty robot as every robot computed them, "
                        "with their thresholds (paper Figs. 4 and 6 bottom).",
    "residuals_healthy": "The same about a healthy robot (paper Fig. 6 top).",
}


def _caption(name: str) -> str:
    for key, text in _CAPTIONS.items():
        if name.startswith(key):
            return text
    return name


def html_report(rec: Recording, summary: dict[str, Any]) -> str:
    sc = rec.scenario
    e = html.escape
    with tempfile.TemporaryDirectory(prefix="fdir-report-") as tmp:
        figs = [(p.stem, base64.b64encode(p.read_bytes()).decode())
                for p in plot_all(rec, Path(tmp))]
    rows = "".join(
        f"<tr><td>{h.t:.2f}</td><td>{e(h.text)}</td></tr>" for h in timeline(rec))
    iso = "".join(
        f"<tr><td>{d['by']}</td><td>{d['robot']}</td><td>{d['t']:.2f}</td></tr>"
        for d in summary["isolations"])
    te = summary["task_error"]
    facts = [
        ("scenario", sc.name), ("mode", rec.mode), ("seed", str(rec.seed)),
        ("robots", f"{len(rec.ids)} ({sc.team.topology.value})"),
        ("duration", f"{rec.steps * rec.dt:g} s at dt = {rec.dt:g} s"),
        ("thresholds", rec.thresholds_source),
        ("false alarms", str(len(summary["false_alarms"]))),
        ("missed isolations", str(len(summary["missed"]))),
        ("final members", ", ".join(str(list(m)) for m in
                                    sorted({tuple(v) for v in summary["final_members"].values()}))),
        ("task error (last 20 s)", f"centroid {te['centroid_rms']:.4f} m, formation "
                                   f"{te['formation_rms']:.4f} m"),
    ]
    fact_rows = "".join(f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>" for k, v in facts)
    rec_items = "".join(f"<li>{e(x)}</li>" for x in recovery(rec)) or "<li>no unrecoverable fault</li>"
    fig_html = "".join(
        f'<figure><img alt="{e(name)}" src="data:image/png;base64,{data}">'
        f"<figcaption>{e(_caption(name))}</figcaption></figure>" for name, data in figs)
    warn = ("" if rec.complete else
            f'<p class="warn">Incomplete recording: {e("; ".join(rec.notes))}</p>')
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>fdir report: {e(sc.name)}</title><style>{_CSS}</style></head><body>"
        f"<h1>fdir report: {e(sc.name)} ({e(rec.mode)} run)</h1>{warn}"
        f"<h2>Run</h2><table>{fact_rows}</table>"
        f"<h2>Recovery</h2><ul>{rec_items}</ul>"
        "<h2>What happened</h2><table><tr><th>t [s]</th><th>event</th></tr>"
        f"{rows or '<tr><td colspan=2>nothing</td></tr>'}</table>"
        "<h2>Isolations</h2><table><tr><th>robot</th><th>isolates robot</th><th>t [s]</th></tr>"
        f"{iso or '<tr><td colspan=3>none</td></tr>'}</table>"
        f"<h2>Figures</h2>{fig_html}"
        f"<h2>Summary</h2><pre>{e(render(summary))}</pre>"
        "</body></html>\n"
    )
