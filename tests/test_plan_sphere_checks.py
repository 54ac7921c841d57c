"""The sphere plan study's checks beyond its own grid (studies/plan_verification.py): the
second (fine) time grid and the truth-model runs, their keys and their refusals."""

from __future__ import annotations

import dataclasses
import json

import casadi as ca
import numpy as np
import pytest

from sensitube.cli import main
from sensitube.robots import get_robot
from sensitube.robots.quadrotor import QuadrotorRobot, QuadrotorTruth
from sensitube.studies.plan import plan_robot
from sensitube.studies.plan_config import CHECKS_OFF, RobotPlanConfig
from sensitube.studies.scenario import ScenarioError

#: The quadrotor's move past a sphere (the fixture's of test_summaries_unchanged), on a
#: coarse 0.1 s grid: between its nodes the nominal plan cuts into the sphere.
COARSE = {"compile": False, "duration": 2.0, "dt": 0.1, "samples": 6, "seed": 5,
          "start": [0.0, 0.0, 1.0, 0.0], "goal": [1.5, 0.0, 1.0, 0.0],
          "obstacle": {"centre": [0.75, 0.3, 1.0], "radius": 0.25}}


def _config(**changes) -> RobotPlanConfig:
    robot = get_robot("quadrotor")
    return RobotPlanConfig.from_mapping({**COARSE, **changes, "robot": {"name": "quadrotor"}},
                                        robot=robot)


def _plan(config: RobotPlanConfig, truth=None):
    return plan_robot(get_robot("quadrotor"), config.plan_setting(), samples=config.samples,
                      seed=config.seed, compile=False, verification_dt=config.verification_dt,
                      truth=truth)


def _nominal_clearance(robot, plan, setting, dt: float) -> float:
    """The nominal closed loop of ``plan`` simulated on step ``dt``, independently of the
    study: the smallest clearance of its body points (rotor centres) to the sphere."""
    system = robot.make_system(compile=False)
    p = robot.nominal_parameters()
    run = system.simulate(robot.initial_state(setting.start), p, plan.reference, dt,
                          int(round(setting.duration / dt)))
    q = ca.SX.sym("q", system.n_q)
    points = ca.Function("points", [q], [robot.body_points(q, p)])
    centre = np.asarray(setting.obstacle_centre)
    distances = [np.linalg.norm(np.array(points(state)).T - centre, axis=1) for state in run.q]
    return float(np.min(distances)) - setting.obstacle_radius - setting.body_radius


def test_the_checks_are_off_by_default():
    config = _config()
    assert {key: getattr(config, key) for key in CHECKS_OFF} == CHECKS_OFF
    assert config.verification_steps == 0


def test_the_fine_grid_catches_what_the_coarse_grid_misses():
    """The nominal plan meets its constraints at the 0.1 s nodes; on the 0.01 s grid the
    same plan passes inside the sphere, and the fine grid's clearance is that of the
    plan's closed loop simulated on that step here."""
    config = _config(verification_dt=0.01)
    nominal, robust, _ = _plan(config)
    coarse, fine = nominal.summary(), nominal.summary()["fine_grid"]
    assert coarse["clearance_m"] > -1e-6  # the constraints hold at the nodes
    assert fine["clearance_m"] < -1e-4   # ... and not between them (0.7 mm inside)
    assert fine["dt_s"] == 0.01 and fine["mc"]["samples"] == 6
    assert "mc_truth" not in coarse  # no truth: no key
    setting = config.plan_setting()
    robot = get_robot("quadrotor")
    assert fine["clearance_m"] == pytest.approx(
        _nominal_clearance(robot, nominal.plan, setting, 0.01), abs=1e-9)
    assert coarse["clearance_m"] == pytest.approx(
        _nominal_clearance(robot, nominal.plan, setting, 0.1), abs=1e-9)
    # the robust plan's tube: exact on the fine grid, so its margin is what it is there
    assert robust.summary()["fine_grid"]["min_margin_m"] <= robust.summary()["min_margin_m"]


def test_a_truth_with_a_push_towards_the_sphere_brings_the_runs_closer():
    """The same draws on three truths that differ only in a constant force (N, world):
    pushed towards the sphere's side of the path (+y) the runs pass closer, pushed away
    they pass farther; the counts are those of the runs flown on the truth's grid."""
    config = _config(dt=0.05, verification_dt=0.01)
    clearances = {}
    for push in (-1.5, 0.0, 1.5):
        truth = QuadrotorTruth(disturbance_force=(0.0, push, 0.0))
        _, robust, _ = _plan(config, truth)
        entry = robust.summary()["mc_truth"]
        assert entry["samples"] == 6 and entry["dt_s"] == 0.01
        clearances[push] = entry["min_clearance_m"]
    assert clearances[1.5] < clearances[0.0] - 5e-3
    assert clearances[-1.5] > clearances[0.0] + 5e-3


def test_the_cli_reports_the_checks_that_are_asked_for(tmp_path, capsys):
    scenario = tmp_path / "plan.toml"
    scenario.write_text('compile = false\nduration = 2.0\ndt = 0.05\nsamples = 4\n'
                        'verification_dt = 0.01\ntruth_runs = true\n'
                        'start = [0.0, 0.0, 1.0, 0.0]\ngoal = [1.5, 0.0, 1.0, 0.0]\n'
                        '[obstacle]\ncentre = [0.75, 0.3, 1.0]\nradius = 0.25\n')
    out = tmp_path / "out"
    assert main(["plan", "--robot", "quadrotor", "--scenario", str(scenario), "--out",
                 str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["truth_model"] == "sensitube.robots.quadrotor.truth"
    assert summary["scenario"]["verification_dt"] == 0.01 and summary["scenario"]["truth_runs"]
    for name in ("robust", "nominal"):
        assert summary[name]["fine_grid"]["mc"]["samples"] == 4
        assert summary[name]["mc_truth"]["samples"] == 4
    table = capsys.readouterr().err
    assert "violations, truth model" in table and "fine grid" in table


@dataclasses.dataclass(frozen=True)
class _WithoutTruth(QuadrotorRobot):
    def truth_model(self, **values):
        raise ValueError("robot: 'quadrotor' has no truth model")


@pytest.mark.parametrize("changes, robot, message", [
    ({"verification_dt": 0.03}, None, r"keys 'duration' and 'verification_dt': 2 s must be "
                                      r"a whole number"),
    ({"truth_runs": True, "dt": 0.02, "controller": {"kind": "indi"}}, None,
     r"key 'truth_runs': only with the robot's continuous controller"),
    ({"verification_dt": 0.01, "dt": 0.02, "controller": {"kind": "indi"}}, None,
     r"key 'verification_dt': only with the robot's continuous controller"),
    ({"truth_runs": True}, _WithoutTruth(), r"key 'truth_runs': the quadrotor has no truth "
                                            r"model"),
])
def test_a_check_that_cannot_run_is_refused_naming_its_key(changes, robot, message):
    robot = get_robot("quadrotor") if robot is None else robot
    with pytest.raises(ScenarioError, match=message):
        RobotPlanConfig.from_mapping({**COARSE, **changes, "robot": {"name": "quadrotor"}},
                                     robot=robot)
