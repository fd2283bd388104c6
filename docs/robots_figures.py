"""The figures of docs/robots.md: the two models' curves, and three recorded khepera runs.

    python docs/robots_figures.py [--out docs/figures/robots] [--models-only]

Model curves (no run): ``per.png`` (the radio's packet error rate against distance, (R1)-(R2),
with the shadowing's one- and two-sigma bands and the khepera team's distances marked) and
``rim_speed.png`` (the rim speed the feedback linearisation asks for a point speed, against
the angle between the heading and the commanded motion, (U4), with the wheels' limit).

Runs (``fdir run ... --record``, then ``fdir plot``), each in its own folder under ``--out``:
``khepera/`` (the packaged scenario: robot 5 stops at 60 s and falls out of range),
``wheel_stop/`` (``--clear-faults --duration 100 --fault 3:wheel_stop@40:wheel=left``) and
``wheel_gain/`` (``--fault 2:wheel_gain@40:wheel=right:gain=0.5``, compensated: phi.png).
Each needs the scenario's calibration (cached after the first run).
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib
import numpy as np
from fdir.cli.scenario.model import load_scenario
from fdir.plant.models import UnicycleConfig
from matplotlib.figure import Figure

RUNS: dict[str, tuple[str, ...]] = {
    "khepera": (),
    "wheel_stop": ("--clear-faults", "--duration", "100", "--fault",
                   "3:wheel_stop@40:wheel=left"),
    "wheel_gain": ("--clear-faults", "--duration", "100", "--fault",
                   "2:wheel_gain@40:wheel=right:gain=0.5"),
}


def per_figure(out: Path) -> Path:
    sc = load_scenario("khepera")
    radio = sc.network.radio
    assert radio is not None
    d = np.linspace(0.05, 4.0, 400)
    fig = Figure(figsize=(7.5, 4.2))
    ax = fig.subplots()
    s = radio.shadowing
    for k, alpha in ((2, 0.12), (1, 0.25)):
        lo = [radio.per(float(x), -k * s) for x in d]
        hi = [radio.per(float(x), k * s) for x in d]
        ax.fill_between(d, lo, hi, color="tab:blue", alpha=alpha, lw=0,
                        label=f"shadowing within {k} sigma ({k * s:g} dB)")
    ax.plot(d, [radio.per(float(x)) for x in d], color="tab:blue", lw=2, label="no shadowing")
    r = sc.formation.circumradius(5)
    marks = {"pentagon side": 2 * r * math.sin(math.pi / 5),
             "square side (after the resize)": 2 * sc.formation.circumradius(4)
             * math.sin(math.pi / 4),
             "pentagon side, radius x 3": 6 * r * math.sin(math.pi / 5)}
    for n, (name, x) in enumerate(marks.items()):
        ax.axvline(x, color="k", ls=":", lw=1)
        ax.annotate(f"{name}: {x:.2f} m, {100 * radio.per(x):.1f} %", (x, 0.9 - 0.09 * n),
                    xytext=(4, 0), textcoords="offset points", fontsize=8)
    ax.set_xlabel("distance between the two robots, d (m)")
    ax.set_ylabel("packet error rate")
    ax.set_title(f"khepera radio: range {radio.range:g} m, exponent {radio.exponent:g}, "
                 f"width {radio.width:g} dB", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    path = out / "per.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def rim_figure(out: Path) -> Path:
    sc = load_scenario("khepera")
    cfg = sc.plant
    assert isinstance(cfg, UnicycleConfig)
    env = sc.wheel_envelope
    assert env is not None
    a = np.linspace(-math.pi, math.pi, 721)
    q = cfg.track / (2 * cfg.offset)
    fig = Figure(figsize=(7.5, 4.0))
    ax = fig.subplots()
    for v, ls in ((env.path_speed, "-"), (0.1, "--"), (0.2, ":")):
        w = v * (np.abs(np.cos(a)) + q * np.abs(np.sin(a)))
        ax.plot(np.degrees(a), w, ls=ls, color="tab:green",
                label=f"point speed {v:.3f} m/s (bound {cfg.rim_speed_bound(v):.3f})")
    ax.axhline(cfg.wheel_speed_max, color="tab:red", lw=1.5,
               label=f"w_max = {cfg.wheel_speed_max:g} m/s")
    ax.set_xlabel("angle between the heading and the commanded point velocity (deg)")
    ax.set_ylabel("largest wheel rim speed |w| (m/s)")
    ax.set_title(f"unicycle, offset o = {cfg.offset:g} m, track L = {cfg.track:g} m: "
                 "|w| = |v| (|cos a| + L/(2o) |sin a|)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    path = out / "rim_speed.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def run_and_plot(name: str, args: tuple[str, ...], out: Path) -> list[Path]:
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        mcap = Path(tmp) / f"{name}.mcap"
        fdir = [sys.executable, "-m", "fdir.cli"]
        run = subprocess.run([*fdir, "run", "khepera", *args, "--record", str(mcap)],
                             capture_output=True, text=True, check=False)
        (folder / "summary.txt").write_text(run.stdout)
        if run.returncode != 0:
            print(f"{name}: fdir run exited {run.returncode}\n{run.stdout}{run.stderr}")
        made = subprocess.run([*fdir, "plot", str(mcap), "--out", str(folder)],
                              capture_output=True, text=True, check=True)
    return [Path(p) for p in made.stdout.split()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "figures" / "robots")
    ap.add_argument("--models-only", action="store_true", help="the two curves, no run")
    args = ap.parse_args()
    matplotlib.use("Agg")
    args.out.mkdir(parents=True, exist_ok=True)
    made = [per_figure(args.out), rim_figure(args.out)]
    if not args.models_only:
        for name, run_args in RUNS.items():
            made += run_and_plot(name, run_args, args.out)
    for p in made:
        print(p)


if __name__ == "__main__":
    main()
