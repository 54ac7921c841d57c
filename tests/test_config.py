"""The typed configurations of sensitube.studies.config: schema from the fields, strict
reading that names the file and the key, defaults in one place, JSON echo."""

from __future__ import annotations

import dataclasses
import re

import pytest

from sensitube.studies.config import (ControllerConfig, RobotConfig, StudyConfig, gains_from,
                                      open_table, setting, table, tables)
from sensitube.studies.scenario import Field, ScenarioError


@dataclasses.dataclass(frozen=True)
class Case(StudyConfig):
    start: tuple[float, ...] = setting(length=2, help="a pose")
    goal: tuple[float, ...] = setting((1.0, 1.0), length=2)


@dataclasses.dataclass(frozen=True)
class Bounds(StudyConfig):
    kind: str = setting("ellipsoid", choices=("ellipsoid", "box"))
    values: dict = open_table({"mass": 0.1})

    @classmethod
    def open_schema(cls, robot=None) -> dict:
        keys = ("mass",) if robot is None else robot
        return {key: Field("float", 0.1, minimum=0.0) for key in keys}


@dataclasses.dataclass(frozen=True)
class Example(StudyConfig):
    duration: float = setting(3.0, minimum=0.0, exclusive=True, help="T in s")
    samples: int = setting(500, minimum=1)
    adversarial: bool = setting(False)
    label: str | None = setting(None)
    times: tuple[float, ...] = setting([0.5, 1.0], min_length=1)
    joints: tuple[str, ...] | None = setting(None)
    controller: ControllerConfig = table(ControllerConfig)
    uncertainty: Bounds = table(Bounds)
    case: tuple[Case, ...] = tables(Case, ({"start": [0.0, 0.0]},))

    @classmethod
    def check(cls, resolved: dict, source: str) -> None:
        if max(resolved["times"]) > resolved["duration"]:
            raise ScenarioError(f"{source}: key 'times' beyond 'duration'")


def test_defaults_are_typed_and_frozen():
    config = Example.from_mapping()
    assert config.duration == 3.0 and config.samples == 500 and config.label is None
    assert config.times == (0.5, 1.0)
    assert config.controller == ControllerConfig()
    assert config.uncertainty.values == {"mass": 0.1}
    assert config.case == (Case(start=(0.0, 0.0), goal=(1.0, 1.0)),)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.samples = 3


def test_values_from_a_mapping_and_round_trip():
    data = {"duration": 4, "samples": 7, "label": "x", "joints": ["a", "b"],
            "controller": {"position_pole": 3.0},
            "uncertainty": {"kind": "box", "mass": 0.2},
            "case": [{"start": [1, 2], "goal": [3, 4]}, {"start": [5, 6]}]}
    config = Example.from_mapping(data, "s.toml")
    assert config.duration == 4.0 and isinstance(config.duration, float)
    assert config.joints == ("a", "b")
    assert config.uncertainty == Bounds(kind="box", values={"mass": 0.2})
    assert [c.start for c in config.case] == [(1.0, 2.0), (5.0, 6.0)]
    assert config.case[1].goal == (1.0, 1.0)
    plain = config.as_dict()
    assert plain["uncertainty"] == {"kind": "box", "mass": 0.2}
    assert plain["case"][0] == {"start": [1.0, 2.0], "goal": [3.0, 4.0]}
    assert Example.from_mapping(plain) == config


@pytest.mark.parametrize("data, key", [
    ({"duration": 0.0}, "duration"),
    ({"samples": 1.5}, "samples"),
    ({"adversarial": 1}, "adversarial"),
    ({"times": []}, "times"),
    ({"times": [0.5, float("nan")]}, "times[1]"),
    ({"controller": {"attitude_pole": -1}}, "controller.attitude_pole"),
    ({"uncertainty": {"kind": "cube"}}, "uncertainty.kind"),
    ({"uncertainty": {"mass": -0.1}}, "uncertainty.mass"),
    ({"uncertainty": {"inertia": 0.1}}, "uncertainty.inertia"),
    ({"case": [{"goal": [0, 0]}]}, "case[0].start"),
    ({"case": [{"start": [0, 0, 0]}]}, "case[0].start"),
    ({"case": []}, "case"),
    ({"speed": 3}, "speed"),
])
def test_bad_values_name_the_source_and_the_key(data, key):
    with pytest.raises(ScenarioError, match=rf"s\.toml: .*'{re.escape(key)}'"):
        Example.from_mapping(data, "s.toml")


def test_cross_key_check_and_robot_dependent_open_table():
    with pytest.raises(ScenarioError, match="times"):
        Example.from_mapping({"duration": 0.8})
    config = Bounds.from_mapping({"inertia": 0.3}, robot=("mass", "inertia"))
    assert config.values == {"mass": 0.1, "inertia": 0.3}
    with pytest.raises(ScenarioError, match="uncertainty|inertia"):
        Bounds.from_mapping({"inertia": 0.3})


def test_load_reads_toml_applies_overrides_and_names_the_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("samples = 9\n[controller]\nattitude_pole = 8.0\n", encoding="utf-8")
    config = Example.load(path, {"samples": None, "adversarial": True})
    assert (config.samples, config.adversarial, config.controller.attitude_pole) == (9, True, 8.0)
    assert Example.load(path, {"samples": 2}).samples == 2
    path.write_text("samples = [", encoding="utf-8")
    with pytest.raises(ScenarioError, match=rf"{path}: not valid TOML"):
        Example.load(path)
    with pytest.raises(ScenarioError, match="scenario file not found"):
        Example.load(tmp_path / "missing.toml")


def test_replace_checks_like_a_file():
    config = Example.from_mapping()
    assert config.replace(samples=3).samples == 3
    with pytest.raises(ScenarioError, match="samples"):
        config.replace(samples=0)


def test_an_unsupported_field_type_is_refused():
    @dataclasses.dataclass(frozen=True)
    class Broken(StudyConfig):
        weights: list = setting(None)

    with pytest.raises(TypeError, match="cannot have the type"):
        Broken.schema()


def test_controller_and_robot_tables():
    controller = ControllerConfig.from_mapping({"position_pole": 3.0})
    gains = controller.gains()
    assert gains.position_p == pytest.approx(27.0) and gains.attitude_p == pytest.approx(108.0)
    assert gains_from(Example.from_mapping({"controller": {"position_pole": 3.0}})) == gains
    assert gains_from({"controller": {"position_pole": 3.0, "attitude_pole": 6.0}}) == gains
    robot = RobotConfig.from_mapping({"urdf": "arm.urdf", "joints": ["j1"]})
    assert robot.joints == ("j1",) and robot.name is None
    with pytest.raises(ScenarioError, match="'joints'"):
        RobotConfig.from_mapping({"joints": []})


def test_replace_remembers_the_robot_and_checked_applies_the_checks():
    config = Bounds.from_mapping({"inertia": 0.3}, robot=("mass", "inertia"))
    assert config.replace(kind="box").values == {"mass": 0.1, "inertia": 0.3}
    with pytest.raises(ScenarioError, match="unknown key 'inertia'"):
        config.checked()  # checked for the default robot, which has no inertia
    assert config.checked(("mass", "inertia")) == config
    with pytest.raises(ScenarioError, match=r"<config>: key 'samples': must be >= 1"):
        Example(samples=0).checked()


# --------------------------------------------------------------------------- issue 25, 11
def scenario_seeds(folder):
    """The scenarios the fuzz starts from: each study's defaults written out as a
    scenario file (every key), the short campaigns of the test suite and the README's
    [robot] tables (the quadrotor; a two-link URDF arm)."""
    from fuzz_support import without_none
    from sensitube.studies.plan_config import PlanConfig
    from sensitube.studies.residual_config import ResidualConfig
    from sensitube.studies.validation_config import ValidationConfig

    (folder / "arm.urdf").write_text(TWO_LINK_ARM)
    tiny = {"duration": 1.0, "dt": 0.02, "samples": 2, "worst_case_times": [1.0],
            "case": [{"start": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                      "goal": [0.1, 0.0, 1.0, 0.0, 0.0, 0.0]}]}
    arm = {"duration": 0.2, "dt": 0.02, "samples": 2, "worst_case_times": [0.2],
           "compile": False, "robot": {"urdf": "arm.urdf"}}
    return [("validate", without_none(ValidationConfig().as_dict())),
            ("validate", tiny), ("validate", dict(tiny, robot={"name": "quadrotor"})),
            ("validate", arm),
            ("residual", without_none(ResidualConfig().as_dict())),
            ("residual", {"robot": {"name": "quadrotor"}}),
            ("plan", without_none(PlanConfig().as_dict()))]


TWO_LINK_ARM = """<robot name="two_link">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0 0 0.2" rpy="0 0 0"/><mass value="1.0"/>
    <inertia ixx="0.01" iyy="0.01" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0 0 0.2" rpy="0 0 0"/><mass value="0.5"/>
    <inertia ixx="0.005" iyy="0.005" izz="0.0005" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="20" velocity="3"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.4" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="3"/></joint>
</robot>
"""


@pytest.mark.parametrize("slow", [False, pytest.param(True, marks=pytest.mark.slow)],
                         ids=["default", "long"])
def test_mutated_scenarios_run_or_exit_2_in_one_line(tmp_path, monkeypatch, capsys, request,
                                                     slow):
    """Issue 25, 11: the scenario readers under mutation (types, ranges, unknown keys,
    unicode, huge and non-finite numbers, empty tables, broken bytes). Every mutation
    is accepted (the CLI stops where the campaign would start: the studies are stubbed)
    or refused with exit 2 and one line; never a traceback, a hang or 1 GB more."""
    import collections

    pytest.importorskip("hypothesis")
    from hypothesis import given, strategies as st

    import fuzz_support as fuzz

    if slow and "slow" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("the long fuzz runs with -m slow (FUZZ_EXAMPLES examples)")
    seeds = scenario_seeds(tmp_path)
    fuzz.stub_studies(monkeypatch)
    scenario, out = tmp_path / "scenario.toml", tmp_path / "out"
    counts = collections.Counter()

    @fuzz.fuzz_settings(fuzz.examples(request, 60), slow)
    @given(st.data())
    def check(data):
        verb, seed = data.draw(st.sampled_from(seeds))
        mutated, kind = fuzz.mutate(data.draw, seed)
        text = fuzz.to_toml(mutated)
        if data.draw(st.integers(0, 4)) == 0:
            raw, kind = fuzz.text_mutation(data.draw, text)
        else:
            raw = text.encode("utf-8")
        scenario.write_bytes(raw)
        with fuzz.guarded():
            outcome = fuzz.cli_outcome(capsys, [verb, "--scenario", str(scenario), "--out",
                                                str(out), "--quiet"])
        counts[outcome] += 1
        assert not out.exists()

    check()
    fuzz.report("scenarios" + (" (long)" if slow else ""), counts)
    assert sum(counts.values()) >= 10 and counts["accepted"] >= 1
