"""The sweep's figures: one heat-map PNG per metric (rows = delay, columns = loss, the value
written in each cell; one panel per policy, margin, jitter and burst setting; a sweep over
the radio's range and exponent has rows = exponent, columns = range instead, one panel per
network condition) and, when the sweep has several margins, the trade-off curve
(false-alarm rate against detection time, one point per margin)."""

from __future__ import annotations

import math
from dataclasses import dataclass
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
# Only in a sweep over the radio: how much the distance costs.
RADIO_HEATMAPS: tuple[tuple[str, str, str], ...] = (
    ("messages_lost_pct_p50", "messages lost on the links, p50 over runs", "%"),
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
    if unit == "%":
        return float(v), f"{v:.1f}%"
    base = metric.rsplit("_p", 1)[0]
    n, runs = c.get(f"{base}_n"), c.get("runs")
    extra = "" if n == runs else f"\n({n}/{runs})"
    return float(v), f"{v:.2f}{extra}"


def _panel_title(key: tuple[Any, ...]) -> str:
    policy, margin, jitter, burst, *radio = key
    t = f"{policy}"
    if margin == margin:  # not NaN (analytic thresholds)
        t += f", margin {margin:g}"
    if jitter:
        t += f", jitter {jitter:g} ms"
    if burst:
        t += f", GE {burst}"
    if len(radio) == 2 and radio[0] is not None:
        t += f", range {radio[0]:g} m"
    if len(radio) == 2 and radio[1] is not None:
        t += f", exponent {radio[1]:g}"
    return t


@dataclass(frozen=True)
class _Axes:
    """Which cell fields are a heat map's rows and columns, and how panels group."""

    row: str
    col: str
    row_tick: str
    col_tick: str
    row_label: str
    col_label: str
    prefix: str  # of the PNG's name


_NETWORK = _Axes("delay_ms", "loss_pct", "{:g} ms", "{:g}%", "delay (every link)",
                 "loss (every link)", "heat_")
_RADIO = _Axes("radio_exponent", "radio_range", "{:g}", "{:g} m", "path-loss exponent",
               "radio range (m, 50 % loss)", "radio_heat_")


def _radio_panels(cells: list[dict[str, Any]]) -> list[tuple[tuple[Any, ...], list[dict[str, Any]]]]:
    """Cells grouped by everything but the radio's range and exponent."""
    seen: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for c in cells:
        seen.setdefault((c["policy"], c["margin"], c["jitter_ms"], c["burst"], c["delay_ms"],
                         c["loss_pct"]), []).append(c)
    return list(seen.items())


def _radio_title(key: tuple[Any, ...]) -> str:
    policy, margin, jitter, burst, delay, loss = key
    t = _panel_title((policy, margin, jitter, burst))
    if delay or loss:
        t += f", {delay:g} ms, {loss:g}%"
    return t


def draw(out: Path, cells: list[dict[str, Any]], scenario: str, note: str = "") -> list[Path]:
    """Write the PNGs into ``out`` and return their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []
    if not cells:
        return written
    if any(c.get("radio_range") is not None or c.get("radio_exponent") is not None
           for c in cells):
        for c in cells:  # an axis the sweep left alone is the scenario's: one value
            c.setdefault("radio_range", None)
            c.setdefault("radio_exponent", None)
        panels = _radio_panels(cells)
        written += _heatmaps(out, cells, scenario, note, plt, _RADIO, panels, _radio_title,
                             (*HEATMAPS, *RADIO_HEATMAPS))
    else:
        written += _heatmaps(out, cells, scenario, note, plt, _NETWORK,
                             list(iter_groups_of(cells)), _panel_title, HEATMAPS)
    margins = sorted({c["margin"] for c in cells if c["margin"] == c["margin"]})
    if len(margins) > 1:
        written.append(_tradeoff(out, cells, margins, scenario, note, plt))
    return written


def _heatmaps(out: Path, cells: list[dict[str, Any]], scenario: str, note: str, plt: Any,
              axes_of: _Axes, panels: list[tuple[tuple[Any, ...], list[dict[str, Any]]]],
              title_of: Any, metrics: tuple[tuple[str, str, str], ...]) -> list[Path]:
    """One PNG per metric: a panel per group, ``axes_of.row`` x ``axes_of.col``."""
    written: list[Path] = []
    delays = sorted({c[axes_of.row] for c in cells}, key=lambda v: (v is None, v or 0))
    losses = sorted({c[axes_of.col] for c in cells}, key=lambda v: (v is None, v or 0))
    ncol = min(len(panels), 3)
    nrow = math.ceil(len(panels) / ncol)
    for metric, title, unit in metrics:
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
                r, k = delays.index(c[axes_of.row]), losses.index(c[axes_of.col])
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
            ax.set_xticks(range(len(losses)), [
                "file's" if v is None else axes_of.col_tick.format(v) for v in losses])
            ax.set_yticks(range(len(delays)), [
                "file's" if v is None else axes_of.row_tick.format(v) for v in delays])
            ax.set_xlabel(axes_of.col_label)
            ax.set_ylabel(axes_of.row_label)
            ax.set_title(title_of(key), fontsize=9)
        for n in range(len(panels), nrow * ncol):
            axes[n // ncol][n % ncol].axis("off")
        unit_txt = {"rate": "", "s": " (s)", "m": "", "%": ""}[unit]
        fig.suptitle(f"{scenario}: {title}{unit_txt}" + (f"\n{note}" if note else ""), fontsize=10)
        if im is not None:
            fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8)
        path = out / f"{axes_of.prefix}{metric}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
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
