"""The MPC study and ``sensitube mpc`` on the quadrotor at reduced sizes: the collisions
are those of the flown nonlinear runs against obstacle geometry written here, the
summary has the keys of the issue, the report is whole.

The full-size scenario (the Tilthex, 200 runs) is in docs/mpc.md; here three robots fly a
2 s move with a 0.5 s horizon (kernels compile once, then the cache serves them)."""

import json
import math

import numpy as np
import pytest

from sensitube.cli import main
from sensitube.studies import ExecutionOptions
from sensitube.studies.mpc import MPCConfig, run_mpc
from sensitube.robots.quadrotor import QuadrotorRobot

SCENARIO = {
    "robot": {"name": "quadrotor"}, "start": [0.0, 0.0, 1.0, 0.0], "goal": [1.6, 0.0, 1.0, 0.0],
    "duration": 2.0, "hold": 0.4, "horizon": 0.5,
    "replan_period": 0.1, "samples": 3, "seed": 7, "batch_size": 1,
    "obstacle": [{"centre": [0.8, 0.7, 1.0], "radius": 0.2, "velocity": [0.0, -0.5, 0.0],
                  "appears_at": 0.3}],
    "uncertainty": {"residual_wrench": [0.3, 0.3, 0.3, 0.01, 0.01, 0.005]},
}
ARM = 0.17  # m: the quadrotor's arm length (QuadrotorModel), written here on purpose


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    config = MPCConfig.from_mapping(SCENARIO, robot=QuadrotorRobot())
    return run_mpc(config, out=tmp_path_factory.mktemp("mpc") / "out",
                   execution=ExecutionOptions(quiet=True))


def rotor_centres(q):
    """The four rotor centres (K, 3, 4) of quadrotor states (K, 18): position plus the
    rotation (column-major in q[3:12]) times the arms along body x and y."""
    R = q[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
    arms = ARM * np.array([[1, 0, -1, 0], [0, 1, 0, -1], [0, 0, 0, 0]], dtype=float)
    return q[:, 0:3, None] + R @ arms


def test_collisions_are_counted_on_the_nonlinear_runs_against_the_obstacle(result):
    """Every flown run's clearance, recomputed here from its states (the truth model's,
    as the planner measures them) and the sphere's motion, and the counts of the summary."""
    from sensitube.robots import quadrotor

    assert math.isclose(quadrotor.NOMINAL_MODEL.arm_length, ARM)
    obstacle = SCENARIO["obstacle"][0]
    body_radius = result.config.body_radius
    for name in ("robust", "nominal"):
        collided = 0
        for flight in result.flights[name]:
            t = flight.t
            centre = (np.array(obstacle["centre"])
                      + np.outer(t - obstacle["appears_at"], obstacle["velocity"]))
            distance = np.linalg.norm(rotor_centres(flight.states) - centre[:, :, None],
                                      axis=1).min(axis=1)
            clearance = np.where(t >= obstacle["appears_at"],
                                 distance - obstacle["radius"] - body_radius, np.inf)
            np.testing.assert_allclose(flight.clearance[:, 0], clearance, atol=1e-9)
            collided += bool(clearance.min() < 0)
            assert flight.collided == bool(clearance.min() < 0)
        entry = result.entries[name]
        assert entry["collisions"] == collided and entry["runs"] == SCENARIO["samples"]
        assert entry["min_clearance_m"] == pytest.approx(
            min(f.clearance.min() for f in result.flights[name]))


def test_a_run_through_the_obstacle_is_a_collision(result):
    """The same count on a path made to cross the sphere while it exists."""
    setup = result.setup
    obstacle = setup.obstacles[0]
    t = np.array([0.0, 0.5, 1.0])
    q = np.tile(setup.q0, (3, 1))
    q[:, 0:3] = obstacle.centre_at(t)   # the body at the centre: its rotors an arm away
    clearance = setup.clearances(t, q)
    assert np.isinf(clearance[0, 0])      # before it appears
    np.testing.assert_allclose(clearance[1:, 0], ARM - obstacle.radius - result.config.body_radius)


def test_every_run_is_flown_by_both_mpcs_and_counted_at_the_goal(result):
    """Both MPCs fly the same perturbed robots; a run reaches the goal when its position
    ends within goal_tolerance of the goal's, recounted here; the replannings stop
    min_remaining (horizon / 2) before the arrival."""
    goal, tolerance = np.array(SCENARIO["goal"][:3]), result.config.goal_tolerance
    for name in ("robust", "nominal"):
        entry = result.entries[name]
        reached = sum(np.linalg.norm(f.position[-1] - goal) <= tolerance
                      for f in result.flights[name])
        assert entry["reached_goal"] == reached
        # replannings at t = 0.1, 0.2, ...: anchors t + 0.1 up to T - horizon / 2 = 1.75 s
        assert entry["replannings"] == 3 * sum(k * 0.1 + 0.1 <= 1.75 + 1e-9 for k in range(1, 24))
        assert entry["solve_ms"]["median"] > 0 and entry["failed_solves"] >= 0
    for robust, nominal in zip(result.flights["robust"], result.flights["nominal"]):
        np.testing.assert_array_equal(robust.position[0], nominal.position[0])


def test_the_cli_writes_the_summary_of_the_issue_and_the_report(result, tmp_path, capsys):
    scenario = tmp_path / "mpc.toml"
    lines = ['start = [0.0, 0.0, 1.0, 0.0]', 'goal = [1.6, 0.0, 1.0, 0.0]',
             'duration = 2.0', 'hold = 0.4', 'horizon = 0.5', 'replan_period = 0.1',
             'seed = 7', '[robot]', 'name = "quadrotor"', '[[obstacle]]',
             'centre = [0.8, 0.7, 1.0]', 'radius = 0.2', 'velocity = [0.0, -0.5, 0.0]',
             'appears_at = 0.3', '[uncertainty]',
             'residual_wrench = [0.3, 0.3, 0.3, 0.01, 0.01, 0.005]']
    scenario.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    code = main(["mpc", "--scenario", str(scenario), "--samples", "3", "--out", str(out),
                 "--json"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    summary = json.loads((out / "summary.json").read_text())
    assert printed == summary
    assert summary["horizon"] == 0.5 and summary["replan_period"] == 0.1
    for name in ("robust", "nominal"):
        entry = summary[name]
        for key in ("collisions", "input_limit_violations", "min_clearance_m", "solve_ms",
                    "failed_solves", "reached_goal", "runs"):
            assert key in entry, key
        assert set(entry["solve_ms"]) == {"median", "p90", "p99", "max"}
        # the same scenario and seed as the fixture: the same counts
        for key in ("collisions", "input_limit_violations", "reached_goal", "runs"):
            assert entry[key] == result.entries[name][key]
    for name in ("tubes.png", "clearance.png", "paths.png", "solve_times.png", "report.html"):
        assert (out / name).stat().st_size > 1000, name
    page = (out / "report.html").read_text()
    assert "https://" not in page.split("<script>")[0]  # no external resources before plotly
    assert 'class="plot"' in page and "Plotly.newPlot" in page


def test_scenario_keys_are_strict(tmp_path, capsys):
    scenario = tmp_path / "bad.toml"
    scenario.write_text("[[obstacle]]\ncentre = [1.0, 0.0, 1.0]\nradius = 0.2\nspeed = 1.0\n")
    assert main(["mpc", "--scenario", str(scenario), "--out", str(tmp_path / "o")]) == 2
    assert "obstacle[0].speed" in capsys.readouterr().err
    scenario.write_text("horizon = 1.0\nreplan_period = 0.07\nhold = 1.0\n")  # 4 s / 0.07 s
    assert main(["mpc", "--scenario", str(scenario), "--out", str(tmp_path / "o")]) == 2
    assert "replan_period" in capsys.readouterr().err


def test_a_dask_cluster_flies_the_same_runs(result):
    """--scheduler: the runs go to the workers in batches (each task builds its
    own MPCs) and come back as in-process."""
    distributed = pytest.importorskip("distributed")
    from sensitube.studies.mpc import _campaign
    from sensitube.core.campaign import sample_deviations

    setup = result.setup
    d_p, d_q0 = sample_deviations(setup.uncertainty, np.random.default_rng(result.config.seed),
                                  2)
    d_p = d_p[:, :setup.p_robot.size]
    # worker processes, as docs/mpc.md asks: the tasks of one process take turns
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        flights = _campaign(setup, "robust", d_q0, d_p, scheduler=cluster.scheduler_address)
    for remote, local in zip(flights, result.flights["robust"][:2]):
        np.testing.assert_allclose(remote.position, local.position, atol=1e-9)
        np.testing.assert_array_equal(remote.failed, local.failed)


def test_both_mpcs_minimise_the_propeller_power(result):
    """The running cost of the quadrotor's MPCs is the rotors' power sum k_tau omega^3 =
    sum k_tau u^1.5, with the Hummingbird's k_tau = 0.016 m x 8.54858e-6 N/(rad/s)^2
    written here (not the plan study's squared speed, docs/mpc.md "The quadrotor")."""
    import casadi as ca

    setup = result.setup
    cost = setup.problem._running_cost
    q = np.array(setup.q0, dtype=float)
    q[12:15] = [0.8, -0.3, 0.2]  # a velocity: the squared speed would see it
    u = np.array([1.9e5, 2.1e5, 2.3e5, 1.7e5])
    value = float(ca.Function("cost", [], [cost(ca.DM(q), ca.DM(u), ca.DM(setup.p))])()["o0"])
    k_tau = 0.016 * 8.54858e-6
    assert value == pytest.approx(k_tau * np.sum(u ** 1.5), rel=1e-12)


def test_the_robust_quadrotor_mpc_keeps_the_rotor_limits_where_the_squared_speed_left_them():
    """Runs 4 and 9 of the quadrotor's default scenario (seed 2024) commanded squared rotor
    speeds of -4.7e4 and 16 rad^2/s^2 at the end of the move when both MPCs minimised the
    squared speed (its plans rode the tightened lower limit through the deceleration, and
    the truth's motor lag took them below it). Flown again on the truth model by the
    robust MPC, their commanded inputs stay within the Hummingbird's rotor speeds, 100 to
    838 rad/s, written here."""
    from sensitube.core.campaign import sample_deviations
    from sensitube.studies.mpc import _setup, fly

    robot = QuadrotorRobot()
    config = MPCConfig.from_mapping({"robot": {"name": "quadrotor"}, "samples": 10},
                                    robot=robot).checked(robot)
    assert config.seed == 2024 and config.goal == (2.5, 0.0, 1.0, 0.0)
    setup = _setup(config)
    d_p, d_q0 = sample_deviations(setup.uncertainty, np.random.default_rng(config.seed), 10)
    for i in (4, 9):
        flight = fly(setup, "robust", i, d_q0[i], d_p[i, :setup.p_robot.size], keep=True)
        assert not flight.input_violation
        assert flight.inputs.min() >= 100.0**2 and flight.inputs.max() <= 838.0**2, i
        assert flight.final_error <= config.goal_tolerance
