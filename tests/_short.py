"""Short versions of the paper's two scenarios, for tests of whole runs (a few seconds each).

Same team, gains, formation and path; the faults come early, the run is short, the paper's
resize delay is 2 s instead of 18 s, and calibration uses 2 fault-free runs.
"""

from __future__ import annotations

from pathlib import Path

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def _edit(name: str, changes: list[tuple[str, str]], folder: Path) -> Path:
    text = (SCENARIOS / f"{name}.toml").read_text(encoding="utf-8")
    for old, new in changes:
        assert old in text, old
        text = text.replace(old, new)
    out = folder / f"{name}_short.toml"
    out.write_text(text, encoding="utf-8")
    return out


def short_experiment(folder: Path, duration: float = 16.0) -> Path:
    """Robot 5 stops at 10 s; resize 2 s after each robot's isolation."""
    return _edit("paper_experiment", [
        ("duration = 160.0", f"duration = {duration}"),
        ("t_start = 60.0", "t_start = 10.0"),
        ("delta_d_max = 18.0", "delta_d_max = 2.0"),
        ("seeds = 6", "seeds = 2"),
    ], folder)


def short_sim(folder: Path) -> Path:
    """The two onset faults at 6 s and 8 s (the paper's 35.9 s and 42.6 s)."""
    return _edit("paper_sim", [
        ("duration = 80.0", "duration = 14.0"),
        ("t_start = 35.9", "t_start = 6.0"),
        ("t_start = 42.6", "t_start = 8.0"),
        ("seeds = 6", "seeds = 2"),
    ], folder)
