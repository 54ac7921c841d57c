"""The residual study beyond the Tilthex: the residual inputs of the quadrotor and of URDF
arms, their truth models, the observer on them, and the study end to end (small sizes)."""

from __future__ import annotations

import dataclasses
import json

import casadi as ca
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sensitube.cli import main
from sensitube.observers.momentum import first_order_filter
from sensitube.robots import get_robot
from sensitube.studies import ExecutionOptions
from sensitube.robots import quadrotor as qd
from sensitube.robots.quadrotor import QuadrotorTruth
from sensitube.robots.truths import truth_model
from sensitube.studies.residual import ResidualConfig, ResidualResult, run_residual
from sensitube.studies.residual_setup import ResidualSetup, residual_defaults

W_TEST = np.array([0.3, -0.2, 0.4, 0.004, -0.006, 0.003])


def _random_quadrotor_state(rng):
    R = Rotation.random(random_state=rng).as_matrix()
    return np.concatenate([rng.normal(size=3), R.reshape(-1, order="F"), rng.normal(size=6)])


# --------------------------------------------------------------------------- residual inputs
def test_quadrotor_residual_wrench_is_the_w_of_m_nudot_plus_h_equals_f_u_plus_w():
    """M nu_dot + h - F u = W at random states, with a CoM offset (so the frames matter:
    force in the world frame, moment about O in the body frame)."""
    rng = np.random.default_rng(4)
    p = qd.nominal_parameters(residual=True)
    p[4:7] = [0.01, -0.008, 0.012]
    p[16:] = W_TEST
    q, u = ca.SX.sym("q", 18), ca.SX.sym("u", 4)
    M, h, F = qd.rigid_body_terms(q, ca.DM(p[:16]))
    nu_dot = qd.dynamics(q, u, ca.DM(p))[12:18]
    residual = ca.Function("W", [q, u], [ca.mtimes(M, nu_dot) + h - ca.mtimes(F, u)])
    for _ in range(4):
        value = np.array(residual(_random_quadrotor_state(rng), rng.uniform(1e5, 4e5, 4)))
        np.testing.assert_allclose(value.ravel(), W_TEST, rtol=1e-9, atol=1e-12)
    # a zero wrench is the 16-entry plant, and the 16-entry system is unchanged
    x, v = _random_quadrotor_state(rng), rng.uniform(1e5, 4e5, 4)
    zero = qd.nominal_parameters(residual=True)
    np.testing.assert_array_equal(np.array(qd.dynamics(x, v, zero)),
                                  np.array(qd.dynamics(x, v, zero[:16])))
    assert qd.make_system(compile=False).n_p == 16
    assert qd.make_system(compile=False, residual=True).n_p == 22


def test_quadrotor_residual_sensitivities_match_finite_differences():
    """Pi w.r.t. the residual wrench (what the W_residual tubes are built from) against
    central differences of simulated flights."""
    system = qd.make_system(compile=False, residual=True)
    reference = qd.reference([0, 0, 1, 0], [0.5, -0.3, 1.2, 0.3], 1.0)
    q0, p = qd.hover_state([0, 0, 1, 0]), qd.nominal_parameters(residual=True)
    run = system.propagate(q0, p, reference, 0.01, 80)
    for j, step in ((16, 2e-3), (18, 2e-3), (21, 2e-5)):
        plus, minus = p.copy(), p.copy()
        plus[j] += step
        minus[j] -= step
        difference = (system.simulate(q0, plus, reference, 0.01, 80, p_controller=p).q
                      - system.simulate(q0, minus, reference, 0.01, 80, p_controller=p).q) \
            / (2 * step)
        scale = np.abs(difference).max()
        assert scale > 1e-3
        np.testing.assert_allclose(run.Pi[:, :, j], difference, atol=1e-5 * scale, rtol=0)


@pytest.fixture(scope="module")
def ur5():
    pytest.importorskip("adam")
    return get_robot("ur5")


def test_arm_residual_torque_adds_to_the_input(ur5):
    """closed_loop(residual=True): M theta_dd + h + D theta_d = tau + W, the controller
    unchanged."""
    n = ur5.robot.n_joints
    plain, with_w = ur5.make_system(compile=False), ur5.make_system(compile=False, residual=True)
    assert with_w.n_p == plain.n_p + n
    assert with_w.parameter_names[plain.n_p:] == ur5.residual_names
    rng = np.random.default_rng(2)
    p = ur5.nominal_parameters(residual=True)
    W = rng.normal(size=n)
    p[plain.n_p:] = W
    q = np.concatenate([rng.uniform(-1, 1, n), rng.normal(size=n)])
    x, r = np.concatenate([q, rng.normal(size=n)]), rng.normal(size=3 * n)
    p_n = ur5.nominal_parameters(residual=True)
    tau = np.array(with_w.control_law(x, r, p_n)).ravel()
    np.testing.assert_array_equal(tau, np.array(plain.control_law(x, r, p_n[:plain.n_p])).ravel())
    accel = np.array(with_w.closed_loop(x, r, p, p_n)).ravel()[n:2 * n]
    M, h, D = ur5.robot.numeric_terms(q[:n], q[n:], p[:plain.n_p])
    np.testing.assert_allclose(M @ accel + h.ravel() + D @ q[n:] - tau, W, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- truth models
def test_quadrotor_truth_without_its_effects_is_the_nominal_plant():
    robot = qd.QuadrotorRobot()
    ideal = QuadrotorTruth(rotor_drag=0.0, body_drag=(0, 0, 0), angular_drag=0.0,
                           disturbance_force=(0, 0, 0), disturbance_torque=(0, 0, 0))
    rng = np.random.default_rng(5)
    x, u = _random_quadrotor_state(rng), rng.uniform(1e5, 4e5, 4)
    p = qd.nominal_parameters()
    truth = np.array(ideal.dynamics(ca.DM(np.concatenate([x, u])), ca.DM(u), ca.DM(p))).ravel()
    np.testing.assert_allclose(truth[:18], np.array(qd.dynamics(x, u, p)).ravel(), rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_array_equal(truth[18:], 0.0)  # the rotors are at their command
    np.testing.assert_allclose(ideal.residual(robot, np.concatenate([x, u]), u, p), 0.0,
                               atol=1e-12)


@pytest.mark.parametrize("direction", ["up", "down"])
def test_quadrotor_truth_motors_lag_with_the_rotors_time_constants(direction):
    truth = QuadrotorTruth()
    tau = truth.time_constant_up if direction == "up" else truth.time_constant_down
    hover = qd.hover_input()
    command = hover * (1.1 if direction == "up" else 0.9) ** 2
    q = ca.SX.sym("q", 22)
    f = ca.Function("f", [q], [truth.dynamics(q, ca.DM(command), ca.DM(qd.nominal_parameters()))])
    dt, state = 1e-4, np.concatenate([qd.hover_state([0, 0, 1, 0]), hover])
    speeds = [np.sqrt(state[18:])]
    for _ in range(400):  # RK4, 40 ms
        k1 = np.array(f(state)).ravel()
        k2 = np.array(f(state + dt / 2 * k1)).ravel()
        k3 = np.array(f(state + dt / 2 * k2)).ravel()
        k4 = np.array(f(state + dt * k3)).ravel()
        state = state + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        speeds.append(np.sqrt(state[18:]))
    t = dt * np.arange(401)
    start, target = np.sqrt(hover), np.sqrt(command)
    expected = target + (start - target) * np.exp(-t / tau)[:, None]
    np.testing.assert_allclose(np.array(speeds), expected, rtol=1e-9)


def test_quadrotor_truth_residual_is_drag_against_the_velocity_plus_a_constant():
    robot, truth = qd.QuadrotorRobot(), QuadrotorTruth()
    constant = np.concatenate([truth.disturbance_force, truth.disturbance_torque])
    p = qd.nominal_parameters()

    def drag(velocity):
        q = np.concatenate([qd.hover_state([0, 0, 1, 0.4]), qd.hover_input()])
        q[12:15] = velocity
        return truth.residual(robot, q, q[18:], p) - constant  # motors at the command

    np.testing.assert_allclose(drag(np.zeros(3)), 0.0, atol=1e-15)
    for v in (np.array([1.0, 0.0, 0.0]), np.array([0.0, -0.7, 0.3])):
        force = drag(v)[:3]
        assert force @ v < -0.1 * (v @ v)  # at least 0.1 N s/m against the motion
        np.testing.assert_allclose(drag(2 * v), 2 * drag(v), rtol=1e-12, atol=1e-15)


def test_quadrotor_truth_rejects_bad_values():
    with pytest.raises(ValueError, match="time_constant_up"):
        QuadrotorTruth(time_constant_up=0.0)
    with pytest.raises(ValueError, match="body_drag must be 3"):
        QuadrotorTruth(body_drag=(0.1, 0.1))
    with pytest.raises(ValueError, match="rotor_drag"):
        QuadrotorTruth(rotor_drag=-1.0)


def test_arm_truth_without_its_effects_is_the_nominal_plant(ur5):
    from sensitube.robots.urdf import ArmTruth

    ideal = ArmTruth(coulomb_per_effort=0.0, armature_per_effort=0.0,
                     torque_offset_per_effort=0.0)
    n, p = ur5.robot.n_joints, ur5.nominal_parameters()
    rng = np.random.default_rng(6)
    x = np.concatenate([rng.uniform(-1, 1, n), rng.normal(size=2 * n)])
    r = rng.normal(size=3 * n)
    nominal = ur5.make_system(compile=False)
    truth = ideal.closed_loop(ur5, compile=False)
    np.testing.assert_allclose(np.array(truth.closed_loop(x, r, p, p)),
                               np.array(nominal.closed_loop(x, r, p, p)), rtol=1e-10, atol=1e-10)
    tau = np.array(nominal.control_law(x, r, p)).ravel()
    np.testing.assert_allclose(ideal.residual(ur5, x[:2 * n], tau, p), 0.0, atol=1e-10)


def test_arm_truth_residual_is_friction_armature_and_offset(ur5):
    """W = -I_a theta_dd - tau_f + tau_0 (module docstring), checked against the plant:
    M theta_dd + h + D theta_d - tau at the truth's acceleration."""
    from sensitube.robots.urdf import ArmTruth

    truth = ArmTruth()
    n, p = ur5.robot.n_joints, ur5.nominal_parameters()
    rng = np.random.default_rng(7)
    q, tau = np.concatenate([rng.uniform(-1, 1, n), rng.normal(size=n)]), 5 * rng.normal(size=n)
    qs, us = ca.SX.sym("q", 2 * n), ca.SX.sym("u", n)
    plant = ca.Function("f", [qs, us], [truth.dynamics(ur5.robot, qs, us, ca.DM(p))])
    accel = np.array(plant(q, tau)).ravel()[n:]
    M, h, D = ur5.robot.numeric_terms(q[:n], q[n:], p)
    W = truth.residual(ur5, q, tau, p)
    np.testing.assert_allclose(W, M @ accel + h.ravel() + D @ q[n:] - tau, rtol=1e-9, atol=1e-9)
    values = truth.joint_values(ur5.robot)
    # Coulomb friction opposes the motion, breakaway above it near zero speed
    level = lambda v: np.array(truth.friction(ur5.robot, ca.DM(np.full(n, v)))).ravel()  # noqa
    np.testing.assert_allclose(level(5.0), values["coulomb"], rtol=1e-9)
    np.testing.assert_allclose(level(-5.0), -values["coulomb"], rtol=1e-9)
    assert np.all(level(0.1) > values["coulomb"])
    np.testing.assert_array_equal(level(0.0), 0.0)


# --------------------------------------------------------------------------- observer on truths
def test_observer_recovers_the_constant_torque_offset_of_an_arm_truth(ur5):
    """Without friction and armature the arm truth's residual is the constant offset
    tau_0: the observer must return tau_0 (1 - exp(-K_O t)) during a move."""
    from sensitube.robots.urdf import ArmTruth

    truth = ArmTruth(coulomb_per_effort=0.0, armature_per_effort=0.0,
                     torque_offset_per_effort=0.01)
    setup = ResidualSetup(ur5, truth, compile=False)
    case = ur5.default_cases[0]
    dt, gain, steps = 0.002, 25.0, 500
    run = truth.closed_loop(ur5, compile=False).simulate(
        ur5.initial_state(case["start"]), ur5.nominal_parameters(),
        ur5.reference(case["start"], case["goal"], 1.0), dt, steps)
    estimate = setup.observe(run.q, run.u, dt, gain, ur5.nominal_parameters())
    offset = truth.joint_values(ur5.robot)["torque_offset"]
    expected = offset * (1 - np.exp(-gain * run.t))[:, None]
    assert np.abs(run.q[:, n_joints(ur5):]).max() > 0.5  # it moved
    np.testing.assert_allclose(estimate, expected, atol=2e-3 * offset.max())


def n_joints(arm):
    return arm.robot.n_joints


def test_observer_follows_the_filtered_true_residual_of_a_quadrotor_truth_flight():
    robot, truth = qd.QuadrotorRobot(), QuadrotorTruth()
    setup = ResidualSetup(robot, truth, compile=False)
    reference = robot.reference([0, 0, 1, 0], [1.0, -0.6, 1.5, 0.5], 1.5)
    q0 = truth.initial_state(robot, qd.hover_state([0.003, -0.002, 1.0, 0.0])[None])[0]
    p, dt, gain = qd.nominal_parameters(), 0.01, 20.0
    run = truth.closed_loop(robot, compile=False).simulate(q0, p, reference, dt, 400)
    estimate = setup.observe(truth.measured(run.q), run.u, dt, gain, p)
    true = truth.residual(robot, run.q, run.u, p)
    a = np.exp(-gain * dt)
    filtered = first_order_filter((1 - a) * 0.5 * (true[:-1] + true[1:]), a)
    scale = np.abs(true).max(axis=0)
    assert np.all(scale[:3] > 0.1)
    assert np.all(np.abs(estimate - filtered).max(axis=0) < 0.03 * scale)
    # and at the hold the estimate has settled on the constant part plus hover drag (0)
    constant = np.concatenate([truth.disturbance_force, truth.disturbance_torque])
    np.testing.assert_allclose(estimate[-1], constant, atol=0.02 * scale.max())


def test_a_controller_mass_offset_is_an_exact_plant_mass_offset_for_the_quadrotor():
    system = qd.make_system(compile=False)
    reference = qd.reference([0, 0, 1, 0], [1.0, -0.5, 1.5, 0.5], 1.0)
    q0, p = qd.hover_state([0.01, -0.01, 1.0, 0.0]), qd.nominal_parameters()
    m, d = p[0], -0.05
    controller, plant = p.copy(), p.copy()
    controller[0], plant[0] = m + d, m * m / (m + d)
    a = system.simulate(q0, p, reference, 0.01, 100, p_controller=controller)
    b = system.simulate(q0, plant, reference, 0.01, 100, p_controller=p)
    np.testing.assert_allclose(a.q, b.q, atol=1e-10)


# --------------------------------------------------------------------------- defaults
def test_default_moves_are_flyable_within_the_input_limits(ur5):
    for robot in (qd.QuadrotorRobot(), ur5):
        defaults = residual_defaults(robot)
        system = robot.make_system(compile=False)
        lower, upper = robot.input_bounds()
        steps = int(round((defaults.duration + defaults.hold) / defaults.dt))
        for move in defaults.calibration + (defaults.flight,):
            run = system.simulate(robot.initial_state(move["start"]),
                                  robot.nominal_parameters(),
                                  robot.reference(move["start"], move["goal"], defaults.duration),
                                  defaults.dt, steps)
            assert np.all(run.u >= lower) and np.all(run.u <= upper), (robot.name, move)


@pytest.mark.parametrize("name", ["tilthex", "quadrotor", "ur5"])
def test_every_robot_is_a_residual_robot_with_a_truth_plant(name):
    from sensitube.robots.base import ResidualRobot, TruthPlant

    if name == "ur5":
        pytest.importorskip("adam")
    robot = get_robot(name)
    assert isinstance(robot, ResidualRobot) and isinstance(truth_model(robot), TruthPlant)
    n_w = len(robot.residual_names)
    assert len(robot.residual_units) == n_w
    np.testing.assert_array_equal(robot.nominal_parameters(True)[-n_w:], 0.0)
    assert robot.make_system(compile=False, residual=True).n_p == \
        robot.make_system(compile=False).n_p + n_w


def test_a_robot_without_a_residual_study_is_named():
    class Spring:
        name = "spring"

    with pytest.raises(ValueError, match="'spring' has no residual study"):
        ResidualSetup(Spring())


@dataclasses.dataclass(frozen=True)
class _OwnDefaultsQuadrotor(qd.QuadrotorRobot):
    """A quadrotor whose residual defaults (and observer model) are its own."""

    def residual_defaults(self):
        q, u, p = ca.SX.sym("q", 18), ca.SX.sym("u", 4), ca.SX.sym("p", 16)
        still = ca.Function("still", [q, u, p], [ca.DM.zeros(6), ca.DM.zeros(6)])
        return dataclasses.replace(super().residual_defaults(), observer_gain=7.0,
                                   duration=2.5, momentum=lambda: still)


def _quadrotor_flight(robot):
    system = robot.make_system(compile=False)
    start, goal = [0.0, 0.0, 1.0, 0.0], [0.5, -0.3, 1.2, 0.3]
    run = system.simulate(robot.initial_state(start), robot.nominal_parameters(),
                          robot.reference(start, goal, 1.0), 0.01, 100)
    return run.q, run.u, robot.nominal_parameters()


def test_the_study_asks_the_robot_for_its_defaults_and_its_observer_model():
    """The configuration and the setup take what the robot's residual_defaults() gives:
    its observer gain and duration, and its momentum model (here one that sees nothing,
    so the estimate is zero where the generic model's is not)."""
    robot = _OwnDefaultsQuadrotor()
    config = ResidualConfig.from_mapping({}, robot=robot)
    assert config.observer_gain == 7.0 and config.duration == 2.5
    q, u, p = _quadrotor_flight(robot)
    own = ResidualSetup(robot).observe(q, u, 0.01, 20.0, p)
    generic = ResidualSetup(qd.QuadrotorRobot()).observe(q, u, 0.01, 20.0, p)
    np.testing.assert_array_equal(own, 0.0)
    assert np.abs(generic).max() > 1e-3  # the flight's accelerations, as W's lag


def test_the_tilthex_observer_is_its_closed_form():
    """The Tilthex's defaults carry the closed-form momentum, and the setup's estimate is
    exactly that of estimate_residual (the closed form), so its summaries are unchanged."""
    from sensitube.observers.momentum import estimate_residual
    from sensitube.robots.tilthex.momentum import momentum_function

    robot = get_robot("tilthex")
    assert residual_defaults(robot).momentum is momentum_function
    system = robot.make_system(compile=False)
    start, goal = [0.0] * 6, [0.4, -0.2, 0.3, 0.05, -0.05, 0.3]
    run = system.simulate(robot.initial_state(start), robot.nominal_parameters(),
                          robot.reference(start, goal, 1.0), 0.01, 100)
    p = robot.nominal_parameters()
    np.testing.assert_array_equal(ResidualSetup(robot).observe(run.q, run.u, 0.01, 20.0, p),
                                  estimate_residual(run.q, run.u, 0.01, 20.0, p))


def test_a_robot_without_residual_defaults_is_named():
    class Spring:
        name = "spring"

    with pytest.raises(ValueError, match="'spring' has no residual study"):
        residual_defaults(Spring())


def test_config_takes_the_robots_defaults():
    robot = qd.QuadrotorRobot()
    config = ResidualConfig.from_mapping({}, robot=robot)
    defaults = residual_defaults(robot)
    assert config.mass_offsets_kg == defaults.mass_offsets
    assert config.flight.start == tuple(defaults.flight["start"])
    assert len(config.calibration) == 4 and len(config.calibration[0].goal) == 4
    assert config.truth.values["time_constant_up"] == QuadrotorTruth().time_constant_up
    from sensitube.studies.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=r"key 'flight.start': expected 4 numbers"):
        ResidualConfig.from_mapping({"flight": {"start": [0, 0, 1, 0, 0, 0]}}, robot=robot)
    with pytest.raises(ScenarioError, match="key 'truth.time_constant_down': must be > 0"):
        ResidualConfig.from_mapping({"truth": {"time_constant_down": 0.0}}, robot=robot)


# --------------------------------------------------------------------------- the study
def _check_study(result: ResidualResult, setup: ResidualSetup):
    """The summary's counts are those of the flights against the tubes, the figures'
    deviations are the truth flights flown again here, and the bounded-signal tube holds
    every flight."""
    summary = result.summary()
    flights = result.flights
    config = result.config
    assert summary["robot"] == setup.robot.name
    for kind, radius in flights.tubes.items():
        inside = np.all(np.abs(flights.deviation) <= radius * (1 + 1e-9) + 1e-12, axis=(1, 2))
        assert [f[f"inside_{kind}"] for f in summary["flights"]] == inside.tolist()
        assert summary["totals"][f"inside_{kind}"] == int(inside.sum())
    assert summary["totals"]["inside_time_varying_residual"] == len(config.mass_offsets_kg)
    # fly the truth again, independently of the study's batching
    truth_system = setup.truth.closed_loop(setup.robot, compile=False)
    start, goal = config.flight.start, config.flight.goal
    reference = setup.robot.reference(start, goal, config.duration)
    nominal = setup.robot.make_system(compile=False).simulate(
        setup.robot.initial_state(start), setup.robot.nominal_parameters(), reference,
        config.dt, config.n_steps)
    p_plant, p_controller, _ = setup.offset_parameters(np.asarray(config.mass_offsets_kg))
    for i, row in enumerate(summary["flights"]):
        q0 = setup.robot.initial_state(start)
        q0[setup.initial_rows] += row["initial_position_offset_m"]
        run = truth_system.simulate(setup.truth.initial_state(setup.robot, q0[None])[0],
                                    p_plant[i], reference, config.dt, config.n_steps,
                                    p_controller=p_controller[i])
        deviation = setup.positions(setup.truth.measured(run.q)) - setup.positions(nominal.q)
        np.testing.assert_allclose(flights.deviation[i], deviation, atol=1e-9)
        assert np.abs(deviation).max() > 1e-4  # the truth differs from the model
    # the bounds are what the observer saw on the calibration flights
    np.testing.assert_array_equal(
        result.residual_bounds,
        np.max([np.abs(e).max(axis=(0, 1)) for e in result.calibration.estimates], axis=0))
    return summary


def test_quadrotor_study_holds_its_flights_in_the_bounded_signal_tube(tmp_path):
    robot = qd.QuadrotorRobot()
    config = ResidualConfig.from_mapping({
        "compile": False, "duration": 2.0, "hold": 0.6, "dt": 0.02, "seed": 3,
        "calibration_repeats": 1, "mass_offsets_kg": [0.0, -0.05, 0.05],
        "calibration": [{"start": [0, 0, 1, 0], "goal": [-0.6, 0.4, 1.2, -0.3]}],
        "flight": {"start": [0, 0, 1, 0], "goal": [0.6, -0.4, 1.3, 0.3]}}, robot=robot)
    result = run_residual(config, robot, tmp_path / "out",
                          execution=ExecutionOptions(quiet=True))
    summary = _check_study(result, ResidualSetup(robot, compile=False))
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["totals"] == \
        summary["totals"]
    assert summary["mass_offset"]["applied_to"] == "controller"
    assert summary["residual_bound_names"] == list(qd.RESIDUAL_WRENCH_NAMES)
    for figure in ("residual_calibration.png", "fig3_tubes.png", "fig3_flights.png"):
        assert (tmp_path / "out" / figure).stat().st_size > 10_000


def test_ur5_study_holds_its_moves_in_the_bounded_signal_tube(ur5):
    config = ResidualConfig.from_mapping({
        "compile": False, "duration": 1.0, "hold": 0.3, "dt": 0.01, "seed": 5,
        "calibration_repeats": 1, "mass_offsets_kg": [0.0, -0.5, 0.5],
        "calibration": [{"start": [0.0, -1.2, 1.2, -1.57, -1.57, 0.0],
                         "goal": [-0.4, -1.4, 1.4, -1.3, -1.4, -0.3]}],
        "flight": {"start": [0.0, -1.2, 1.2, -1.57, -1.57, 0.0],
                   "goal": [0.5, -0.9, 1.0, -1.4, -1.57, 0.3]}}, robot=ur5)
    result = run_residual(config, ur5, execution=ExecutionOptions(quiet=True))
    summary = _check_study(result, ResidualSetup(ur5, compile=False))
    assert summary["mass_offset"] == {"parameter": "m_payload", "applied_to": "plant",
                                      "initial_position_unit": "rad",
                                      "position": "tip of the arm (root frame)"}
    assert len(summary["residual_bounds"]) == 6 and min(summary["residual_bounds"]) > 0


def test_cli_runs_the_quadrotor_and_writes_the_robot(tmp_path, capsys):
    scenario = tmp_path / "q.toml"
    scenario.write_text('compile = false\nduration = 1.0\nhold = 0.2\ndt = 0.02\n'
                        'calibration_repeats = 1\nmass_offsets_kg = [0.03]\n'
                        '[[calibration]]\nstart = [0, 0, 1, 0]\ngoal = [0.3, 0.2, 1.1, 0.2]\n'
                        '[flight]\nstart = [0, 0, 1, 0]\ngoal = [-0.3, 0.2, 1.2, 0.1]\n')
    assert main(["residual", "--robot", "quadrotor", "--scenario", str(scenario), "--out",
                 str(tmp_path / "o"), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["robot"] == "quadrotor" and printed["scenario"]["robot"]["name"] == "quadrotor"
    assert printed["gains"] == dataclasses.asdict(qd.DEFAULT_GAINS)
    assert len(printed["flights"]) == 1


def test_cli_names_a_wrong_pose_length_for_the_robot(tmp_path, capsys):
    scenario = tmp_path / "bad.toml"
    scenario.write_text('[robot]\nname = "quadrotor"\n[flight]\nstart = [0, 0, 1, 0, 0, 0]\n')
    assert main(["residual", "--scenario", str(scenario), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "key 'flight.start': expected 4 numbers" in error
    assert not (tmp_path / "o").exists()


def test_cli_names_a_robot_without_a_residual_study(tmp_path, capsys, monkeypatch):
    """A robot of the protocol without (M, h, F) or a truth model: exit 2, one line
    naming it, nothing written."""
    import sensitube.cli.residual as verb

    class Spring:
        name = "spring"

    monkeypatch.setattr(verb, "robot_from", lambda path, name: (Spring(), {}))
    out = tmp_path / "o"
    assert main(["residual", "--out", str(out), "--quiet"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "'spring'" in error and "key 'robot'" in error
    assert not out.exists()
