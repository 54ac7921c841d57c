"""Robust trajectory optimisation (Sect. VI): derivatives, boundary conditions, solves."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sensitube import planning as pl
from sensitube.cli import main
from sensitube.robots import tilthex as th

RESIDUAL = [1.0, 1.0, 1.0, 0.1, 0.1, 0.1]


def small_problem(**changes) -> pl.PlanningProblem:
    """2 s, 40 steps: the straight line would put propeller 2 about 5 cm into the sphere."""
    settings = dict(start=[0.0, 0.0, 1.0, 0.0, 0.0, 0.0], goal=[1.2, 0.0, 1.0, 0.0, 0.0, 0.2],
                    obstacle=pl.Obstacle([0.6, 0.85, 1.0], 0.45), duration=2.0, dt=0.05)
    return pl.PlanningProblem(**(settings | changes))


def experiment_set(initial_position=0.005):
    return th.uncertainty(mass=0.15 / th.NOMINAL_MODEL.mass, initial_position=initial_position,
                          residual_wrench=RESIDUAL)


@pytest.fixture(scope="module")
def system():
    return th.make_system(residual_wrench=True)


@pytest.fixture(scope="module")
def solved(system):
    problem = small_problem()
    nominal_to = pl.TrajectoryOptimisation(problem, pl.NominalConstraints(), system=system)
    robust_to = pl.TrajectoryOptimisation(problem, pl.TubeConstraints(experiment_set()),
                                          system=system)
    return problem, (nominal_to, nominal_to.solve()), (robust_to, robust_to.solve())


def central_differences(function, z, h=1e-6):
    columns = []
    for j in range(z.size):
        step = np.zeros(z.size)
        step[j] = h
        columns.append((np.array(function(z + step)) - np.array(function(z - step))).ravel() / (2 * h))
    return np.column_stack(columns)


@pytest.mark.parametrize("dt, sensitivity_dt", [(0.05, None), (0.025, 0.05)])
def test_constraint_and_objective_gradients_match_finite_differences(system, dt, sensitivity_dt):
    problem = small_problem(dt=dt, sensitivity_dt=sensitivity_dt)
    optimisation = pl.TrajectoryOptimisation(problem, pl.TubeConstraints(experiment_set()),
                                             system=system, threads=2)
    z = np.random.default_rng(3).uniform(-0.05, 0.05, pl.N_FREE)
    g = optimisation.constraint_function
    exact = np.array(g.jacobian()(z, 0))
    numeric = central_differences(g, z)
    assert exact.shape == (18 * problem.n_steps, pl.N_FREE)
    scale = np.abs(exact).max()
    np.testing.assert_allclose(exact, numeric, rtol=1e-4, atol=1e-6 * scale)
    # the rows that hold the tubes are not trivially zero
    assert np.abs(exact[12::18]).max() > 1e-2
    # the threaded Jacobian IPOPT gets is the same Jacobian
    _, threaded = optimisation._parallel_jacobian(2)(z, [])
    np.testing.assert_allclose(np.array(threaded), exact, rtol=1e-12, atol=1e-12 * scale)
    f = optimisation.objective_function
    gradient = np.array(f.jacobian()(z, 0)).ravel()
    np.testing.assert_allclose(gradient, central_differences(f, z).ravel(), rtol=1e-4,
                               atol=1e-7 * np.abs(gradient).max())


@pytest.mark.parametrize("dt, sensitivity_dt, early, late",
                         [(0.05, None, 1e-9, 1e-9), (0.025, 0.05, 5e-4, 2e-5)])
def test_tube_rows_match_the_engine_tubes(system, dt, sensitivity_dt, early, late):
    """The kept-column propagation gives the tubes of the full propagation (eqs. 17, 27);
    on a coarser sensitivity grid, up to the linear interpolation of the output
    sensitivities (largest in the first tenths of a second, where the initial-state
    sensitivities change fastest)."""
    problem = small_problem(dt=dt, sensitivity_dt=sensitivity_dt)
    uncertainty = experiment_set()
    strategy = pl.TubeConstraints(uncertainty, epsilon_distance=1e-12, epsilon_input=1e-9)
    optimisation = pl.TrajectoryOptimisation(problem, strategy, system=system)
    free = np.random.default_rng(1).uniform(-0.05, 0.05, (6, 2))
    g = np.array(optimisation.constraint_function(free.reshape(-1, order="F"))).reshape(-1, 18)
    evaluation = pl.evaluate_plan(problem, problem.reference(free), uncertainty, problem.dt,
                                  system=system)
    error = np.abs(0.1 * g[:, 12:] - evaluation.margins[1:]).max(axis=1)
    later = evaluation.trajectory.t[1:] > 0.5
    assert error.max() < early and error[later].max() < late
    if sensitivity_dt is not None:  # the sensitivities really were interpolated
        assert error.max() > 1e-9
    u_min, u_max = th.input_bounds()
    lower = evaluation.trajectory.u - evaluation.input_tubes - u_min
    relative = (np.abs(u_max[0] * g[:, :6] - lower[1:]) / evaluation.input_tubes[1:]).max(axis=1)
    assert relative.max() < (0.1 if sensitivity_dt else 1e-9)
    assert relative[later].max() < (1e-2 if sensitivity_dt else 1e-9)


def test_both_plans_converge_and_meet_the_boundary_conditions(solved):
    problem, (_, nominal), (_, robust) = solved
    for plan in (nominal, robust):
        assert plan.converged, plan.status
        reference = plan.reference
        np.testing.assert_allclose(reference.derivative(0.0, 0), problem.start, atol=1e-12)
        np.testing.assert_allclose(reference.derivative(problem.duration, 0), problem.goal,
                                   atol=1e-9)
        for order in (1, 2):
            np.testing.assert_allclose(reference.derivative(0.0, order), 0.0, atol=1e-12)
            np.testing.assert_allclose(reference.derivative(problem.duration, order), 0.0,
                                       atol=1e-9)
        assert np.abs(plan.free).max() > 1e-3  # the solver moved away from the straight line


def test_nominal_grazes_and_robust_keeps_the_tube_clear(solved, system):
    problem, (nominal_to, nominal), (robust_to, robust) = solved
    straight = np.array(nominal_to.constraint_function(np.zeros(12))).reshape(-1, 18)
    assert straight[:, 12:].min() < -0.1  # the straight line hits the obstacle
    g_nominal = np.array(nominal_to.constraint_function(nominal.free.reshape(-1, order="F")))
    g_robust = np.array(robust_to.constraint_function(robust.free.reshape(-1, order="F")))
    assert g_nominal.min() > -1e-6 and g_robust.min() > -1e-6
    assert abs(g_nominal.reshape(-1, 18)[:, 12:].min()) < 1e-4  # active: it grazes
    uncertainty = experiment_set()
    on_grid = {name: pl.evaluate_plan(problem, plan.reference, uncertainty, problem.dt,
                                      system=system).summary
               for name, plan in (("nominal", nominal), ("robust", robust))}
    assert on_grid["robust"]["min_margin_m"] > -1e-6
    assert on_grid["nominal"]["min_margin_m"] < -0.5 * on_grid["nominal"]["tube_at_min_margin_m"]
    # the robust plan keeps a tube-sized extra clearance (tubes here are 0.1-0.4 mm)
    assert on_grid["robust"]["min_clearance_m"] > on_grid["nominal"]["min_clearance_m"] + 5e-5


def test_a_too_large_initial_position_bound_is_reported(system):
    with pytest.raises(ValueError, match="initial_position"):
        pl.TrajectoryOptimisation(small_problem(), pl.TubeConstraints(experiment_set(0.05)),
                                  system=system)


def test_problem_and_strategies_check_their_arguments():
    with pytest.raises(ValueError, match="whole number of steps"):
        small_problem(dt=0.07)
    with pytest.raises(ValueError, match="whole multiple of dt"):
        small_problem(dt=0.04, sensitivity_dt=0.05)
    with pytest.raises(ValueError, match="start must have length 6"):
        small_problem(start=[0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="obstacle radius"):
        pl.Obstacle([0.0, 0.0, 0.0], -1.0)
    with pytest.raises(ValueError, match="residual_wrench"):
        pl.TubeConstraints(th.physical_uncertainty()).columns(46)


def test_count_violations():
    problem = small_problem()
    safe = problem.safe_distance
    nominal = np.full((5, 6), safe + 0.01)

    class Evaluation:
        distances = nominal
        distance_tubes = np.full((5, 6), 0.005)

    runs = np.stack([nominal, nominal - 0.012, nominal + 0.004])
    runs[2, 3, 1] = safe + 0.01 + 0.006
    result = pl.count_violations(runs, Evaluation, problem)
    assert result["samples"] == 3 and result["violations"] == 1
    assert result["outside_tube"] == 2
    assert result["min_clearance_m"] == pytest.approx(-0.002)
    assert result["max_beyond_tube_m"] == pytest.approx(0.007)


SCENARIO = """
duration = 2.0
dt = 0.05
sensitivity_dt = 0.05
verification_dt = 0.025
samples = 6
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [1.2, 0.0, 1.0, 0.0, 0.0, 0.2]
[obstacle]
centre = [0.6, 0.85, 1.0]
radius = 0.45
[uncertainty]
residual_wrench = [1.0, 1.0, 1.0, 0.1, 0.1, 0.1]
"""


@pytest.mark.slow
@pytest.mark.parametrize("truth", [True, False])
def test_plan_command_writes_the_summary_and_figures(tmp_path, monkeypatch, truth):
    if not truth:  # as when sensitube.robots.truth is not installed
        monkeypatch.setattr(pl, "_truth_model", lambda: None)
    scenario = tmp_path / "plan.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "out"
    assert main(["plan", "--scenario", str(scenario), "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["robust"]["mc_truth"] is None) is not truth
    if truth:
        assert summary["robust"]["mc_truth"]["samples"] == 6
    for name in ("robust", "nominal"):
        entry = summary[name]
        for key in ("converged", "setup_s", "solve_time_s", "iterations", "cost", "min_margin_m"):
            assert key in entry
        assert entry["converged"] is True
        assert entry["mc"]["samples"] == 6 and 0 <= entry["mc"]["violations"] <= 6
    assert summary["robust"]["min_margin_m"] > summary["nominal"]["min_margin_m"]
    assert summary["scenario"]["samples"] == 6 and "sensitube_version" in summary
    assert summary["uncertainty"]["residual_wrench_source"] == "scenario"
    for figure in ("distances.png", "paths.png", "inputs.png"):
        assert (out / figure).stat().st_size > 10_000


def test_plan_command_rejects_unknown_keys(tmp_path, capsys):
    scenario = tmp_path / "bad.toml"
    scenario.write_text("[obstacle]\ncenter = [0.0, 0.0, 0.0]\n")
    assert main(["plan", "--scenario", str(scenario), "--out", str(tmp_path / "o")]) == 2
    assert "unknown key 'obstacle.center'" in capsys.readouterr().err


def test_uncertainty_sets_of_the_scenario():
    from sensitube.commands.plan import SCHEMA
    from sensitube.scenario import resolve

    experiment, info = pl.uncertainty_from(resolve(
        {"uncertainty": {"residual_wrench": RESIDUAL, "initial_position": 0.004}}, SCHEMA, "t"))
    bounds = experiment.semi_axes
    assert bounds.size == 28 + 18
    assert bounds[0] == pytest.approx(0.15) and np.all(bounds[1:22] == 0)
    np.testing.assert_allclose(bounds[22:28], RESIDUAL)
    np.testing.assert_allclose(bounds[28:31], 0.004)
    assert np.all(bounds[31:] == 0) and info["residual_wrench_source"] == "scenario"
    physical, info = pl.uncertainty_from(resolve({"uncertainty": {"set": "physical"}}, SCHEMA, "t"))
    bounds = physical.semi_axes
    nominal = th.nominal_parameters()
    np.testing.assert_allclose(bounds[0], 0.1 * nominal[0])
    np.testing.assert_allclose(bounds[1:4], 0.01)
    np.testing.assert_allclose(bounds[4:22], 0.1 * nominal[4:22])
    assert np.all(bounds[22:28] == 0) and np.all(bounds[28:31] == 0.005)
    assert info["set"] == "physical"
