"""RobustTrajectoryProblem(tube_order=2): second-order tubes through the offsets' fixed point.

The binding setting of tests/test_robust_problem.py (the mass-spring-damper with PID
of conftest, x <= 1.03 on a 0 -> 1 m move, uncertain mass, damping and initial
position): the first-order plan rides its tube at t = 1.04 s, where the second-order
term is 2.3 mm, so the exact order-2 tube crosses the bound by 2.5 mm there.
"""

import json

import numpy as np
import pytest

import sensitube as st
from sensitube.planning.tube_order import OFFSET_TOLERANCE, offset_change

from conftest import msd_control, msd_dynamics, msd_integrator
from test_robust_problem import DT, N_STEPS, P, Q0, UPPER, position, uncertainty


@pytest.fixture(scope="module")
def system():
    return st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=2, n_u=1, n_p=3, n_r=3,
                               controller_dynamics=msd_integrator, n_xi=1)


def make(system, tube_order=1, **options):
    """The problem of tests/test_robust_problem.py (``make_problem``) with ``tube_order``."""
    reference = st.PolynomialReference([0.0], [1.0], 2.0, order=7, n_free=2)
    problem = st.RobustTrajectoryProblem(system, reference, P, Q0, uncertainty(), dt=DT,
                                         n_steps=N_STEPS, tube_order=tube_order, **options)
    problem.minimise(lambda q, u, p: -q[0])
    problem.output_constraint(position, upper=UPPER, name="x")
    problem.input_constraint(lower=-20.0, upper=20.0)
    return problem


@pytest.fixture(scope="module")
def solved(system):
    first, second = make(system, 1), make(system, 2)
    return first, second, first.solve(robust=True), second.solve(robust=True)


def _exact_order_2_margins(system, reference):
    """The plan's slacks with the order-2 tubes, computed here from the core alone."""
    u = uncertainty()
    trajectory = system.propagate(Q0, P, reference, DT, N_STEPS, order=2,
                                  parameters=u.parameter_bounds > 0,
                                  initial_states=u.initial_state_bounds > 0)
    output = st.output_sensitivity(trajectory, position)
    x = UPPER - output.y[:, 0] - u.output_tubes(output, order=2)[:, 0]
    inputs = u.input_tubes(trajectory, order=2)[:, 0]
    return np.stack([x, trajectory.u[:, 0] - inputs + 20.0, 20.0 - trajectory.u[:, 0] - inputs],
                    axis=1)


def test_the_order_2_plan_holds_the_order_2_tubes_the_order_1_plan_does_not(system, solved):
    first, second, plan_1, plan_2 = solved
    assert plan_1.converged and plan_2.converged
    assert plan_1.tube_order == 1 and plan_2.tube_order == 2
    exact_2 = _exact_order_2_margins(system, plan_2.reference)
    np.testing.assert_allclose(plan_2.margins, exact_2, rtol=0, atol=1e-12)  # what it reports
    # the fixed point's residual bounds the violation (tube_order module docstring)
    tolerance = OFFSET_TOLERANCE * plan_2.tube_offsets.max(axis=0) + 1e-7
    assert np.all(exact_2[1:] >= -tolerance)
    assert exact_2[1:, 0].min() < 1e-4                        # and the bound is active
    # the first-order plan rides its own tube and breaks the order-2 one
    assert plan_1.margin >= 0.0
    violated = _exact_order_2_margins(system, plan_1.reference)
    assert violated[1:, 0].min() < -2e-3
    np.testing.assert_allclose(second.evaluate(plan_1.reference)["margins"], violated,
                               rtol=0, atol=1e-12)
    # order 2 costs progress, and keeps a first-order margin of about the second-order term
    assert plan_2.cost > plan_1.cost
    assert first.evaluate(plan_2.reference)["margins"][:, 0].min() > 2e-3


def test_the_fixed_point_converges(system, solved):
    """The offsets stop moving within a few rounds, and the returned offsets are the
    shortfall at the solution to the tolerance (the fixed point)."""
    _, second, _, plan = solved
    assert plan.offsets_converged and 1 <= plan.repair_rounds <= 3
    assert 0.0 <= plan.offset_change <= OFFSET_TOLERANCE
    shortfall, _ = second._check_grid(plan.coefficients.reshape(-1))
    epsilon = second._row_epsilons()
    assert offset_change(plan.tube_offsets.T, shortfall, epsilon) <= OFFSET_TOLERANCE
    assert plan.tube_offsets[:, 0].max() > 5e-3     # the second-order term of x, in m
    # one round fewer leaves the offsets moving: the stopping rule is what ends it
    capped = make(system, 2, max_repair_rounds=plan.repair_rounds - 1).solve(robust=True)
    assert not capped.offsets_converged and capped.offset_change > OFFSET_TOLERANCE


def test_a_warm_start_reaches_the_same_fixed_point(system, solved):
    _, second, _, plan = solved
    warm = second.solve(robust=True, start=second.solve(robust=False))
    assert warm.offsets_converged and warm.tube_order == 2
    np.testing.assert_allclose(warm.coefficients, plan.coefficients, rtol=0, atol=1e-4)
    assert warm.margin >= -OFFSET_TOLERANCE * warm.tube_offsets.max() - 1e-7


def test_order_1_is_unchanged(system, solved):
    """The default is order 1, with the repair of before (none here: stride 1); an
    order-2 problem evaluates with order 1 on request exactly as an order-1 one. (Order-1
    plans were also checked bit for bit against the code before tube_order, on this
    problem with strides 1 and 5 and on the Tilthex's default plan.)"""
    first, second, plan_1, _ = solved
    np.testing.assert_array_equal(second.evaluate(plan_1.reference, tube_order=1)["margins"],
                                  plan_1.margins)
    again = st.RobustTrajectoryProblem(system, first.reference, P, Q0, uncertainty(), dt=DT,
                                       n_steps=N_STEPS)
    again.minimise(lambda q, u, p: -q[0])
    again.output_constraint(position, upper=UPPER, name="x")
    again.input_constraint(lower=-20.0, upper=20.0)
    assert again.tube_order == 1
    again = again.solve(robust=True)
    assert again.tube_order == 1 and again.offset_change == 0.0 and again.repair_rounds == 0
    np.testing.assert_array_equal(again.coefficients, plan_1.coefficients)
    np.testing.assert_array_equal(again.margins, first.evaluate(plan_1.reference)["margins"])
    assert plan_1.summary()["tube_order"] == 1


@pytest.mark.parametrize("value", [4, 0, True, 1.5, "2"])
def test_a_bad_tube_order_is_named(system, value):
    with pytest.raises(ValueError, match="tube_order must be 1, 2 or 3"):
        make(system, value)
    with pytest.raises(ValueError, match="tube_order must be 1, 2 or 3"):
        make(system).evaluate(np.zeros(2), tube_order=value)


def test_the_order_3_plan_holds_its_tubes_the_order_2_term_plus_the_third(system, solved):
    """tube_order=3: the output row's tube is its order-2 tube plus third_order_radius
    (computed here apart), the input rows' stay of order 2; the fixed point holds them,
    and the plan gives up progress for it. An MPC refuses the order."""
    _, _, _, plan_2 = solved
    problem = make(system, 3)
    plan_3 = problem.solve(robust=True)
    assert plan_3.converged and plan_3.tube_order == 3
    u = uncertainty()
    exact = _exact_order_2_margins(system, plan_3.reference)
    third = st.third_order_radius(system, u, Q0, P, plan_3.reference, DT, N_STEPS,
                                  rows=position)[:, 0]
    assert third.max() > 1e-5
    exact[:, 0] -= third
    np.testing.assert_allclose(plan_3.margins, exact, rtol=0, atol=1e-12)
    tolerance = OFFSET_TOLERANCE * plan_3.tube_offsets.max(axis=0) + 1e-7
    assert np.all(exact[1:] >= -tolerance)
    assert exact[1:, 0].min() < 1e-4  # the bound is active
    assert plan_3.cost > plan_2.cost
    with pytest.raises(ValueError, match="tube_order 1 or 2"):
        st.RobustMPC(problem, [], lambda q, p: q[0:1], horizon=1.0, replan_period=0.1)


@pytest.mark.parametrize("robot", [[], ["--robot", "quadrotor"]])
def test_the_scenario_key_is_strict(tmp_path, capsys, robot):
    """``tube_order`` in the Tilthex's and the generic robots' plan scenarios: 1 by
    default, 1, 2 or 3, else one line naming the file and the key (exit 2)."""
    from sensitube.cli import main
    from sensitube.studies import PlanConfig, RobotPlanConfig
    from sensitube.studies.scenario import ScenarioError

    assert PlanConfig().tube_order == 1 and RobotPlanConfig().tube_order == 1
    assert PlanConfig.from_mapping({"tube_order": 2}).tube_order == 2
    assert PlanConfig.from_mapping({"tube_order": 3}).tube_order == 3
    for bad in (4, 2.0, "2", True):
        with pytest.raises(ScenarioError, match="key 'tube_order'"):
            PlanConfig.from_mapping({"tube_order": bad})
    scenario = tmp_path / "bad.toml"
    scenario.write_text("tube_order = 4\n")
    assert main(["plan", *robot, "--scenario", str(scenario), "--out", str(tmp_path / "out"),
                 "--quiet"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1, error
    assert f"{scenario}: key 'tube_order': expected one of 1, 2, 3, got 4" in error
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit):  # argparse: --tube-order {1,2,3}
        main(["plan", "--tube-order", "4"])


@pytest.mark.slow
def test_the_cli_plans_with_tube_order_2(tmp_path, capsys):
    """``sensitube plan --tube-order 2`` on reduced sizes (a 0.05 s grid, the mass and the
    initial position uncertain: four columns, so the order-2 kernel compiles in seconds):
    summary.json says so, and the robust plan keeps its order-2 margins, its perturbed
    runs and its adversarial worst cases clear."""
    from sensitube.cli import main

    scenario = tmp_path / "plan.toml"
    scenario.write_text(
        "duration = 2.0\ndt = 0.05\nsensitivity_dt = 0.1\nverification_dt = 0.05\nsamples = 6\n"
        "start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]\ngoal = [1.2, 0.0, 1.0, 0.0, 0.0, 0.2]\n"
        "[obstacle]\ncentre = [0.6, 0.85, 1.0]\nradius = 0.45\n"
        "[uncertainty]\nresidual_wrench = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n")
    out = tmp_path / "out"
    assert main(["plan", "--scenario", str(scenario), "--tube-order", "2", "--out", str(out),
                 "--quiet", "--json"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary == json.loads(capsys.readouterr().out)
    assert summary["tube_order"] == 2 and summary["scenario"]["tube_order"] == 2
    robust = summary["robust"]
    assert robust["converged"] and robust["offsets_converged"]
    assert robust["min_margin_m"] > -1e-6
    assert robust["mc"]["violations"] == 0
    assert robust["adversarial"]["cases"] == 6 and robust["adversarial"]["violations"] == 0
