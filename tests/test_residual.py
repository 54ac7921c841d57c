"""Residual dynamics (Sect. V-B): truth model, momentum observer, bounds and the CLI."""

from __future__ import annotations

import dataclasses
import json
import re

import casadi as ca
import numpy as np
import pytest

from sensitube import BoundedSignal
from sensitube.cli import main
from sensitube.robots.tilthex.reference import rest_to_rest
from sensitube.observers.momentum import estimate_residual, first_order_filter, momentum_terms
from sensitube.studies.residual import FlightSettings, identify_residual_bounds
from sensitube.robots.tilthex import model as th
from sensitube.robots.tilthex import truth as tr

W_TEST = np.array([0.8, -0.5, 1.0, 0.02, -0.03, 0.01])


# --------------------------------------------------------------------------- observer
def test_first_order_filter_is_the_recurrence():
    rng = np.random.default_rng(0)
    increments, initial = rng.normal(size=(3, 37, 6)), rng.normal(size=(3, 6))
    expected = np.zeros((3, 38, 6))
    expected[:, 0] = initial
    for k in range(37):
        expected[:, k + 1] = 0.7 * expected[:, k] + increments[:, k]
    np.testing.assert_allclose(first_order_filter(increments, 0.7, initial), expected,
                               rtol=1e-13, atol=1e-13)


@pytest.fixture(scope="module")
def wrench_flight():
    """A nominal-model flight (CoM offset, fast yaw turn) with a constant wrench injected."""
    p = th.nominal_parameters(True)
    p[1:4] = [0.02, -0.015, 0.01]  # r_c != 0: M(q) varies, the M-dot term matters
    plant = p.copy()
    plant[22:28] = W_TEST
    reference = rest_to_rest([0, 0, 1, 0, 0, 0], [1.0, -0.5, 1.4, 0.03, -0.03, 2.0], 1.5)
    q0 = th.hover_state([0.0, 0.0, 1.0])
    run = th.make_system(True).simulate(q0, plant, reference, 0.01, 150, p_controller=p)
    return run, p


@pytest.mark.parametrize("gain", [20.0, 50.0])
def test_observer_recovers_a_constant_wrench_within_a_few_time_constants(wrench_flight, gain):
    run, p = wrench_flight
    estimate = estimate_residual(run.q, run.u, 0.01, gain, p)
    assert estimate.shape == (151, 6)
    np.testing.assert_array_equal(estimate[0], 0.0)
    # first order: r(t) = W (1 - exp(-K_O t)) while the robot accelerates and turns
    for steps in (1, 2, 5):
        t = 0.01 * steps
        np.testing.assert_allclose(estimate[steps], W_TEST * (1 - np.exp(-gain * t)),
                                   rtol=2e-3, atol=2e-4)
    # converged within a few time constants 1/K_O, to the discretisation error
    settled = run.t >= 3.0 / gain
    transient = np.abs(W_TEST) * np.exp(-gain * run.t[settled])[:, None]
    error = np.abs(estimate[settled] - W_TEST) - transient
    assert error[:, :3].max() < 2e-3 and error[:, 3:].max() < 2e-4
    assert np.abs(estimate[-1] - W_TEST).max() < 2e-3
    assert np.abs(run.q[:, 15:18]).max() > 1.5  # it did turn (rad/s)


def test_the_m_dot_term_is_needed_when_the_com_is_offset(wrench_flight):
    run, p = wrench_flight
    no_offset = p.copy()
    no_offset[1:4] = 0.0
    momentum, sigma = momentum_terms(run.q, run.u, p)
    assert momentum.shape == sigma.shape == (151, 6)
    # an observer that ignores the CoM offset (hence M-dot) misses the wrench
    estimate = estimate_residual(run.q, run.u, 0.01, 20.0, p)
    wrong = estimate_residual(run.q, run.u, 0.01, 20.0, no_offset)
    settled = run.t >= 0.25
    assert np.abs(wrong[settled] - W_TEST).max() > 20 * np.abs(estimate[settled] - W_TEST).max()


def test_observer_rejects_bad_arguments(wrench_flight):
    run, p = wrench_flight
    with pytest.raises(ValueError, match="q must have shape"):
        estimate_residual(run.q[:, :10], run.u, 0.01, 20.0, p)
    with pytest.raises(ValueError, match="u must have shape"):
        estimate_residual(run.q, run.u[:-1], 0.01, 20.0, p)
    with pytest.raises(ValueError, match="gain must be a finite number > 0"):
        estimate_residual(run.q, run.u, 0.01, 0.0, p)


# --------------------------------------------------------------------------- truth model
def test_truth_system_layout_and_controller():
    system = tr.make_truth_system()
    assert (system.n_q, system.n_u, system.n_p, system.n_r, system.n_xi) == (24, 6, 22, 18, 6)
    q18 = np.stack([th.hover_state([0, 0, 1], [0.02, -0.01, 0.3]), th.hover_state([1, 2, 3])])
    full = tr.truth_initial_state(q18)
    assert full.shape == (2, 24)
    np.testing.assert_allclose(full[0, 18:], th.hover_input(None, (0.02, -0.01, 0.3)))
    np.testing.assert_allclose(tr.truth_initial_state(q18[1]), full[1], rtol=1e-13)
    # the controller is the nominal one, on the first 18 states
    rng = np.random.default_rng(1)
    x = np.concatenate([full[0], rng.normal(size=6)])
    x[18:24] *= 1.3  # the rotors' actual speeds do not enter the control law
    r, p = rng.normal(size=18), th.nominal_parameters()
    expected = np.array(th.control(x[:18], x[24:], r, p)).ravel()
    np.testing.assert_allclose(np.array(system.control_law(x, r, p)).ravel(), expected,
                               rtol=1e-12)


def _rk4_flight(truth, q0, u, dt, steps):
    q = ca.SX.sym("q", 24)
    f = ca.Function("f", [q], [tr.truth_dynamics(q, u, th.nominal_parameters(), truth=truth)])
    k1 = f(q)
    k2 = f(q + dt / 2 * k1)
    k3 = f(q + dt / 2 * k2)
    k4 = f(q + dt * k3)
    step = ca.Function("step", [q], [q + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    return np.vstack([q0, np.array(step.mapaccum(steps)(q0)).T])


def test_truth_motors_lag_the_command_with_their_time_constant():
    truth = tr.DEFAULT_TRUTH
    tau = truth.motor_time_constant
    assert 0.020 <= tau <= 0.040
    q0 = tr.truth_initial_state(th.hover_state([0, 0, 1]))
    hover = q0[18:]
    command = 1.1**2 * hover  # a 10 % speed step
    states = _rk4_flight(truth, q0, command, 1e-3, 100)
    speed, target, start = np.sqrt(states[:, 18:]), np.sqrt(command), np.sqrt(hover)
    t = 1e-3 * np.arange(101)
    expected = target + (start - target) * np.exp(-t / tau)[:, None]
    np.testing.assert_allclose(speed, expected, rtol=1e-9)
    assert np.all(np.abs(speed[int(tau / 1e-3)] - (start + 0.632 * (target - start)))
                  < 0.01 * (target - start))


def test_truth_commands_are_clipped_to_the_motor_range():
    q0 = tr.truth_initial_state(th.hover_state([0, 0, 1]))
    _, upper = th.input_bounds()
    states = _rk4_flight(tr.DEFAULT_TRUTH, q0, np.full(6, 4 * upper[0]), 1e-3, 400)
    np.testing.assert_allclose(states[-1, 18:], upper, rtol=1e-5)


def test_truth_residual_is_drag_against_the_velocity_plus_a_constant():
    truth = tr.DEFAULT_TRUTH
    constant = np.concatenate([truth.disturbance_force, truth.disturbance_torque])

    def residual(velocity):
        q = tr.truth_initial_state(th.hover_state([0, 0, 1], [0.0, 0.0, 0.4]))
        q[12:15] = velocity
        return tr.true_residual(q, q[18:]) - constant  # motors at the command: no lag

    np.testing.assert_allclose(residual(np.zeros(3)), 0.0, atol=1e-15)
    for v in (np.array([1.0, 0.0, 0.0]), np.array([0.0, -0.7, 0.3])):
        drag = residual(v)
        assert drag[:3] @ v < -0.3 * (v @ v)  # at least 0.3 N s/m against the motion
        np.testing.assert_allclose(residual(2 * v), 2 * drag, rtol=1e-12, atol=1e-15)
    # no drag, no disturbance, no lag left: the truth is the nominal model
    ideal = dataclasses.replace(truth, rotor_drag=0.0, body_drag=(0, 0, 0), angular_drag=0.0,
                                disturbance_force=(0, 0, 0), disturbance_torque=(0, 0, 0))
    q = tr.truth_initial_state(th.hover_state([0, 0, 1]))
    q[12:18] = [0.5, -0.2, 0.1, 0.3, -0.2, 0.4]
    u = q[18:] * 1.05
    nominal = np.array(th.dynamics(q[:18], u, th.nominal_parameters())).ravel()
    q[18:] = u
    np.testing.assert_allclose(np.array(tr.truth_dynamics(q, u, th.nominal_parameters(),
                                                          truth=ideal)).ravel()[:18],
                               nominal, rtol=1e-12, atol=1e-12)


def test_truth_model_rejects_bad_values():
    with pytest.raises(ValueError, match="motor_time_constant"):
        tr.TruthModel(motor_time_constant=0.0)
    with pytest.raises(ValueError, match="body_drag must be 3"):
        tr.TruthModel(body_drag=(0.1, 0.1))
    with pytest.raises(ValueError, match="rotor_drag"):
        tr.TruthModel(rotor_drag=-1.0)
    with pytest.raises(ValueError, match=r"shape \(18,\) or \(B, 18\)"):
        tr.truth_initial_state(np.zeros(24))


def test_observer_follows_the_filtered_true_residual_of_a_truth_flight():
    system = tr.make_truth_system()
    reference = rest_to_rest([0, 0, 1, 0, 0, 0], [1.0, -0.6, 1.5, 0.03, -0.03, 0.5], 1.5)
    q0 = tr.truth_initial_state(th.hover_state([0.003, -0.002, 1.0]))
    run = system.simulate(q0, th.nominal_parameters(), reference, 0.01, 200)
    gain, dt = 20.0, 0.01
    estimate = estimate_residual(run.q, run.u, dt, gain)
    true = tr.true_residual(run.q, run.u)
    a = np.exp(-gain * dt)
    filtered = first_order_filter((1 - a) * 0.5 * (true[:-1] + true[1:]), a)
    scale = np.abs(true).max(axis=0)
    assert np.all(scale[:3] > 0.3)  # there is something to estimate
    assert np.all(np.abs(estimate - filtered).max(axis=0) < 0.02 * scale)


# --------------------------------------------------------------------------- bounds
# A reduced but flyable setting: 2 s moves, whose nominal inputs stay inside the limits.
REDUCED_SETTINGS = FlightSettings(duration=2.0, hold=0.6, dt=0.02)
ONE_CALIBRATION = ({"start": [0, 0, 1, 0, 0, 0], "goal": [-0.6, 0.4, 1.2, 0, 0, -0.3]},)


def test_bounds_are_deterministic_for_a_seed():
    options = dict(settings=REDUCED_SETTINGS, calibration=ONE_CALIBRATION, repeats=2)
    first = identify_residual_bounds(5, **options)
    assert first.shape == (6,) and np.all(first > 0)
    np.testing.assert_array_equal(identify_residual_bounds(5, **options), first)
    assert not np.array_equal(identify_residual_bounds(6, **options), first)
    # the hold at the goal leaves the constant disturbance, which the bounds must cover
    truth = tr.DEFAULT_TRUTH
    constant = np.abs(np.concatenate([truth.disturbance_force, truth.disturbance_torque]))
    assert np.all(first >= 0.95 * constant)


def test_calibration_flight_i_does_not_depend_on_the_number_of_repeats():
    """Each calibration flight draws its offset and noise from its own stream (issue 14)."""
    from sensitube.studies.residual import calibrate

    options = dict(settings=REDUCED_SETTINGS, calibration=ONE_CALIBRATION, velocity_noise=0.01)
    one, three = calibrate(5, repeats=1, **options), calibrate(5, repeats=3, **options)
    np.testing.assert_array_equal(three.initial_offsets[0][:1], one.initial_offsets[0])
    # the same flight (batched numpy in the observer may round differently in the last bit)
    np.testing.assert_allclose(three.estimates[0][:1], one.estimates[0], rtol=1e-12, atol=1e-14)
    assert not np.array_equal(three.initial_offsets[0][1], three.initial_offsets[0][0])


def test_a_controller_mass_offset_is_an_exact_plant_mass_offset():
    # the claim of residual_study's docstring: m_c = m + d  <->  m_p = m^2 / (m + d)
    system = th.make_system()
    reference = rest_to_rest([0, 0, 1, 0, 0, 0], [1.0, -0.5, 1.5, 0.03, -0.03, 0.5], 1.0)
    q0 = th.hover_state([0.01, -0.01, 1.0])
    p = th.nominal_parameters()
    m, d = p[0], -0.15
    controller, plant = p.copy(), p.copy()
    controller[0] = m + d
    plant[0] = m * m / (m + d)
    a = system.simulate(q0, p, reference, 0.01, 100, p_controller=controller)
    b = system.simulate(q0, plant, reference, 0.01, 100, p_controller=p)
    np.testing.assert_allclose(a.q, b.q, atol=1e-10)
    assert plant[0] - m > 0.16  # -150 g in the controller is +161.5 g in the plant


# --------------------------------------------------------------------------- CLI
REDUCED = """
duration = 2.0
hold = 0.6
dt = 0.02
seed = 11
calibration_repeats = 1
mass_offsets_kg = [0.0, -0.15]

[[calibration]]
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [-0.6, 0.4, 1.2, 0.0, 0.0, -0.3]

[flight]
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [0.6, -0.4, 1.3, 0.02, -0.02, 0.3]
"""
REDUCED_FLIGHT = {"start": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                  "goal": [0.6, -0.4, 1.3, 0.02, -0.02, 0.3]}
STEPS = 130  # (2.0 + 0.6) / 0.02


@pytest.fixture(scope="module")
def reduced_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("residual")
    scenario = folder / "reduced.toml"
    scenario.write_text(REDUCED)
    out = folder / "out"
    assert main(["residual", "--scenario", str(scenario), "--out", str(out), "--quiet"]) == 0
    return out, json.loads((out / "summary.json").read_text())


def _truth_flights(trajectory, initial_offsets, controller_mass_offsets,
                   gains=th.DEFAULT_GAINS):
    """The truth flown here, independently of the study: hover at the start plus the
    initial offsets, the rest-to-rest reference, the nominal controller with its mass
    offset."""
    start, goal = np.asarray(trajectory["start"]), np.asarray(trajectory["goal"])
    starts = np.tile(th.hover_state(start[:3], start[3:]), (len(initial_offsets), 1))
    starts[:, :3] += np.asarray(initial_offsets)
    p = th.nominal_parameters()
    p_controller = np.tile(p, (len(initial_offsets), 1))
    p_controller[:, 0] += controller_mass_offsets
    return tr.make_truth_system(gains=gains).simulate(tr.truth_initial_state(starts), p,
                                           rest_to_rest(start, goal, 2.0), 0.02, STEPS,
                                           p_controller=p_controller)


def test_bounds_cover_the_filtered_true_residual_of_the_calibration_flights(reduced_run):
    _, summary = reduced_run
    bounds = np.array(summary["residual_bounds"])
    calibration = summary["calibration"]["flights"][0]
    run = _truth_flights(ONE_CALIBRATION[0], calibration["initial_position_offsets_m"], [0.0])
    true = tr.true_residual(run.q, run.u)
    # what an exact observer with bandwidth K_O sees: the low-pass copy of W (interval
    # means through exp(-K_O dt), the observer's own discretisation)
    a = np.exp(-20.0 * 0.02)
    filtered = first_order_filter((1 - a) * 0.5 * (true[:, :-1] + true[:, 1:]), a)
    largest = np.abs(filtered).max(axis=(0, 1))
    scale = np.abs(true).max(axis=(0, 1))
    assert np.all(largest > 0.1 * scale)  # there is a residual to bound
    # the observer tracks the filtered truth to within its discretisation, well under
    # 1 % of the scale here (2 % in the test above, on a faster flight)
    assert np.all(bounds >= largest - 0.01 * scale), (bounds, largest)
    assert np.all(bounds <= largest + 0.01 * scale), (bounds, largest)
    np.testing.assert_allclose(calibration["max_abs_true_residual"], scale, rtol=1e-9)


def _nominal_flight(gains=th.DEFAULT_GAINS):
    start = np.asarray(REDUCED_FLIGHT["start"])
    return th.make_system(residual_wrench=True, gains=gains).propagate(
        th.hover_state(start[:3]), th.nominal_parameters(True),
        rest_to_rest(start, REDUCED_FLIGHT["goal"], 2.0), 0.02, STEPS)


def test_reduced_residual_run_end_to_end(reduced_run):
    out, summary = reduced_run
    for figure in ("residual_calibration.png", "fig3_tubes.png", "fig3_flights.png"):
        assert (out / figure).stat().st_size > 10_000
    bounds = np.array(summary["residual_bounds"])
    flights = summary["flights"]
    assert [f["mass_offset_kg"] for f in flights] == [0.0, -0.15]
    assert flights[1]["equivalent_plant_mass_offset_kg"] == pytest.approx(0.15 * 2.1 / 1.95)
    assert summary["seed"] == 11 and summary["scenario"]["calibration_repeats"] == 1
    assert summary["totals"]["flights"] == 2 and summary["sensitube_version"]
    assert summary["gains"] == dataclasses.asdict(th.TilthexGains.critically_damped(2.0, 6.0))
    # a flyable setting: nominal inputs inside the motor range
    lower, upper = th.input_bounds()
    assert summary["input_limits"] == [lower[0], upper[0]]
    for row in flights + summary["calibration"]["flights"]:
        assert row["nominal_inputs_within_limits"] is True
        assert lower[0] <= row["nominal_input_min"] < row["nominal_input_max"] <= upper[0]

    # the figure data are the truth flights minus the nominal, flown here again
    data = np.load(out / "fig3_data.npz")
    offsets = [f["initial_position_offset_m"] for f in flights]
    for offset in offsets:
        assert np.linalg.norm(offset) <= summary["scenario"]["initial_position"] + 1e-15
    run = _truth_flights(REDUCED_FLIGHT, offsets, [0.0, -0.15])
    system = th.make_system(residual_wrench=True)
    nominal = _nominal_flight()
    np.testing.assert_allclose(data["nominal"], nominal.q[:, :3], atol=1e-12)
    np.testing.assert_allclose(data["deviation"], run.q[..., :3] - nominal.q[:, :3], atol=1e-9)
    # and its tubes are the paper's ellipsoids and the bounded-signal tube, rebuilt here
    m = th.nominal_parameters()[0]
    mass_bound = summary["tubes"]["mass_bound_kg"]
    assert mass_bound == pytest.approx(m * 0.15 / (m - 0.15))  # covers -150 g in the controller

    def ellipsoid(mass, wrench, initial):
        set_ = th.uncertainty(mass=mass / m, residual_wrench=wrench, initial_position=initial)
        return set_.state_tubes(nominal)[:, :3]

    signal = BoundedSignal(list(range(22, 28)), bounds).state_radius(system, nominal)[:, :3]
    expected = {"with_residual": ellipsoid(mass_bound, bounds, 0.005),
                "without_residual": ellipsoid(mass_bound, np.zeros(6), 0.005),
                "time_varying_residual": ellipsoid(mass_bound, np.zeros(6), 0.0)
                + ellipsoid(0.0, np.zeros(6), 0.005) + signal}
    for kind, tube in expected.items():
        np.testing.assert_allclose(data[f"tube_{kind}"], tube, rtol=1e-9, atol=1e-12)
        shown = np.all(np.abs(data["deviation"]) <= data[f"tube_{kind}"] * (1 + 1e-9) + 1e-12,
                       axis=(1, 2))
        assert [f[f"inside_{kind}"] for f in flights] == shown.tolist(), kind
        ratio = np.abs(data["deviation"]) / data[f"tube_{kind}"]  # > 0: q0 is uncertain
        excess = np.maximum(np.abs(data["deviation"]) - data[f"tube_{kind}"], 0.0)
        np.testing.assert_allclose([f[f"worst_ratio_{kind}"] for f in flights],
                                   ratio.max(axis=(1, 2)), rtol=1e-9)
        np.testing.assert_allclose([f[f"max_excess_{kind}_m"] for f in flights],
                                   excess.max(axis=(1, 2)), rtol=1e-9, atol=1e-15)
    # the claims of Fig. 3, with W_residual a bounded signal: every flight inside, and
    # the tube without W_residual misses at least one
    assert all(f["inside_with_time_varying_residual"] for f in flights)
    assert not all(f["inside_without_residual"] for f in flights)


def test_json_flag_prints_the_summary(tmp_path, capsys):
    scenario = tmp_path / "s.toml"
    text = REDUCED.replace("mass_offsets_kg = [0.0, -0.15]", "mass_offsets_kg = [0.08]")
    scenario.write_text(text + "\n[controller]\nposition_pole = 2.5\n")
    assert main(["residual", "--scenario", str(scenario), "--out", str(tmp_path / "o"),
                 "--json", "--samples", "1", "--seed", "3"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["seed"] == 3 and len(printed["flights"]) == 1
    # the [controller] poles reach the truth's loop and the nominal flight
    gains = th.TilthexGains.critically_damped(2.5, 6.0)
    assert printed["gains"] == dataclasses.asdict(gains)
    flight = printed["flights"][0]
    run = _truth_flights(REDUCED_FLIGHT, [flight["initial_position_offset_m"]], [0.08], gains)
    deviation = run.q[0, :, :3] - _nominal_flight(gains).q[:, :3]
    np.testing.assert_allclose(flight["max_abs_deviation_m"], np.abs(deviation).max(axis=0),
                               rtol=1e-9)


@pytest.mark.parametrize(
    "text, message",
    [
        ("colour = 'red'\n", "unknown key 'colour'"),
        ("observer_gain = 0.0\n", "key 'observer_gain': must be > 0"),
        ("mass_offsets_kg = 'x'\n", "key 'mass_offsets_kg': expected a list"),
        ("mass_offsets_kg = []\n", "key 'mass_offsets_kg': give at least one flight"),
        ("mass_offsets_kg = [3.0]\n", "mass offsets must be smaller than the mass"),
        ("calibration = []\n", "key 'calibration': the list is empty"),
        ("[flight]\nstart = [0, 0, 1]\n", r"key 'flight.start': expected 6 numbers"),
        ("[truth]\nmotor_time_constant = 0.0\n", "key 'truth.motor_time_constant': must be > 0"),
        ("[truth]\nbody_drag = [0.1, -0.1, 0.1]\n", r"key 'truth.body_drag\[1\]': must be >= 0"),
        ("[measurement_noise]\nposition = 0.01\n", "unknown key 'measurement_noise.position'"),
        ("duration = 1.0\ndt = 0.3\nhold = 0.0\n", "whole number"),
        ("[controller]\nposition_pole = 0.0\n", "key 'controller.position_pole': must be > 0"),
    ],
)
def test_bad_scenarios_are_one_line_errors_and_write_nothing(tmp_path, capsys, text, message):
    scenario = tmp_path / "bad.toml"
    scenario.write_text(text)
    out = tmp_path / "out"
    assert main(["residual", "--scenario", str(scenario), "--out", str(out), "--quiet"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("sensitube residual: error:") and error.count("\n") == 1
    assert re.search(message, error), error
    assert not out.exists()
