"""Scenario files: one TOML file, one frozen pydantic model, errors that name the field.

A scenario holds everything a run needs: team, topology, gains, noise, step, duration,
formation, centroid path, thresholds, faults, network, seed, and the robots' body
(``[plant]``: the paper's integrator by default, or a unicycle; fdir.plant.models).
"""

from __future__ import annotations

import functools
import math
import tomllib
import warnings
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from fdir.agents.formation import CentroidPath, Formation, HoldPath, PathSpec
from fdir.agents.params import AnalyticThresholds, CalibratedThresholds, Detection, Gains
from fdir.agents.thresholds import local_floor, local_noise
from fdir.agents.topology import Topology, TopologyKind, make_topology
from fdir.netem.config import NetworkConfig, check_links
from fdir.netem.errors import NetSpecError
from fdir.netem.load import LinkLoadWarning, Overload, describe, overloads
from fdir.plant.faults import WHEEL_KINDS, Expect, FaultSpec, WheelEnvelope, components
from fdir.plant.models import IntegratorConfig, PlantConfig, UnicycleConfig
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

MAX_STEPS = 10_000_000


def _first_non_finite(node: object, where: str) -> tuple[str, float] | None:
    """The first float in a dumped model that is inf or nan, with its dotted path."""
    if isinstance(node, float):
        return None if math.isfinite(node) else (where, node)
    items: list[tuple[str, object]] = []
    if isinstance(node, dict):
        items = [(f"{where}.{k}" if where else str(k), v) for k, v in node.items()]
    elif isinstance(node, list | tuple):
        items = [(f"{where}[{k}]", v) for k, v in enumerate(node)]
    for path, v in items:
        found = _first_non_finite(v, path)
        if found is not None:
            return found
    return None


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the field and the bad value."""


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Team(_Frozen):
    robots: int = Field(5, ge=3, le=256)
    topology: TopologyKind = TopologyKind.RING
    edges: tuple[tuple[int, int], ...] = ()
    hub: int = Field(1, ge=1, description="centre of a star")
    heal: bool = Field(
        False,
        description=(
            "when a robot is removed, its neighbours connect to each other (as a ring "
            "closes), so removing a hub or an inner robot does not cut the graph"
        ),
    )
    rejoin: Literal["refuse", "rejoin"] = Field(
        "refuse",
        description=(
            "a robot excluded for a communication fault (silence, liveliness, cut off) that "
            "comes back: 'refuse' keeps it out (it says so and leaves), 'rejoin' re-admits it "
            "as a member; one excluded for a residual fault is refused either way"
        ),
    )

    @model_validator(mode="after")
    def _graph(self) -> Team:
        make_topology(self.topology, self.robots, self.edges, self.hub)  # TopologyError is a ValueError
        return self


class Noise(_Frozen):
    sigma: float = Field(0.01, ge=0, description="std of eta_i per component (m), (3)")


class Start(_Frozen):
    """Robots start at their formation slot plus a uniform offset up to ``spread`` (m)."""

    spread: float = Field(0.1, ge=0)
    prior_radius: float = Field(
        1.0, gt=0, description="known start area: other robots' blocks start at its centre"
    )


Thresholds = Annotated[AnalyticThresholds | CalibratedThresholds, Field(discriminator="mode")]


class Scenario(_Frozen):
    name: str = "scenario"
    description: str = ""
    seed: int = Field(0, ge=0, le=2**63 - 1, description="seed of the run's generators")
    dim: int = Field(2, ge=1, le=6, description="state dimension n")
    dt: float = Field(0.01, gt=0, le=0.1)
    duration: float = Field(120.0, gt=0)
    team: Team = Team()
    gains: Gains = Gains()
    noise: Noise = Noise()
    start: Start = Start()
    formation: Formation = Formation()
    path: PathSpec = HoldPath()
    detection: Detection = Detection()
    thresholds: Thresholds = CalibratedThresholds()
    faults: tuple[FaultSpec, ...] = ()
    network: NetworkConfig = NetworkConfig()
    speed_limit: float | None = Field(
        None, gt=0, description="actuator saturation: ||u|| <= this (m/s); none by default"
    )
    plant: PlantConfig = IntegratorConfig()

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        bad = _first_non_finite(self.model_dump(mode="python"), "")
        if bad is not None:
            raise ValueError(f"{bad[0]} = {bad[1]!r}: must be a finite number")
        steps = self.duration / self.dt
        if steps > MAX_STEPS:
            raise ValueError(
                f"duration = {self.duration:g}: {steps:.3g} steps of dt = {self.dt:g} s; at most "
                f"{MAX_STEPS:.0e} steps per run (a run keeps its trajectory in memory)")
        n = self.team.robots
        wheeled = isinstance(self.plant, UnicycleConfig)
        if wheeled and self.dim != 2:
            raise ValueError(f"plant.model = 'unicycle' moves in the plane: dim = {self.dim}, "
                             "needs dim = 2")
        for k, f in enumerate(self.faults):
            if f.robot > n:
                raise ValueError(f"faults[{k}].robot = {f.robot}: the team has robots 1..{n}")
            if f.kind in WHEEL_KINDS and not wheeled:
                raise ValueError(f"faults[{k}].kind = {f.kind.value!r} acts on a wheel: it "
                                 "needs [plant] model = 'unicycle'")
            for name in ("value", "rate"):
                v = getattr(f, name)
                want = components(f.kind, name, self.dim)
                if v is not None and len(v) != want:
                    raise ValueError(
                        f"faults[{k}].{name} = {list(v)}: needs {want} components (dim = {self.dim})"
                    )
        try:
            check_links(self.network, self.ids, self.topology().edges)
        except NetSpecError as exc:
            raise ValueError(f"network.links: {exc}") from None
        return self

    def topology(self) -> Topology:
        t = self.team
        return make_topology(t.topology, t.robots, t.edges, t.hub)

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(range(1, self.team.robots + 1))

    @property
    def wheel_envelope(self) -> WheelEnvelope | None:
        """What a wheeled body's wheels allow along this scenario's path (None: no wheels);
        see fdir.plant.faults.WheelEnvelope."""
        cfg = self.plant
        if not isinstance(cfg, UnicycleConfig):
            return None
        return WheelEnvelope(cfg.wheel_speed_max, cfg.rim_speed_bound(1.0),
                             path_speed(self.path, self.dim, self.duration))

    def expect(self, fault: FaultSpec) -> Expect:
        """What the scheme should do about ``fault`` here: its ``expect`` rule under this
        scenario's speed limit, on wheels the wheels' limit along the path, over the run's
        length, and for a ramp the local estimator's reach (:meth:`ramp_rate_limit`)."""
        return fault.expected_with(self.speed_limit, self.wheel_envelope, self.duration,
                                   self.ramp_rate_limit())

    def ramp_rate_limit(self) -> float:
        """The fastest ramp the scheme compensates: its local estimator (17)/(18) tracks a
        ramp of rate rho with a steady error G rho (the integral in (18) takes the low-pass
        on phi_hat out of it), and an uncompensated fault of K (local_threshold + 3
        sigma_e), the one the local test catches, is what the residuals are set to see (the
        floor of the thresholds): so rho* = K (local_threshold + 3 sigma_e) / G
        (docs/scheme.md 9.7)."""
        g, det = self.gains, self.detection
        noise = local_noise(self.noise.sigma, self.dt, g.K, det.local_filter_tau)
        return local_floor(g.K, g.k_o, det.local_threshold, noise) * g.k_o / g.G

    def with_overrides(self, **changes: Any) -> Scenario:
        """A validated copy with dotted-path overrides, e.g. ``{"team.robots": 6}``."""
        data = self.model_dump(mode="python")
        for dotted, value in changes.items():
            node = data
            *parents, leaf = dotted.split(".")
            for p in parents:
                node = node[p]
            node[leaf] = value
        return validate_scenario(data, source=f"{self.name} (overridden)")


@functools.lru_cache(maxsize=64)
def path_speed(path: PathSpec, dim: int, duration: float) -> float:
    """The largest centroid speed ||d sigma_1d/dt|| over [0, duration] (sampled at 0.05 s,
    every quarter period at least 200 times)."""
    p = CentroidPath(path, dim)
    period = getattr(path, "period_s", None)
    step = 0.05 if period is None else min(0.05, period / 800.0)
    n = max(2, min(200_000, math.ceil(duration / step) + 1))
    return max(float(math.hypot(*p(float(t))[1])) for t in
               [duration * q / (n - 1) for q in range(n)])


def _describe(exc: ValidationError, source: str) -> str:
    lines = [f"{source}: invalid scenario"]
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        got = err.get("input")
        shown = "" if isinstance(got, dict) else f" (got {got!r})"
        # A whole-scenario check names its field in the message itself.
        lines.append(f"  {where}: {msg}{shown}" if where else f"  {msg}{shown}")
    return "\n".join(lines)


def validate_scenario(data: dict[str, Any], source: str = "scenario") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(_describe(exc, source)) from None


def packaged_scenario(name: str) -> Path:
    """A scenario file shipped with fdir (``fdir.scenarios``), by file name or stem."""
    base = Path(str(resources.files("fdir.scenarios")))
    return base / (name if name.endswith(".toml") else f"{name}.toml")


def packaged_scenarios() -> list[str]:
    """The stems of the scenario files shipped with fdir."""
    base = Path(str(resources.files("fdir.scenarios")))
    return sorted(p.stem for p in base.glob("*.toml"))


def resolve_scenario_path(path: str | Path) -> Path:
    """``path`` itself when it exists; otherwise the packaged scenario of that name
    (``paper_experiment``, ``scenarios/paper_experiment.toml``), so the scenarios the README
    names work from any directory after ``pip install``."""
    p = Path(path)
    if p.exists():
        return p
    if p.parent in (Path("."), Path("scenarios")):
        shipped = packaged_scenario(p.name)
        if shipped.exists():
            return shipped
    return p


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario TOML file (a packaged one by name, see
    :func:`resolve_scenario_path`)."""
    p = resolve_scenario_path(path)
    try:
        raw = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read scenario file ({exc.strerror})") from None
    try:
        data = tomllib.loads(raw)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from None
    data.setdefault("name", p.stem)
    sc = validate_scenario(data, source=str(p))
    for line in link_overloads(sc):
        warnings.warn(f"{p}: {line}", LinkLoadWarning, stacklevel=2)
    return sc


def overloads_of(sc: Scenario) -> list[Overload]:
    """The links whose rate is below the team's offered load on them (fdir.netem.load)."""
    return overloads(sc.network, sc.ids, sorted(sc.topology().edges), sc.dim, sc.dt,
                     max(1, round(sc.duration / sc.dt)))


def link_overloads(sc: Scenario) -> list[str]:
    """:func:`overloads_of` as warnings that name both numbers; empty when every link
    carries its traffic."""
    return describe(overloads_of(sc))
