"""The sweep's figures: one heat-map PNG per metric (rows = delay, columns = loss, the value
written in each cell; one panel per policy, margin, jitter and burst setting) and, when the
sweep has several margins, the trade-off curve (false-alarm rate against detection time,
one point per margin)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from fdir.cli.study.sweep import iter_groups_of

# (cells.json field, title, unit or "" for a rate, format)
HEATMAPS: tuple[tuple[str, str, str], ...] = (
    ("false_alarm_rate", "runs with a false alarm", "rate"),
    ("correct_isolation_rate", "runs where every healthy robot isolated the faulty one", "rate"),
    ("first_isolation_p50", "fault to first isolation, p50", "s"),
    ("first_isolation_p95", "fault to first isolation, p95", "s"),
    ("last_isolation_p50", "fault to last healthy robot's isolation, p50", "s"),
    ("last_isolation_p95", "fault to last healthy robot's isolation, p95", "s"),
    ("resized_all_p50", "fault to resize done at every healthy robot, p50", "s"),
    ("resized_all_p95", "fault to resize done at every healthy robot, p95", "s"),
    ("consistency_rate", "runs consistent (same members, no misaligned block)", "rate"),
    ("formation_rms_p50", "formation error after recovery, p50 over runs", "m"),
)


def _text(c: dict[str, Any], metric: str, unit: str) -> tuple[float, str]:
    v = c.get(metric)
    if unit == "s" and c.get(f"{metric}_never"):
        return math.nan, "never"
    if v is None:
        return math.nan, "n/a"
    if unit == "rate":
        return float(v), f"{100 * v:.0f}%"
    if unit == "m":
        return float(v), f"{v * 1000:.1f} mm"
    base = metric.rsplit("_p", 1)[0]
    n, runs = c.get(f"{base}_n"), c.get("runs")
    extra = "" if n == runs else f"\n({n}/{runs})"
    return float(v), f"{v:.2f}{extra}"


def _panel_title(key: tuple[Any, ...]) -> str:
    policy, margin, jitter, burst = key
    t = f"{policy}"
    if margin == margin:  # not NaN (analytic thresholds)
        t += f", margin {margin:g}"
    if jitter:
        t += f", jitter {jitter:g} ms"
    if burst:
        t += f", GE {burst}"
    return t


def draw(out: Path, cells: list[dict[str, Any]], scenario: str, note: str = "") -> list[Path]:
    """Write the PNGs into ``out`` and return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []
    if not cells:
        return written
    panels = list(iter_groups_of(cells))
    delays = sorted({c["delay_ms"] for c in cells})
    losses = sorted({c["loss_pct"] for c in cells})
    ncol = min(len(panels), 3)
    nrow = math.ceil(len(panels) / ncol)
    for metric, title, unit in HEATMAPS:
        fig, axes = plt.subplots(
            nrow, ncol, squeeze=False, layout="constrained",
            figsize=(1.6 + ncol * (1.3 + 1.0 * len(losses)), 1.2 + nrow * (0.9 + 0.55 * len(delays))),
        )
        # Good is dark everywhere: low false alarms and times, high success rates.
        cmap = "viridis_r" if metric in ("correct_isolation_rate", "consistency_rate") else "viridis"
        vals_all = [_text(c, metric, unit)[0] for c in cells]
        finite = [v for v in vals_all if math.isfinite(v)]
        vmin = 0.0 if unit == "rate" else (min(finite) if finite else 0.0)
        vmax = 1.0 if unit == "rate" else (max(finite) if finite else 1.0)
        if vmax <= vmin:
            vmax = vmin + 1e-9
        im = None
        for n, (key, group) in enumerate(panels):
            ax = axes[n // ncol][n % ncol]
            grid = np.full((len(delays), len(losses)), np.nan)
            labels: dict[tuple[int, int], str] = {}
            for c in group:
                r, k = delays.index(c["delay_ms"]), losses.index(c["loss_pct"])
                grid[r, k], labels[(r, k)] = _text(c, metric, unit)
            im = ax.imshow(grid, cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
            for (r, k), text in labels.items():
                v = grid[r, k]
                if math.isfinite(v):
                    rgb = im.cmap(im.norm(v))[:3]
                    light = 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2] > 0.5
                else:
                    light = True  # NaN cells are drawn white
                ax.text(k, r, text, ha="center", va="center", fontsize=8,
                        color="black" if light else "white")
            ax.set_xticks(range(len(losses)), [f"{v:g}%" for v in losses])
            ax.set_yticks(range(len(delays)), [f"{v:g} ms" for v in delays])
            ax.set_xlabel("loss (every link)")
            ax.set_ylabel("delay (every link)")
            ax.set_title(_panel_title(key), fontsize=9)
        for n in range(len(panels), nrow * ncol):
            axes[n // ncol][n % ncol].axis("off")
        unit_txt = {"rate": "", "s": " (s)", "m": ""}[unit]
        fig.suptitle(f"{scenario}: {title}{unit_txt}" + (f"\n{note}" if note else ""), fontsize=10)
        if im is not None:
            fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8)
        path = out / f"heat_{metric}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    margins = sorted({c["margin"] for c in cells if c["margin"] == c["margin"]})
    if len(margins) > 1:
        written.append(_tradeoff(out, cells, margins, scenario, note, plt))
    return written


def _tradeoff(
    out: Path, cells: list[dict[str, Any]], margins: list[float], scenario: str, note: str,
    plt: Any,
) -> Path:
    """False-alarm rate against detection time (p50 of the last healthy robot's isolation),
    one point per margin, one line per network cell and policy."""
    fig, ax = plt.subplots(figsize=(7.5, 5))
    lines: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for c in cells:
        lines.setdefault((c["policy"], c["delay_ms"], c["loss_pct"], c["jitter_ms"], c["burst"]),
                         []).append(c)
    for (policy, d, lo, j, b), cs in sorted(lines.items()):
        cs = sorted(cs, key=lambda c: c["margin"])
        pts = [(c["last_isolation_p50"], c["false_alarm_rate"], c["margin"]) for c in cs
               if c["last_isolation_p50"] is not None]
        if not pts:
            continue
        label = f"{policy}: {d:g} ms, {lo:g}%" + (f", j {j:g}" if j else "") + (f", GE {b}" if b else "")
        xs, ys, _ = zip(*pts, strict=True)
        ax.plot(xs, ys, marker="o", label=label, linewidth=1)
        for x, y, m in pts:
            ax.annotate(f"{m:g}", (x, y), textcoords="offset points", xytext=(3, 3), fontsize=6)
    ax.set_xlabel("detection time: fault to last healthy robot's isolation, p50 (s)")
    ax.set_ylabel("false-alarm rate (runs with a false alarm)")
    ax.set_title(f"{scenario}: trade-off, one point per margin ({', '.join(f'{m:g}' for m in margins)})"
                 + (f"\n{note}" if note else ""), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    path = out / "tradeoff.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
