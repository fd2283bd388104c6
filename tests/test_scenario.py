"""Scenario files: the paper's two load as docs/scheme.md §8 states them; bad files are refused with a
message naming the field and the bad value; command-line overrides are validated as a whole."""

from __future__ import annotations

from pathlib import Path

import pytest
from fdir.agents.params import CalibratedThresholds
from fdir.agents.topology import TopologyKind
from fdir.cli.scenario.model import Scenario, ScenarioError, load_scenario
from fdir.cli.scenario.overrides import apply_overrides
from fdir.plant.faults import FaultKind

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# ---- the paper's scenarios -------------------------------------------------------------------


def test_paper_experiment_loads_as_section_vi() -> None:
    sc = load_scenario(SCENARIOS / "paper_experiment.toml")
    assert sc.name == "paper_experiment"
    assert sc.team.robots == 5 and sc.team.topology is TopologyKind.RING
    assert (sc.gains.k_o, sc.gains.k_c, sc.gains.K, sc.gains.G) == (5.0, 3.0, 2.0, 0.05)
    assert sc.noise.sigma == 0.01 and sc.dt == 0.01 and sc.dim == 2
    assert sc.detection.delta_d_max == 18.0 and sc.detection.resize == "paper"
    assert isinstance(sc.thresholds, CalibratedThresholds)
    assert [(f.robot, f.kind, f.t_start, f.expected) for f in sc.faults] == [
        (5, FaultKind.STOP, 60.0, "isolate")
    ]
    assert sc.topology().neighbours(5) == (1, 4)


def test_paper_sim_loads_as_section_v() -> None:
    sc = load_scenario(SCENARIOS / "paper_sim.toml")
    assert sc.team.robots == 4 and sc.team.topology is TopologyKind.RING
    assert sc.formation.side == 0.42
    got = [(f.robot, f.kind, f.t_start, f.value, f.tau, f.expected) for f in sc.faults]
    assert got == [
        (1, FaultKind.ONSET, 35.9, (-0.2, 0.25), 0.9, "compensate"),
        (2, FaultKind.ONSET, 42.6, (0.3, -0.35), 0.45, "compensate"),
    ]


def test_a_missing_name_defaults_to_the_file_stem(tmp_path: Path) -> None:
    sc = load_scenario(write(tmp_path, "duration = 10.0\n", "my_case.toml"))
    assert sc.name == "my_case" and sc.duration == 10.0


# ---- errors that name the field and the value -----------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            '[team]\nrobots = 5\ntopology = "edges"\nedges = [[1, 2], [2, 3], [3, 4], [4, 7]]\n',
            ["team", "edge (4, 7) names robot 7", "[1, 2, 3, 4, 5]"],
        ),
        (
            '[team]\nrobots = 5\n[[faults]]\nrobot = 9\nkind = "stop"\nt_start = 10.0\n',
            ["faults[0].robot = 9", "1..5"],
        ),
        ('[team]\ntopology = "hexagon"\n', ["team.topology", "'hexagon'"]),
        (
            '[[faults]]\nrobot = 1\nkind = "bias"\nt_start = 1.0\nvalue = [0.1, 0.2, 0.3]\n',
            ["faults[0].value = [0.1, 0.2, 0.3]", "needs 2 components"],
        ),
        ("colour = 3\n", ["colour", "Extra inputs are not permitted"]),
        ("[gains]\nk_o = -1.0\n", ["gains.k_o", "-1.0"]),
        ("[gains]\nko = 5.0\n", ["gains.ko", "Extra inputs"]),
        ("[team]\nrobots = 2\n", ["team.robots", "2"]),
        (
            '[team]\nrobots = 5\ntopology = "edges"\nedges = [[1, 2], [3, 4], [4, 5]]\n',
            ["connected", "[1, 2]", "[3, 4, 5]"],
        ),
        (
            '[[faults]]\nrobot = 1\nkind = "stop"\nt_start = 1.0\nvalue = [1.0, 0.0]\n',
            ["faults.0", "does not apply to stop"],
        ),
        ('[thresholds]\nmode = "magic"\n', ["thresholds", "magic"]),
        ("dt = 0.5\n", ["dt", "0.5"]),
    ],
)
def test_bad_file_is_refused_naming_field_and_value(
    tmp_path: Path, text: str, expected: list[str]
) -> None:
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    msg = str(info.value)
    assert msg.startswith(str(p))
    for part in expected:
        assert part in msg, (part, msg)


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read scenario file"):
        load_scenario(tmp_path / "absent.toml")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(write(tmp_path, "[team\nrobots = 5\n"))


# ---- overrides -------------------------------------------------------------------------------


@pytest.fixture
def experiment() -> Scenario:
    return load_scenario(SCENARIOS / "paper_experiment.toml")


def test_override_robots_and_topology(experiment: Scenario) -> None:
    sc = apply_overrides(experiment, robots=6, topology=TopologyKind.STAR)
    assert sc.team.robots == 6 and sc.ids == (1, 2, 3, 4, 5, 6)
    assert sc.topology().neighbours(1) == (2, 3, 4, 5, 6)
    assert sc.topology().neighbours(5) == (1,)
    assert experiment.team.robots == 5  # the original is untouched (frozen copy)


def test_override_topology_line_and_complete(experiment: Scenario) -> None:
    line = apply_overrides(experiment, topology=TopologyKind.LINE)
    assert line.topology().neighbours(5) == (4,) and line.topology().neighbours(1) == (2,)
    comp = apply_overrides(experiment, topology=TopologyKind.COMPLETE)
    assert comp.topology().neighbours(3) == (1, 2, 4, 5)


def test_override_dim_checks_fault_vectors() -> None:
    sim = load_scenario(SCENARIOS / "paper_sim.toml")
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.value = \[-0\.2, 0\.25\]: needs 3"):
        apply_overrides(sim, dim=3)
    sc = apply_overrides(sim, dim=3, clear_faults=True)
    assert sc.dim == 3 and sc.faults == ()


def test_override_dim_with_a_stop_fault(experiment: Scenario) -> None:
    sc = apply_overrides(experiment, dim=3)
    assert sc.dim == 3 and [f.label for f in sc.faults] == ["5:stop@60"]


def test_clear_faults_and_add_faults(experiment: Scenario) -> None:
    sc = apply_overrides(
        experiment, clear_faults=True, faults=["3:stop@40", "2:bias@30:value=0.1,0"]
    )
    assert [f.label for f in sc.faults] == ["3:stop@40", "2:bias@30"]
    assert sc.faults[1].value == (0.1, 0.0)
    kept = apply_overrides(experiment, faults=["3:stop@40"])
    assert [f.label for f in kept.faults] == ["5:stop@60", "3:stop@40"]


def test_override_robots_below_a_faulty_robot_is_refused(experiment: Scenario) -> None:
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.robot = 5: the team has robots 1\.\.4"):
        apply_overrides(experiment, robots=4)
    sc = apply_overrides(experiment, robots=4, clear_faults=True)
    assert sc.team.robots == 4


@pytest.mark.parametrize(
    ("spec", "part"), [("9:stop@60", "robot = 9"), ("5:explode@60", "--fault 5:explode@60")]
)
def test_bad_fault_override_is_refused(experiment: Scenario, spec: str, part: str) -> None:
    with pytest.raises(ScenarioError) as info:
        apply_overrides(experiment, faults=[spec])
    assert part in str(info.value)


def test_seed_and_duration_overrides(experiment: Scenario) -> None:
    sc = apply_overrides(experiment, seed=42, duration=30.0)
    assert (sc.seed, sc.duration) == (42, 30.0)


def test_with_overrides_dotted_paths(experiment: Scenario) -> None:
    sc = experiment.with_overrides(**{"gains.k_o": 20.0, "team.robots": 7})
    assert sc.gains.k_o == 20.0 and sc.team.robots == 7
    with pytest.raises(ScenarioError, match=r"gains\.k_o"):
        experiment.with_overrides(**{"gains.k_o": 0.0})
