"""The paper's figures from a recording (matplotlib, Agg: no display needed).

- ``paths.png`` (Figs. 1 and 5): every robot's path (healthy solid, faulty dashed), the
  desired centroid path, the team drawn at the fault times and when the team resized;
- ``phi.png`` (Fig. 2): phi_i and phi_hat_i per component, one panel per compensated fault;
- ``task_errors.png`` (Figs. 3 and 7): ||sigma~_1|| (centroid) and ||sigma~_2|| (formation),
  fault times marked;
- ``residuals_faulty_robot<f>.png`` (Figs. 4 and 6 bottom): ||^i r_f|| as every robot i
  computed it, with its threshold ^i mu_f, isolations marked;
- ``residuals_healthy_robot<h>.png`` (Fig. 6 top): the same about a healthy robot;
- ``radio.png`` (a scenario with a ``[network.radio]``): each link's distance and its loss
  over time (the radio's PER at the true positions, and the share of messages the link
  really lost, per recorded second), fault times marked.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from fdir.agents.formation import CentroidPath
from fdir.cli.record.layout import robots_to_show
from fdir.cli.record.recording import Recording, radio_series
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
DPI = 110
# Figures are made with matplotlib's object API (Figure, no pyplot): no backend, no global
# figure state, nothing to close.
STYLE: dict[str, Any] = {"font.size": 10, "axes.titlesize": 11, "legend.fontsize": 8.5, "axes.grid": True,
         "grid.alpha": 0.3}


def _figure(w: float, h: float) -> Figure:
    return Figure(figsize=(w, h))


def robot_colour(i: int) -> tuple[float, float, float, float]:
    cmap = matplotlib.colormaps["tab10"]
    c = cmap((i - 1) % 10)
    return (float(c[0]), float(c[1]), float(c[2]), float(c[3]))


def _fault_times(rec: Recording) -> list[tuple[float, int]]:
    out = sorted({(float(f["t_start"]), int(f["robot"])) for f in rec.faults
                  if float(f["t_start"]) < rec.steps * rec.dt})
    return out


def faulty_robot(rec: Recording) -> int | None:
    """The robot the paper's residual figure is about: the first isolated-to-be, else the
    first faulty one (the same as the Foxglove layout's, cli/record/layout.py)."""
    return robots_to_show(rec.ids, _faults(rec))[0]


def healthy_robot(rec: Recording) -> int:
    """Robot 3 if healthy (the paper's Fig. 6 shows it), else the first healthy one."""
    return robots_to_show(rec.ids, _faults(rec))[1]


def _faults(rec: Recording) -> list[tuple[int, str]]:
    return [(int(f["robot"]), str(f.get("expect"))) for f in rec.faults]


def _mark_faults(ax: Axes, rec: Recording, label: bool = True) -> None:
    for n, (t, r) in enumerate(_fault_times(rec)):
        ax.axvline(t, color="k", ls="--", lw=1.0,
                   label="fault times" if label and n == 0 else None)
        # Staggered, so that close fault times do not print over each other.
        ax.annotate(f"fault on robot {r}", (t, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(3, -12 - 11 * n), textcoords="offset points", fontsize=8)


def _save(fig: Figure, out: Path) -> Path:
    fig.savefig(out, dpi=DPI, bbox_inches="tight")
    return out


def plot_paths(rec: Recording, out: Path) -> Path:
    sc, dim = rec.scenario, rec.scenario.dim
    fig = _figure(7.0, 6.0)
    ax = fig.subplots()
    t_end = rec.steps * rec.dt
    times = np.arange(rec.x.shape[0]) * rec.dt
    path = CentroidPath(sc.path, dim)
    c = np.array([path(float(t))[0] for t in times[:: max(1, len(times) // 2000)]])
    ax.plot(c[:, 0], c[:, 1] if dim > 1 else np.zeros(len(c)), color="tab:blue", ls="--",
            lw=1.6, label="desired centroid path")
    faulty = {int(f["robot"]): str(f.get("expect")) for f in rec.faults}
    for p, i in enumerate(rec.ids):
        xy = rec.x[:, p, :]
        y = xy[:, 1] if dim > 1 else np.zeros(len(xy))
        note = {"isolate": " (faulty: to isolate)", "compensate": " (fault: compensated)"}
        ax.plot(xy[:, 0], y, color=robot_colour(i), lw=1.1, ls="--" if i in faulty else "-",
                label=f"robot {i}" + note.get(faulty.get(i, ""), ""))
    snaps = [(t, f"the fault on robot {r} (t = {t:g} s)") for t, r in _fault_times(rec)]
    if rec.resizes:
        t_r = max(z.t for z in rec.resizes)
        snaps.append((t_r, f"the resize (t = {t_r:.1f} s)"))
    snaps.append((t_end, f"the end (t = {t_end:g} s)"))
    styles = ["-", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1))]
    for n, (t, text) in enumerate(snaps):
        k = min(rec.x.shape[0] - 1, round(t / rec.dt))
        team = rec.team_at(t)
        rows = np.array([rec.x[k, rec.ids.index(r)] for r in team])
        ring = np.vstack([rows, rows[:1]])
        ax.plot(ring[:, 0], ring[:, 1] if dim > 1 else np.zeros(len(ring)), color="0.25",
                lw=0.9, ls=styles[n % len(styles)], label=f"team at {text}")
        for r in rec.ids:
            v = rec.x[k, rec.ids.index(r)]
            ax.plot(v[0], v[1] if dim > 1 else 0.0, "o" if r in team else "X",
                    ms=5 if r in team else 7, color=robot_colour(r), mec="k", mew=0.5)
    for r in rec.ids:
        v = rec.x[0, rec.ids.index(r)]
        ax.annotate(str(r), (v[0], v[1] if dim > 1 else 0.0), xytext=(4, 4),
                    textcoords="offset points", fontsize=9, weight="bold")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{sc.name}: robot paths (start labelled with robot ids)")
    ax.legend(loc="center left", bbox_to_anchor=(1.02, 0.5))
    return _save(fig, out)


def plot_phi(rec: Recording, out: Path) -> Path | None:
    comp = [f for f in rec.faults if f.get("expect") == "compensate"
            and f.get("kind") != "sensor_bias" and int(f["robot"]) in rec.robots]
    if not comp:
        return None
    dim = rec.scenario.dim
    fig = _figure(5.2 * len(comp), 3.8)
    axes = fig.subplots(1, len(comp), squeeze=False)
    times = np.arange(rec.steps) * rec.dt
    for ax, f in zip(axes[0], comp, strict=True):
        r = int(f["robot"])
        p = rec.ids.index(r)
        tr = rec.robots[r]
        m = min(tr.count, rec.steps)
        for d in range(dim):
            col = f"C{d}"
            ax.plot(times[:m], rec.phi[:m, p, d], color=col, lw=1.6,
                    label=rf"$\phi_{{{r}}}$ component {d + 1}")
            ax.plot(times[:m], tr.phi_hat[:m, d], color=col, lw=1.0, ls="--",
                    label=rf"$\hat\phi_{{{r}}}$ component {d + 1}")
        t0 = float(f["t_start"])
        ax.axvline(t0, color="k", ls=":", lw=1.0, label=f"t_f = {t0:g} s")
        ax.set_xlim(max(0.0, t0 - 5.0), min(times[m - 1], t0 + 20.0))
        ax.set_xlabel("t [s]")
        ax.set_ylabel("fault and its estimate [m/s]")
        ax.set_title(f"robot {r}: {f['label']}")
        ax.legend(loc="best")
    fig.tight_layout()
    return _save(fig, out)


def task_error_series(rec: Recording) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(t, ||sigma~_1||, ||sigma~_2||) every step: centroid and formation errors (10)-(12)
    of the team at each time (the reference healthy robot's members)."""
    sc, dim = rec.scenario, rec.scenario.dim
    path = CentroidPath(sc.path, dim)
    n = rec.x.shape[0]
    t: FloatArray = np.arange(n, dtype=np.float64) * rec.dt
    e1: FloatArray = np.full(n, np.nan)
    e2: FloatArray = np.full(n, np.nan)
    changes = [*rec.team_members, (math.inf, ())]
    for (start, team), (stop, _next) in itertools.pairwise(changes):
        ks = np.flatnonzero((t >= start - 1e-9) & (t < stop - 1e-9))
        if not len(ks):
            continue
        idx = [rec.ids.index(r) for r in team]
        rows = rec.x[ks][:, idx, :]
        c = np.array([path(float(v))[0] for v in t[ks]])
        off = sc.formation.offsets(len(team), dim)
        e1[ks] = np.linalg.norm(rows.mean(axis=1) - c, axis=1)
        dev = rows - c[:, None, :] - off[None, :, :]
        e2[ks] = np.linalg.norm(np.diff(dev, axis=1).reshape(len(ks), -1), axis=1)
    return t, e1, e2


def plot_task_errors(rec: Recording, out: Path) -> Path:
    t, e1, e2 = task_error_series(rec)
    fig = _figure(7.5, 3.6)
    ax = fig.subplots()
    ax.plot(t, e1, color="tab:green", lw=1.2, label=r"$\|\tilde\sigma_1\|$ centroid error")
    ax.plot(t, e2, color="tab:blue", lw=1.2, label=r"$\|\tilde\sigma_2\|$ formation error")
    _mark_faults(ax, rec)
    if rec.resizes:
        t_r = max(z.t for z in rec.resizes)
        ax.axvline(t_r, color="tab:red", ls="-.", lw=1.0, label=f"team resized ({t_r:.1f} s)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("task error [m]")
    # Scaled to the run after its start-up transient (the robots converging from their
    # start positions), which would otherwise flatten everything the faults do.
    settled = t > min(10.0, t[-1] / 4)
    top = max(0.05, float(np.nanmax(np.r_[e1[settled], e2[settled]])) * 1.3)
    peak = float(np.nanmax(np.r_[e1, e2]))
    ax.set_ylim(0, top)
    if peak > top:
        ax.annotate(f"start-up transient off scale (peak {peak:.2f} m)", (0.01, 0.97),
                    xycoords="axes fraction", va="top", fontsize=8)
    ax.set_title(f"{rec.scenario.name}: task errors")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=4)
    return _save(fig, out)


def residual_norms(rec: Recording, about: int) -> dict[int, FloatArray]:
    """||^i r_about|| every step for every robot i (NaN once ``about`` left i's vectors)."""
    q = rec.ids.index(about)
    out = {}
    for i, tr in rec.robots.items():
        r = tr.residual[: tr.count, q, :]
        out[i] = np.sqrt((r * r).sum(axis=1))
    return out


def plot_residuals(rec: Recording, about: int, out: Path, healthy: bool) -> Path:
    norms = residual_norms(rec, about)
    robots = [i for i in rec.ids if i in norms]
    fig = _figure(7.5, 1.55 * len(robots) + 0.9)
    axes = fig.subplots(len(robots), 1, sharex=True, squeeze=False)
    q = rec.ids.index(about)
    for ax, i in zip(axes[:, 0], robots, strict=True):
        v = norms[i]
        t = np.arange(len(v), dtype=np.float64) * rec.dt
        mu = rec.threshold_series(i, t)[:, q]
        ax.semilogy(t, v, color=robot_colour(i), lw=0.8, label=rf"$\|{{}}^{{{i}}}r_{{{about}}}\|$ by robot {i}")
        ax.semilogy(t, mu, color="k", ls="--", lw=1.0, label=rf"threshold ${{}}^{{{i}}}\mu_{{{about}}}$")
        iso = [d.t for d in rec.isolations if d.by == i and d.robot == about]
        for t_iso in iso:
            ax.axvline(t_iso, color="tab:red", lw=1.0, label=f"isolated at {t_iso:.2f} s")
        for z in rec.resizes:
            if z.by == i and z.removed == about:
                ax.axvline(z.t, color="tab:red", ls="-.", lw=1.0,
                           label=f"dropped from the team at {z.t:.2f} s")
        for t_f, r in _fault_times(rec):
            ax.axvline(t_f, color="0.4", ls=":", lw=1.0,
                       label=f"fault on robot {r} ({t_f:g} s)")
        finite = v[np.isfinite(v)]
        lo = max(1e-5, float(np.percentile(finite, 1)) / 2) if len(finite) else 1e-4
        hi_data = float(finite.max()) if len(finite) else 1.0
        hi = max(hi_data, float(np.nanmin(mu)) * 3) * 2
        ax.set_ylim(lo, hi)
        ax.set_ylabel("norm [m]")
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    expect = {str(f.get("expect")) for f in rec.faults if int(f["robot"]) == about}
    kind = ("healthy" if healthy else "faulty" if "isolate" in expect
            else "faulty (fault compensated)")
    fig.suptitle(f"{rec.scenario.name}: residual norms about the {kind} robot {about}, "
                 "as each robot computed them", fontsize=11)
    fig.tight_layout()
    return _save(fig, out)


def plot_radio(rec: Recording, out: Path) -> Path | None:
    """Each topology link's distance and loss over the run (None without a radio)."""
    every = max(1, round(0.1 / rec.dt))
    ks = list(range(0, rec.steps + 1, every))
    series = radio_series(rec, ks)
    if series is None:
        return None
    edges, dist, loss = series
    t = np.array(ks, dtype=np.float64) * rec.dt
    radio = rec.scenario.network.radio
    assert radio is not None
    fig = _figure(8.0, 6.0)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    cmap = matplotlib.colormaps["tab10"]
    for e, (a, b) in enumerate(edges):
        c = cmap(e % 10)
        ax1.plot(t, dist[:, e], color=c, lw=1.2, label=f"{a}-{b}")
        ax2.plot(t, loss[:, e], color=c, lw=1.0)
    # What the links really lost, per recorded second: dropped / arrived, both directions.
    prev: dict[str, dict[str, int]] = {}
    for ts, links in rec.link_samples:
        for e, (a, b) in enumerate(edges):
            got = lost = 0
            for name in (f"{a}>{b}", f"{b}>{a}"):
                now, was = links.get(name), prev.get(name)
                if now is not None and was is not None:
                    got += now.get("arrived", 0) - was.get("arrived", 0)
                    lost += now.get("dropped", 0) - was.get("dropped", 0)
            if got > 0:
                ax2.plot(ts, lost / got, ".", color=cmap(e % 10), ms=3)
        prev = links
    ax1.axhline(radio.range, color="grey", ls=":", lw=1)
    ax1.annotate(f"range {radio.range:g} m (50 % loss)", (float(t[-1]), radio.range),
                 xytext=(-3, 3), textcoords="offset points", fontsize=8, color="grey",
                 ha="right")
    ax1.set_ylabel("distance between the robots (m)")
    ax1.legend(ncol=5, loc="upper left", fontsize=8)
    ax2.set_ylabel("loss: radio PER (line), lost share (dots)")
    ax2.set_ylim(-0.02, 1.02)
    ax2.set_xlabel("t (s)")
    for ax in (ax1, ax2):
        _mark_faults(ax, rec, label=False)
    fig.suptitle(f"{rec.scenario.name}: the links as the robots move (log-distance radio, "
                 f"exponent {radio.exponent:g}, shadowing {radio.shadowing:g} dB)")
    return _save(fig, out)


def plot_all(rec: Recording, out_dir: Path) -> list[Path]:
    with matplotlib.rc_context(STYLE):  # type: ignore[arg-type]
        return _plot_all(rec, out_dir)


def _plot_all(rec: Recording, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    made = [plot_paths(rec, out_dir / "paths.png")]
    phi = plot_phi(rec, out_dir / "phi.png")
    if phi is not None:
        made.append(phi)
    made.append(plot_task_errors(rec, out_dir / "task_errors.png"))
    f = faulty_robot(rec)
    if f is not None:
        made.append(plot_residuals(rec, f, out_dir / f"residuals_faulty_robot{f}.png", False))
    h = healthy_robot(rec)
    made.append(plot_residuals(rec, h, out_dir / f"residuals_healthy_robot{h}.png", True))
    radio = plot_radio(rec, out_dir / "radio.png")
    if radio is not None:
        made.append(radio)
    return made
