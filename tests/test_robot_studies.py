"""The studies and verbs on robots other than the Tilthex: validate, plan, bench."""

import json

import numpy as np
import pytest

from sensitube.cli import main
from sensitube.robots import get_robot, urdf

#: A URDF arm of example-robot-data that no other test and no default uses.
HELD_OUT = "so_arm_description/urdf/so101.urdf"


def _validate(tmp_path, capsys, *args, scenario: str | None = None):
    out = tmp_path / "out"
    argv = ["validate", "--out", str(out), "--json", "--quiet", *args]
    if scenario is not None:
        path = tmp_path / "scenario.toml"
        path.write_text(scenario)
        argv += ["--scenario", str(path)]
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured, out


def test_validate_quadrotor_keeps_the_runs_inside_and_names_the_robot(tmp_path, capsys):
    code, captured, out = _validate(tmp_path, capsys, "--robot", "quadrotor", "--samples", "15")
    assert code == 0
    summary = json.loads(captured.out)
    assert summary == json.loads((out / "summary.json").read_text())
    assert summary["robot"] == "quadrotor"
    assert summary["input_limits_unit"] == "rad^2/s^2"
    assert len(summary["cases"]) == len(get_robot("quadrotor").default_cases)
    assert len(summary["cases"][0]["start"]) == 4  # (x, y, z, yaw)
    assert summary["totals"]["inside"]["proposed"] == summary["totals"]["samples"] == 45
    for case in summary["cases"]:
        # the tubes are first order: the linear worst cases come close to them (at most
        # a few ten percent beyond: the under-actuated remainder, docs/robots.md)
        assert 0.8 < case["worst_ratio"]["proposed"] < 1.3
        assert case["nominal_inputs_within_limits"]
    assert sorted(p.name for p in out.glob("case*.png"))[:2] == ["case0.png", "case0_deviation.png"]


def test_a_held_out_urdf_arm_runs_through_validate(tmp_path, capsys):
    """An arm given by path; the tube is on its tip (an output of the joint angles)."""
    path = urdf.example_robot_path(HELD_OUT)
    code, captured, out = _validate(tmp_path, capsys, scenario=(
        f'compile = false\nsamples = 8\nworst_case_times = [1.0, 3.0]\n'
        f'[robot]\nurdf = "{path}"\n'))
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["robot"] == "so101" and summary["input_limits_unit"] == "N m"
    case = summary["cases"][0]
    assert case["inside"]["proposed"] == 8
    assert case["nominal_inputs_within_limits"]
    # the tube is on the tip, millimetres, not on joint angles (radians)
    assert 1e-4 < case["position_tube_median_m"] < 0.05
    assert case["worst_ratio"]["proposed"] > 0.8


def test_validate_an_arm_uses_the_tip_output(tmp_path):
    """The arm's validated position is its tip: the nominal centre of the case equals the
    forward kinematics of the nominal joint trajectory, and the tube is eq. (17) on
    [Pi_y Psi_y] (checked against output_sensitivity and tube_radius directly)."""
    import sensitube as st
    from sensitube.studies.validation import validate_case

    arm = get_robot({"urdf": str(urdf.example_robot_path(HELD_OUT))})
    system = arm.make_system(compile=False)
    case, p = arm.default_cases[0], arm.nominal_parameters()
    q0, reference = arm.initial_state(case["start"]), arm.reference(case["start"], case["goal"], 1.0)
    uncertainty = arm.uncertainty()
    result = validate_case(system, p, q0, reference, uncertainty, samples=4,
                           rng=np.random.default_rng(0), dt=0.01, n_steps=100,
                           worst_case_times=np.array([0.5]), output=arm.position)
    np.testing.assert_allclose(result.nominal_position, arm.robot.positions(result.nominal.q),
                               atol=1e-12)
    tip = st.output_sensitivity(result.nominal, arm.position)
    expected = st.tube_radius(np.concatenate([tip.Pi_y, tip.Psi_y], -1), uncertainty.W)
    np.testing.assert_allclose(result.tubes["proposed"], expected)
    # the worst-case runs along +-x, +-y, +-z at t = 0.5 s move the tip, to first order,
    # by the tube's radius along that axis
    signed = np.abs(result.worst_q[:, 50] - result.nominal_position[50])
    np.testing.assert_allclose(np.diag(signed[0::2]), expected[50], rtol=0.3)


@pytest.mark.parametrize("table, key", [
    ('[robot]\nname = "hexapod"\n', "robot.name"),
    ('[robot]\nurdf = "no/such/arm.urdf"\n', "robot.urdf"),
    ('[robot]\nurdf = "{ur5}"\njoints = ["elbow_joint", "no_joint"]\n', "robot.joints"),
    ('[robot]\nurdf = "{ur5}"\ntip = "no_link"\n', "robot.tip"),
    ('[robot]\nurdf = "{ur5}"\njoints = "elbow_joint"\n', "robot.joints"),
    ('[robot]\nname = "quadrotor"\n[uncertainty]\ntilt = 0.1\n', "uncertainty.tilt"),
    ('[robot]\nname = "quadrotor"\n[[case]]\nstart = [0, 0, 1, 0, 0, 0]\ngoal = [1, 0, 1, 0]\n',
     "case[0].start"),
])
def test_a_bad_robot_table_exits_2_with_one_line_naming_the_key(tmp_path, capsys, table, key):
    code, captured, out = _validate(tmp_path, capsys,
                                    scenario=table.replace("{ur5}", str(urdf.ur5_path())))
    assert code == 2
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and f"key '{key}'" in lines[0] and "scenario.toml" in lines[0]
    assert not out.exists()


def test_an_unknown_robot_option_exits_2(tmp_path, capsys):
    code, captured, out = _validate(tmp_path, capsys, "--robot", "hexapod")
    assert code == 2 and "key 'robot.name'" in captured.err and not out.exists()


def test_plan_quadrotor_robust_has_no_violation_nominal_some(tmp_path, capsys):
    """The robust plan keeps every perturbed flight clear; the nominal one, which grazes
    the obstacle, does not (on a 0.05 s grid instead of 0.01 s, for time: about 20 s)."""
    scenario = tmp_path / "plan.toml"
    scenario.write_text("dt = 0.05\nsamples = 30\n[solver]\ntol = 1e-3\nmax_iter = 100\n")
    out = tmp_path / "plan"
    assert main(["plan", "--robot", "quadrotor", "--scenario", str(scenario), "--out", str(out),
                 "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["robot"] == "quadrotor"
    robust, nominal = summary["robust"], summary["nominal"]
    assert robust["converged"] and nominal["converged"]
    assert robust["mc"]["violations"] == 0 and robust["mc"]["min_clearance_m"] > 0
    assert nominal["mc"]["violations"] > 0
    assert abs(nominal["clearance_m"]) < 1e-4          # the nominal plan grazes it
    assert robust["min_margin_m"] > -1e-6              # the robust one keeps the tube clear
    assert robust["clearance_m"] > 0.5 * robust["tube_radius_at_closest_m"]
    assert robust["input_tubes_within_limits"]
    assert (out / "plan.png").is_file()


def test_bench_times_each_robot_with_its_uncertain_quantities():
    from sensitube.cli.bench import _robot_figures

    figures = _robot_figures("quadrotor", 3)
    assert figures["n_uncertain"] == 16 + 3   # every parameter and the initial position
    assert figures["propagate_tubes_ms"] > 0 and figures["build_s"] > 0
    assert figures["propagate_then_tubes_ms"] > 0  # the two-step path, as a figure too
