"""Scenario selection and command-line overrides shared by run, calibrate and up."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fdir.agents.topology import TopologyKind
from fdir.cli.scenario.model import Scenario, ScenarioError, load_scenario, validate_scenario
from fdir.netem.config import combine
from fdir.netem.errors import NetSpecError
from fdir.plant.faults import FaultError, parse_fault_spec


def apply_overrides(
    sc: Scenario,
    *,
    robots: int | None = None,
    topology: TopologyKind | None = None,
    dim: int | None = None,
    duration: float | None = None,
    seed: int | None = None,
    clear_faults: bool = False,
    faults: Sequence[str] = (),
    net: Sequence[str] = (),
    resize: str | None = None,
    heal: bool | None = None,
    rejoin: str | None = None,
) -> Scenario:
    """The scenario with the command line's changes, validated as a whole."""
    if net:
        try:
            sc = sc.model_copy(update={"network": combine(sc.network, net)})
        except NetSpecError as exc:
            raise ScenarioError(f"--net: {exc}") from None
    data: dict[str, Any] = sc.model_dump(mode="python", exclude_none=False)
    if robots is not None:
        data["team"]["robots"] = robots
    if topology is not None:
        data["team"]["topology"] = topology
        if topology is not TopologyKind.EDGES:
            data["team"]["edges"] = ()
    if dim is not None:
        data["dim"] = dim
    if duration is not None:
        # A run's length must not change its thresholds: calibrate over the scenario's own
        # horizon, stated here when the file leaves it to its duration (docs/scheme.md §6).
        th = data["thresholds"]
        if th.get("mode") == "calibrated" and th.get("duration") is None:
            th["duration"] = data["duration"]
        data["duration"] = duration
    if seed is not None:
        data["seed"] = seed
    if resize is not None:
        data["detection"]["resize"] = resize
    if heal is not None:
        data["team"]["heal"] = heal
    if rejoin is not None:
        data["team"]["rejoin"] = rejoin
    if clear_faults:
        data["faults"] = []
    target_dim = int(data["dim"])
    extra = []
    for text in faults:
        try:
            extra.append(parse_fault_spec(text, target_dim).model_dump(mode="python"))
        except FaultError as exc:
            raise ScenarioError(f"--fault {text}: {exc}") from None
    data["faults"] = list(data["faults"]) + extra
    return validate_scenario(data, source=f"{sc.name} (with command-line options)")


def scenario_from(path: str) -> Scenario:
    return load_scenario(path)
