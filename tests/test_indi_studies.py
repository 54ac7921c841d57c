"""The quadrotor's sampled-data INDI in the studies (issue 22): ``[controller] kind =
"indi"`` with its sample period, integrator and sub-steps; the study's dt derived from the
sample period or checked against it; ``validate`` (tubes of order 1 and 2, the adversarial
search, figures) and ``plan`` end to end on reduced sizes."""

from __future__ import annotations

import json
import math
import re

import pytest

from sensitube.cli import main
from sensitube.robots import get_robot, quadrotor_indi as qi, with_controller
from sensitube.studies import RobotPlanConfig, ValidationConfig
from sensitube.studies.config import ControllerConfig
from sensitube.studies.residual_config import ResidualConfig
from sensitube.studies.scenario import ScenarioError

QUADROTOR = get_robot("quadrotor")
#: A short move (0.45 m in 1 s), one case, few runs: seconds per campaign.
REDUCED = """\
duration = 1.0
samples = {samples}
worst_case_times = [0.5, 1.0]
{extra}
[controller]
kind = "indi"
{controller}
[[case]]
start = [0.0, 0.0, 1.0, 0.0]
goal = [0.4, 0.2, 1.1, 0.3]
"""


def _scenario(tmp_path, samples=10, extra="", controller="", name="indi.toml"):
    path = tmp_path / name
    path.write_text(REDUCED.format(samples=samples, extra=extra, controller=controller))
    return path


# --------------------------------------------------------------------------- the table
def test_indi_table_takes_its_defaults_and_derives_dt():
    config = ValidationConfig.from_mapping({"controller": {"kind": "indi"}}, robot=QUADROTOR)
    controller = config.controller
    assert (controller.sample_period, controller.integrator, controller.substeps) == (
        qi.INDI_SETTINGS["sample_period"], "euler", 1)
    assert (controller.position_pole, controller.attitude_pole) == (math.sqrt(5.0),
                                                                    math.sqrt(150.0))
    assert config.dt == 0.02 and config.n_steps == 150  # dt is the sample period
    echo = config.as_dict()
    assert echo["dt"] == 0.02 and echo["controller"]["kind"] == "indi"
    robot = controller.apply_to(QUADROTOR)
    assert isinstance(robot, qi.QuadrotorINDIRobot) and robot.sample_period == 0.02
    for name, value in vars(qi.CLSS_PY_GAINS).items():
        assert getattr(robot.gains, name) == pytest.approx(value, rel=1e-14), name
    # derived values follow the controller when it changes, given ones stay
    back = config.replace(controller=controller.replace(kind="continuous"))
    assert back.dt == 0.01 and back.controller == ControllerConfig()
    faster = config.replace(controller=controller.replace(sample_period=0.01))
    assert faster.dt == 0.01 and faster.controller.position_pole == math.sqrt(5.0)
    given = ValidationConfig.from_mapping(
        {"dt": 0.005, "controller": {"kind": "indi", "sample_period": 0.005,
                                     "integrator": "rk4", "substeps": 3,
                                     "position_pole": 2.0, "attitude_pole": 8.0}},
        robot=QUADROTOR)
    assert given.dt == 0.005
    robot = given.controller.apply_to(QUADROTOR)
    assert (robot.sample_period, robot.integrator, robot.substeps) == (0.005, "rk4", 3)
    assert robot.gains == qi.INDIGains.double_poles(2.0, 8.0)
    system = robot.make_system(compile=False)
    assert system.sample_period == 0.005 and system.discretisation.substeps == 3
    # the continuous default is unchanged: no sampling keys, dt 0.01, the triple poles
    default = ValidationConfig.from_mapping({}, robot=QUADROTOR)
    assert default.dt == 0.01 and default.controller.sample_period is None
    assert type(default.controller.apply_to(QUADROTOR)) is type(QUADROTOR)


def test_a_plan_takes_the_sample_period_as_dt():
    config = RobotPlanConfig.from_mapping({"controller": {"kind": "indi",
                                                          "sample_period": 0.05}},
                                          robot=QUADROTOR)
    assert config.dt == 0.05 and config.n_steps == 60
    assert RobotPlanConfig.from_mapping({}, robot=QUADROTOR).dt == 0.01  # the setting's


@pytest.mark.parametrize("controller, extra, robot, message", [
    ({"kind": "pid"}, {}, QUADROTOR, r"key 'controller.kind': expected one of continuous, "
                                     r"indi, got 'pid'"),
    ({"kind": "indi"}, {}, None, r"key 'controller.kind': the tilthex has no controller "
                                 r"'indi' \(the quadrotor's\)"),
    ({"kind": "indi", "sample_period": 0.0}, {}, QUADROTOR,
     r"key 'controller.sample_period': must be > 0"),
    ({"kind": "indi", "integrator": "rk45"}, {}, QUADROTOR,
     r"key 'controller.integrator': expected one of"),
    ({"kind": "indi", "substeps": 0}, {}, QUADROTOR, r"key 'controller.substeps': must be >= 1"),
    ({"kind": "indi", "substeps": 1.5}, {}, QUADROTOR,
     r"key 'controller.substeps': expected an integer"),
    ({"sample_period": 0.02}, {}, QUADROTOR,
     r"key 'controller.sample_period': only a sampled-data controller"),
    ({"kind": "continuous", "integrator": "rk4"}, {}, QUADROTOR,
     r"key 'controller.integrator': only a sampled-data controller"),
    ({"kind": "indi"}, {"dt": 0.01}, QUADROTOR,
     r"keys 'dt' = 0.01 s and 'controller.sample_period' = 0.02 s disagree"),
    ({"kind": "indi", "sample_period": 0.035}, {}, QUADROTOR,
     r"keys 'duration' and 'controller.sample_period': 3 s must be a whole number .* of "
     r"steps of 0.035 s"),
])
def test_bad_controller_tables_name_the_key(controller, extra, robot, message):
    with pytest.raises(ScenarioError, match=rf"^s\.toml: {message}"):
        ValidationConfig.from_mapping({"controller": controller, **extra}, "s.toml",
                                      robot=robot)


def test_indi_elsewhere_is_refused_naming_the_key():
    with pytest.raises(ScenarioError, match=r"^s\.toml: key 'controller.kind': the residual "
                                            r"study flies the robot's continuous controller"):
        ResidualConfig.from_mapping({"controller": {"kind": "indi"}}, "s.toml",
                                    robot=QUADROTOR)
    with pytest.raises(ScenarioError, match=r"keys 'dt' = 0.01 s and 'controller.sample_"
                                            r"period' = 0.05 s disagree"):
        RobotPlanConfig.from_mapping({"dt": 0.01, "controller": {"kind": "indi",
                                                                 "sample_period": 0.05}},
                                     "s.toml", robot=QUADROTOR)
    with pytest.raises(ValueError, match=r"^kind: the tilthex has no controller 'indi'"):
        with_controller(get_robot("tilthex"), "indi")
    with pytest.raises(ValueError, match=r"^sample_period: only a sampled-data controller"):
        with_controller(get_robot("tilthex"), "continuous", sample_period=0.02)


@pytest.mark.parametrize("argv, text, message", [
    (["--robot", "quadrotor"], '[controller]\nkind = "indi"\nsample_period = -1\n',
     r"key 'controller.sample_period': must be > 0"),
    (["--robot", "quadrotor"], '[controller]\nkind = "indi"\nintegrator = "heun"\n',
     r"key 'controller.integrator': expected one of euler, rk4, got 'heun'"),
    (["--robot", "quadrotor"], 'dt = 0.01\n[controller]\nkind = "indi"\n',
     r"keys 'dt' = 0.01 s and 'controller.sample_period' = 0.02 s disagree: .* set dt = "
     r"0.02 or leave dt out"),
    ([], '[controller]\nkind = "indi"\n',
     r"key 'controller.kind': the tilthex has no controller 'indi'"),
    (["--robot", "quadrotor"], '[controller]\nsubsteps = 2\n',
     r"key 'controller.substeps': only a sampled-data controller \(kind = \"indi\"\)"),
])
def test_the_cli_refuses_bad_indi_scenarios_in_one_line(tmp_path, capsys, argv, text, message):
    scenario = tmp_path / "bad.toml"
    scenario.write_text(text)
    out = tmp_path / "out"
    assert main(["validate", *argv, "--scenario", str(scenario), "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "Traceback" not in error, error
    assert str(scenario) in error and re.search(message, error), error
    assert not out.exists()


# --------------------------------------------------------------------------- end to end
def _validate(tmp_path, capsys, scenario, *flags):
    out = tmp_path / scenario.stem
    code = main(["validate", "--robot", "quadrotor", "--scenario", str(scenario),
                 "--out", str(out), "--json", "--quiet", *flags])
    captured = capsys.readouterr()
    assert code == 0, captured.err[-2000:]
    return json.loads(captured.out), out


def _assert_every_run_inside(summary, tube="proposed"):
    totals = summary["totals"]
    assert totals["inside"][tube] == totals["samples"], totals


def test_validate_indi_order_2_with_the_adversarial_search(tmp_path, capsys):
    """Euler at 50 Hz, tubes of order 2 (CasADi's virtual machine: no kernel build), the
    nonlinear worst cases: every run inside the order-2 and the order-1 tube."""
    scenario = _scenario(tmp_path, samples=12, extra="compile = false")
    summary, out = _validate(tmp_path, capsys, scenario, "--tube-order", "2", "--adversarial")
    assert summary["controller"]["kind"] == "indi"
    assert summary["controller"]["sample_period"] == 0.02
    assert summary["scenario"]["dt"] == 0.02 and summary["tube_order"] == 2
    _assert_every_run_inside(summary)
    _assert_every_run_inside(summary, "second_order")
    _assert_every_run_inside(summary, "first_order")
    case = summary["cases"][0]
    # the linear worst cases reach the tube (first order: a ratio near 1)
    assert 0.9 < case["worst_ratio"]["first_order"] < 1.1
    assert case["worst_ratio"]["second_order"] < 1.05
    adversarial = case["adversarial"]["by_set"]["ellipsoid"]
    assert adversarial["nonlinear_worst_ratio"] < 1.05  # against the order-2 tube
    for name in ("case0.png", "case0_deviation.png"):
        assert (out / name).stat().st_size > 10_000


def test_validate_indi_rk4_substeps_order_1(tmp_path, capsys):
    """RK4 with two sub-steps per period at 25 Hz, compiled kernels where a compiler is
    found: every run inside the first-order tube."""
    scenario = _scenario(tmp_path, samples=20, controller='sample_period = 0.04\n'
                         'integrator = "rk4"\nsubsteps = 2', name="rk4.toml")
    summary, out = _validate(tmp_path, capsys, scenario)
    assert summary["scenario"]["dt"] == 0.04
    assert (summary["controller"]["integrator"], summary["controller"]["substeps"]) == ("rk4", 2)
    _assert_every_run_inside(summary)
    assert summary["cases"][0]["worst_ratio"]["proposed"] == pytest.approx(1.0, abs=0.1)
    assert (out / "case0.png").is_file()


def test_plan_quadrotor_with_indi(tmp_path, capsys):
    """The planner on the sampled-data loop (sensitivity_stride 1, one step per period,
    20 Hz): the robust plan keeps every perturbed flight clear, the nominal one not."""
    scenario = tmp_path / "plan.toml"
    scenario.write_text('samples = 30\n[solver]\ntol = 1e-3\nmax_iter = 100\n'
                        '[controller]\nkind = "indi"\nsample_period = 0.05\n')
    out = tmp_path / "plan"
    assert main(["plan", "--robot", "quadrotor", "--scenario", str(scenario), "--out",
                 str(out), "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["controller"]["kind"] == "indi" and summary["problem"]["dt"] == 0.05
    robust, nominal = summary["robust"], summary["nominal"]
    assert robust["converged"] and nominal["converged"]
    assert robust["mc"]["violations"] == 0 and robust["adversarial"]["violations"] == 0
    assert nominal["mc"]["violations"] > 0
    assert robust["min_margin_m"] > -1e-6
    assert (out / "plan.png").is_file()


def test_bench_times_the_indi_quadrotor_per_step():
    from sensitube.cli.bench import SAMPLED_ROBOTS, _robot_figures

    assert SAMPLED_ROBOTS["quadrotor_indi"] == ("quadrotor", "indi")
    figures = _robot_figures("quadrotor", 3, "indi")
    assert (figures["n_steps"], figures["dt_s"], figures["n_uncertain"]) == (150, 0.02, 19)
    assert figures["propagate_tubes_us_per_step"] == pytest.approx(
        1e3 * figures["propagate_tubes_ms"] / 150)
    assert figures["propagate_then_tubes_us_per_step"] > 0
