"""Sampled-data closed loops (issue 22): a zero-order hold, a controller with memory, a
sensor on the true plant, Euler or RK4 with sub-steps; and Euler for continuous loops.

The oracles are independent: a plain-numpy loop of the discrete scheme (states), central
differences of ``simulate`` with the controller held at the nominal parameters
(first-order sensitivities), central differences of the first-order sensitivities
(second order), a continuous Euler loop written out by hand, and Monte Carlo runs.
"""

import pickle

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from sensitube.core.campaign import Perturbations, simulate_batches
from sensitube.core.discretisation import ContinuousEuler, ContinuousRK4, SampledData

PERIOD = 0.02
N_STEPS = 60
Q0 = np.array([0.1, -0.2])
P = np.array([1.0, 4.0, 0.6])  # mass, stiffness, damping
GAINS = (25.0, 8.0, 20.0)      # position, velocity, integral


# ---------------------------------------------------------------- the system, in CasADi
def plant(q, u, p):
    """Mass-spring-damper m x'' + c x' + k x = u."""
    return ca.vertcat(q[1], (u[0] - p[1] * q[0] - p[2] * q[1]) / p[0])


def sensor(q, u, p):
    """Position and the true acceleration (it reads the plant's parameters)."""
    return ca.vertcat(q[0], (u[0] - p[1] * q[0] - p[2] * q[1]) / p[0])


def control(q, xi, r, p):
    """Incremental (INDI-like) law with integral action: the last input plus the nominal
    mass times the acceleration error against the last measured acceleration."""
    kp, kd, ki = GAINS
    a_cmd = r[2] + kp * (r[0] - q[0]) + kd * (r[1] - q[1]) + ki * xi[0]
    return ca.vertcat(xi[2] + p[0] * (a_cmd - xi[1]))


def update(q, xi, u, y, r, p):
    """Memory: the integral of the measured error, the last measurement, the last input."""
    return ca.vertcat(xi[0] + PERIOD * (r[0] - y[0]), y[1], u[0])


def reference(t):
    return ca.vertcat(0.5 * ca.sin(2 * t), ca.cos(2 * t), -2.0 * ca.sin(2 * t))


def sampled(integrator="rk4", substeps=1, compile=None, **extra):
    return st.ClosedLoopSystem(plant, control, 2, 1, 3, 3, n_xi=3, controller_update=update,
                               measurement=sensor, n_y=2, sample_period=PERIOD,
                               integrator=integrator, substeps=substeps, compile=compile,
                               **extra)


# ---------------------------------------------------------------- the same, in numpy
def f_np(q, u, p):
    return np.array([q[1], (u - p[1] * q[0] - p[2] * q[1]) / p[0]])


def numpy_loop(q0, p, p_c, integrator, substeps, n_steps, xi0=(0.0, 0.0, 0.0)):
    """The sampled-data loop written out: u held over each period, the plant integrated
    with ``substeps`` steps of ``integrator``."""
    kp, kd, ki = GAINS
    q, xi = np.array(q0, float), np.array(xi0, float)
    Q, XI, U = [q], [xi], []
    h = PERIOD / substeps
    for k in range(n_steps + 1):
        t = k * PERIOD
        r = (0.5 * np.sin(2 * t), np.cos(2 * t), -2.0 * np.sin(2 * t))
        a_cmd = r[2] + kp * (r[0] - q[0]) + kd * (r[1] - q[1]) + ki * xi[0]
        u = xi[2] + p_c[0] * (a_cmd - xi[1])
        U.append(u)
        if k == n_steps:
            break
        y = (q[0], (u - p[1] * q[0] - p[2] * q[1]) / p[0])
        xi = np.array([xi[0] + PERIOD * (r[0] - y[0]), y[1], u])
        for _ in range(substeps):
            if integrator == "euler":
                q = q + h * f_np(q, u, p)
            else:
                k1 = f_np(q, u, p)
                k2 = f_np(q + h / 2 * k1, u, p)
                k3 = f_np(q + h / 2 * k2, u, p)
                k4 = f_np(q + h * k3, u, p)
                q = q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        Q.append(q)
        XI.append(xi)
    return np.array(Q), np.array(XI), np.array(U)[:, None]


SCHEMES = [("euler", 1), ("euler", 4), ("rk4", 1), ("rk4", 4)]
SCHEME_IDS = [f"{i}x{s}" for i, s in SCHEMES]


def _kernels_available():
    return sampled().uses_kernels


@pytest.fixture(scope="module", params=[True, False], ids=["kernels", "casadi"])
def compile(request):
    if request.param and not _kernels_available():
        pytest.skip("no C compiler: the kernel path is not available")
    return request.param


_SYSTEMS = {}


def system_for(integrator, substeps, compile):
    key = (integrator, substeps, compile)
    if key not in _SYSTEMS:
        _SYSTEMS[key] = sampled(integrator, substeps, compile)
    return _SYSTEMS[key]


def relative_error(computed, expected):
    return np.abs(computed - expected).max() / max(np.abs(expected).max(), 1e-300)


# ---------------------------------------------------------------- states
@pytest.mark.parametrize("integrator, substeps", SCHEMES, ids=SCHEME_IDS)
def test_states_equal_an_independent_discrete_simulation(integrator, substeps, compile):
    system = system_for(integrator, substeps, compile)
    assert system.discretisation == SampledData(PERIOD, integrator, substeps)
    Q, XI, U = numpy_loop(Q0, P, P, integrator, substeps, N_STEPS)
    for run in (system.simulate(Q0, P, reference, PERIOD, N_STEPS),
                system.propagate(Q0, P, reference, PERIOD, N_STEPS)):
        np.testing.assert_allclose(run.q, Q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(run.xi, XI, rtol=0, atol=1e-9)
        np.testing.assert_allclose(run.u, U, rtol=0, atol=1e-9)
    # a controller off its nominal: the sensor still reads the true plant
    p_true = P * np.array([1.2, 0.9, 1.5])
    Q, XI, U = numpy_loop(Q0, p_true, P, integrator, substeps, N_STEPS)
    run = system.simulate(Q0, p_true, reference, PERIOD, N_STEPS, p_controller=P)
    np.testing.assert_allclose(run.q, Q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(run.u, U, rtol=0, atol=1e-9)


def test_the_substeps_converge_to_the_held_input_flow():
    """More sub-steps of Euler approach RK4's solution of the same held-input periods."""
    fine = system_for("rk4", 4, None).simulate(Q0, P, reference, PERIOD, N_STEPS).q
    errors = [np.abs(sampled("euler", s).simulate(Q0, P, reference, PERIOD, N_STEPS).q
                     - fine).max() for s in (1, 2, 4)]
    assert errors[0] > 1.8 * errors[1] > 3.4 * errors[2] > 0  # first order in the sub-step


# ---------------------------------------------------------------- first order
def central_differences(system, step=1e-6):
    """d(q, xi, u)/d(p, q0) of ``simulate`` with the controller at the nominal P."""
    columns = []
    for j in range(system.n_gamma):
        d_p, d_q = np.zeros(system.n_p), np.zeros(system.n_q)
        h = step * (P[j] if j < system.n_p else 1.0)
        if j < system.n_p:
            d_p[j] = h
        else:
            d_q[j - system.n_p] = h
        plus = system.simulate(Q0 + d_q, P + d_p, reference, PERIOD, N_STEPS, p_controller=P)
        minus = system.simulate(Q0 - d_q, P - d_p, reference, PERIOD, N_STEPS, p_controller=P)
        columns.append([(a - b) / (2 * h) for a, b in
                        ((plus.q, minus.q), (plus.xi, minus.xi), (plus.u, minus.u))])
    return [np.stack([c[i] for c in columns], axis=-1) for i in range(3)]


@pytest.mark.parametrize("integrator, substeps", SCHEMES, ids=SCHEME_IDS)
def test_sensitivities_equal_central_differences_of_simulate(integrator, substeps, compile):
    system = system_for(integrator, substeps, compile)
    trajectory = system.propagate(Q0, P, reference, PERIOD, N_STEPS)
    dq, dxi, du = central_differences(system)
    n_p = system.n_p
    for name, computed, expected in (
            ("Pi", trajectory.Pi, dq[..., :n_p]), ("Psi", trajectory.Psi, dq[..., n_p:]),
            ("Pi_xi", trajectory.Pi_xi, dxi[..., :n_p]),
            ("Psi_xi", trajectory.Psi_xi, dxi[..., n_p:]),
            ("Theta", trajectory.Theta, du[..., :n_p]), ("Phi", trajectory.Phi, du[..., n_p:])):
        assert relative_error(computed, expected) < 1e-6, name
    np.testing.assert_array_equal(trajectory.Psi[0], np.eye(2))
    assert np.all(trajectory.Pi[0] == 0) and np.all(trajectory.Psi_xi[0] == 0)
    # the sensor on the true plant matters: the memory depends on p after one period
    assert np.abs(trajectory.Pi_xi[1]).max() > 1e-3


@pytest.mark.parametrize("integrator, substeps", SCHEMES, ids=SCHEME_IDS)
def test_kernels_and_casadi_agree(integrator, substeps):
    if not _kernels_available():
        pytest.skip("no C compiler")
    fast, slow = (system_for(integrator, substeps, c) for c in (True, False))
    a = fast.propagate(Q0, P, reference, PERIOD, N_STEPS)
    b = slow.propagate(Q0, P, reference, PERIOD, N_STEPS)
    for name in ("q", "xi", "u", "Pi", "Psi", "Theta", "Phi", "Pi_xi", "Psi_xi"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12,
                                   atol=1e-13, err_msg=name)
    columns = dict(parameters=[0, 2], initial_states=[1])
    a = fast.propagate(Q0, P, reference, PERIOD, N_STEPS, **columns)
    b = slow.propagate(Q0, P, reference, PERIOD, N_STEPS, **columns)
    np.testing.assert_allclose(a.Pi, b.Pi, rtol=1e-12, atol=1e-13)
    assert np.all(a.Pi[..., 1] == 0) and np.all(a.Psi[..., 0] == 0)
    # the nominal of propagate is bitwise the simulation (same kernels' arithmetic)
    np.testing.assert_array_equal(a.q, fast.simulate(Q0, P, reference, PERIOD, N_STEPS).q)


def test_batches_are_bitwise_the_runs_alone(compile):
    system = system_for("rk4", 4, compile)
    Q0s = Q0 + 0.02 * np.arange(11)[:, None]
    Ps = P * (1 + 0.01 * np.arange(11))[:, None]
    batch = system.propagate(Q0s, Ps, reference, PERIOD, N_STEPS)
    sims = system.simulate(Q0s, Ps, reference, PERIOD, N_STEPS, p_controller=P)
    bounds = st.Uncertainty(0.05 * P, np.array([0.01, 0.02]))
    tubes = system.tubes(Q0s, P, reference, PERIOD, N_STEPS, bounds)
    for b in range(11):
        alone = system.propagate(Q0s[b], Ps[b], reference, PERIOD, N_STEPS)
        for name in ("q", "xi", "u", "Pi", "Psi", "Theta", "Phi"):
            np.testing.assert_array_equal(getattr(batch[b], name), getattr(alone, name))
        sim = system.simulate(Q0s[b], Ps[b], reference, PERIOD, N_STEPS, p_controller=P)
        np.testing.assert_array_equal(sims.q[b], sim.q)
        single = system.tubes(Q0s[b], P, reference, PERIOD, N_STEPS, bounds)
        np.testing.assert_array_equal(tubes.state[b], single.state)
        np.testing.assert_array_equal(tubes.input[b], single.input)


# ---------------------------------------------------------------- second order
def frozen(system):
    """The loop with its controller held at P, so that propagate at p + dp moves the
    plant and the sensor alone."""
    fixed = ca.DM(P)

    def held_control(q, xi, r, p):
        return system.control_law(ca.vertcat(q, xi), r, fixed)

    def held_update(q, xi, u, y, r, p):
        return system.controller_update(q, xi, u, y, r, fixed)

    return st.ClosedLoopSystem(plant, held_control, 2, 1, 3, 3, n_xi=3,
                               controller_update=held_update, measurement=sensor, n_y=2,
                               compile=system.compile,
                               **system.discretisation.keywords())


@pytest.mark.parametrize("integrator, substeps", [("euler", 4), ("rk4", 4)],
                         ids=["euler", "rk4"])
def test_second_order_equals_differences_of_the_first_order(integrator, substeps, compile):
    system = system_for(integrator, substeps, compile)
    trajectory = system.propagate(Q0, P, reference, PERIOD, N_STEPS, order=2)
    held, step = frozen(system), 1e-5
    expected = {"state": [], "xi": [], "input": []}
    for j in range(system.n_gamma):
        d_p, d_q = np.zeros(3), np.zeros(2)
        if j < 3:
            d_p[j] = step
        else:
            d_q[j - 3] = step
        plus = held.propagate(Q0 + d_q, P + d_p, reference, PERIOD, N_STEPS)
        minus = held.propagate(Q0 - d_q, P - d_p, reference, PERIOD, N_STEPS)
        for name, fields in (("state", ("Pi", "Psi")), ("xi", ("Pi_xi", "Psi_xi")),
                             ("input", ("Theta", "Phi"))):
            a, b = (np.concatenate([getattr(run, f) for f in fields], axis=-1)
                    for run in (plus, minus))
            expected[name].append((a - b) / (2 * step))
    for name, columns in expected.items():
        reference_hessian = np.stack(columns, axis=-1)
        assert relative_error(trajectory.hessian(name), reference_hessian) < 1e-6, name
    plain = system.propagate(Q0, P, reference, PERIOD, N_STEPS)
    np.testing.assert_allclose(trajectory.Pi, plain.Pi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(trajectory.Pi_xi, plain.Pi_xi, rtol=0, atol=1e-12)
    bounds = st.Uncertainty(0.05 * P, np.array([0.01, 0.02]))
    second = system.tubes(Q0, P, reference, PERIOD, N_STEPS, bounds, order=2)
    np.testing.assert_allclose(second.state, bounds.state_tubes(trajectory, order=2),
                               rtol=1e-10, atol=1e-14)
    assert np.all(second.state >= system.tubes(Q0, P, reference, PERIOD, N_STEPS,
                                               bounds).state - 1e-15)


# ---------------------------------------------------------------- continuous Euler
def msd_dynamics(q, u, p):
    return ca.vertcat(q[1], (u[0] - p[1] * q[0] - p[2] * q[1]) / p[0])


def msd_control(q, xi, r, p):
    a = r[2] + 25.0 * (r[0] - q[0]) + 8.0 * (r[1] - q[1]) + 20.0 * xi[0]
    return ca.vertcat(p[0] * a + p[1] * q[0] + p[2] * q[1])


def msd_integrator(q, xi, r, p):
    return ca.vertcat(r[0] - q[0])


def test_a_continuous_euler_loop_equals_an_euler_loop_written_out(compile):
    system = st.ClosedLoopSystem(msd_dynamics, msd_control, 2, 1, 3, 3,
                                 controller_dynamics=msd_integrator, n_xi=1,
                                 integrator="euler", compile=compile)
    assert system.discretisation == ContinuousEuler() and system.sample_period is None
    dt, n = 0.01, 150
    x, X = np.array([*Q0, 0.0]), []
    for k in range(n + 1):
        X.append(x)
        t = k * dt
        r = (0.5 * np.sin(2 * t), np.cos(2 * t), -2.0 * np.sin(2 * t))
        u = P[0] * (r[2] + 25 * (r[0] - x[0]) + 8 * (r[1] - x[1]) + 20 * x[2]) \
            + P[1] * x[0] + P[2] * x[1]
        x = x + dt * np.array([x[1], (u - P[1] * x[0] - P[2] * x[1]) / P[0], r[0] - x[0]])
    trajectory = system.propagate(Q0, P, reference, dt, n)
    np.testing.assert_allclose(trajectory.q, np.array(X)[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(trajectory.xi, np.array(X)[:, 2:], rtol=0, atol=1e-12)
    # its Pi is the derivative of the Euler recursion, not of RK4's
    h = 1e-6
    dq = [(system.simulate(Q0, P + h * e, reference, dt, n, p_controller=P).q
           - system.simulate(Q0, P - h * e, reference, dt, n, p_controller=P).q) / (2 * h)
          for e in np.eye(3)]
    assert relative_error(trajectory.Pi, np.stack(dq, axis=-1)) < 1e-6
    rk4 = st.ClosedLoopSystem(msd_dynamics, msd_control, 2, 1, 3, 3,
                              controller_dynamics=msd_integrator, n_xi=1, compile=compile)
    assert rk4.discretisation == ContinuousRK4()
    assert relative_error(trajectory.Pi, rk4.propagate(Q0, P, reference, dt, n).Pi) > 1e-4
    # order 2: the derivative of the Euler recursion's first order (controller held at P)
    fixed = ca.DM(P)
    held = st.ClosedLoopSystem(
        msd_dynamics, lambda q, xi, r, p: msd_control(q, xi, r, fixed), 2, 1, 3, 3,
        controller_dynamics=msd_integrator, n_xi=1, integrator="euler", compile=compile)
    second, step = system.propagate(Q0, P, reference, dt, 40, order=2), 1e-5
    expected = []
    for j in range(5):
        d = step * np.eye(5)[j]
        plus, minus = (held.propagate(Q0 + sign * d[3:], P + sign * d[:3], reference, dt, 40)
                       for sign in (1.0, -1.0))
        expected.append((np.concatenate([plus.Pi, plus.Psi], axis=-1)
                         - np.concatenate([minus.Pi, minus.Psi], axis=-1)) / (2 * step))
    assert relative_error(second.hessian("state"), np.stack(expected, axis=-1)) < 1e-6


# ---------------------------------------------------------------- xi0, tubes, Monte Carlo
def test_propagate_starts_from_xi0(compile):
    system = system_for("euler", 1, compile)
    xi0 = np.array([0.05, -1.0, 2.0])
    trajectory = system.propagate(Q0, P, reference, PERIOD, N_STEPS, xi0=xi0)
    Q, XI, _ = numpy_loop(Q0, P, P, "euler", 1, N_STEPS, xi0)
    np.testing.assert_allclose(trajectory.q, Q, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(trajectory.xi[0], xi0)
    assert np.all(trajectory.Psi_xi[0] == 0)
    assert not np.allclose(trajectory.q, system.propagate(Q0, P, reference, PERIOD,
                                                          N_STEPS).q)
    batch = system.propagate(Q0, P, reference, PERIOD, N_STEPS, xi0=np.stack([xi0, 0 * xi0]))
    np.testing.assert_array_equal(batch[0].q, trajectory.q)
    tubes = system.tubes(Q0, P, reference, PERIOD, N_STEPS,
                         st.Uncertainty(0.05 * P, np.array([0.01, 0.02])), xi0=xi0)
    np.testing.assert_array_equal(tubes.q, trajectory.q)
    second = system.propagate(Q0, P, reference, PERIOD, 20, xi0=xi0, order=2)
    np.testing.assert_allclose(second.q, trajectory.q[:21], rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["ellipsoid", "box"])
def test_tubes_equal_the_tubes_of_the_propagated_trajectory(kind, compile):
    system = system_for("rk4", 4, compile)
    bounds = st.Uncertainty(0.05 * P, np.array([0.01, 0.0]), set=kind)
    tubes = system.tubes(Q0, P, reference, PERIOD, N_STEPS, bounds)
    trajectory = system.propagate(Q0, P, reference, PERIOD, N_STEPS)
    np.testing.assert_allclose(tubes.state, bounds.state_tubes(trajectory), rtol=1e-13,
                               atol=1e-16)
    np.testing.assert_allclose(tubes.input, bounds.input_tubes(trajectory), rtol=1e-13,
                               atol=1e-16)


def test_tubes_in_two_halves_are_bitwise_one_thread():
    """16 parameters and 2 initial states fill several column blocks: the tube kernel
    runs them in two halves on two threads, bitwise the run on one."""
    extra = 13

    def forced(q, u, p):  # the mass-spring-damper with 13 small uncertain forces
        force = sum(p[3 + j] * ca.sin((j + 1) * q[0]) for j in range(extra))
        return ca.vertcat(q[1], (u[0] + force - p[1] * q[0] - p[2] * q[1]) / p[0])

    system = st.ClosedLoopSystem(forced, control, 2, 1, 3 + extra, 3, n_xi=3,
                                 controller_update=update, measurement=sensor, n_y=2,
                                 sample_period=PERIOD, integrator="euler")
    p = np.r_[P, np.zeros(extra)]
    bounds = st.Uncertainty(np.r_[0.05 * P, 0.1 * np.ones(extra)], np.array([0.01, 0.02]))
    one = system.tubes(Q0, p, reference, PERIOD, N_STEPS, bounds, threads=1)
    two = system.tubes(Q0, p, reference, PERIOD, N_STEPS, bounds, threads=2)
    np.testing.assert_array_equal(one.state, two.state)
    np.testing.assert_array_equal(one.input, two.input)
    trajectory = system.propagate(Q0, p, reference, PERIOD, N_STEPS)
    np.testing.assert_allclose(one.state, bounds.state_tubes(trajectory), rtol=1e-13, atol=1e-16)


def test_monte_carlo_runs_stay_in_the_tubes():
    system = system_for("rk4", 4, None)
    bounds = st.Uncertainty(np.array([0.05, 0.2, 0.05]), np.array([0.01, 0.02]))
    tubes = system.tubes(Q0, P, reference, PERIOD, N_STEPS, bounds, order=2)
    d_p, d_q0 = bounds.sample(np.random.default_rng(7), 300)
    q, _ = simulate_batches(system, Perturbations.around(Q0, P, d_q0, d_p), reference, PERIOD,
                            N_STEPS, batch_size=64)
    deviation = np.abs(q - tubes.q)
    assert np.all(deviation <= tubes.state * (1 + 1e-3) + 1e-12)
    assert deviation.max(axis=0).max() > 0.5 * tubes.state.max()  # the tubes are tight


def test_a_worst_case_search_runs_on_a_sampled_loop():
    system = system_for("euler", 1, None)
    bounds = st.Uncertainty(0.05 * P, np.array([0.01, 0.02]))
    result = st.nonlinear_worst_case(system, Q0, P, reference, bounds, dt=PERIOD,
                                     n_steps=30, times=[0.6], axes=[0], max_iterations=3)
    assert 0.9 < result.nonlinear_worst_ratio < 1.2


# ---------------------------------------------------------------- errors and API
def test_a_dt_that_is_not_the_sample_period_is_a_clear_error():
    system = system_for("rk4", 1, None)
    bounds = st.Uncertainty(0.05 * P)
    for call in (lambda: system.propagate(Q0, P, reference, 0.01, 10),
                 lambda: system.simulate(Q0, P, reference, 0.01, 10),
                 lambda: system.tubes(Q0, P, reference, 0.01, 10, bounds)):
        with pytest.raises(ValueError, match=r"dt = 0\.01 s does not match sample_period = 0\.02"):
            call()
    system.propagate(Q0, P, reference, 1.0 / 50.0, 3)  # the same period, written otherwise


def continuous_integrator(q, xi, r, p):
    return xi


@pytest.mark.parametrize("keywords, message", [
    (dict(controller_dynamics=continuous_integrator, controller_update=update,
          sample_period=PERIOD), "mutually exclusive"),
    (dict(controller_dynamics=continuous_integrator, sample_period=PERIOD),
     r"a sampled-data loop \(sample_period\) updates"),
    (dict(controller_update=update, measurement=sensor, n_y=2), "give sample_period"),
    (dict(sample_period=PERIOD), "controller_update is required"),
    (dict(controller_update=update, sample_period=PERIOD, n_y=2), "measurement and n_y"),
    (dict(controller_update=update, measurement=sensor, n_y=2, sample_period=PERIOD,
          integrator="rk45"), "integrator must be one of"),
    (dict(controller_dynamics=continuous_integrator, substeps=2), "substeps = 2 needs"),
    (dict(controller_update=update, measurement=sensor, n_y=2, sample_period=-1.0),
     "sample_period must be"),
])
def test_inconsistent_keywords_are_clear_errors(keywords, message):
    with pytest.raises(ValueError, match=message):
        st.ClosedLoopSystem(plant, control, 2, 1, 3, 3, n_xi=3, **keywords)


def test_a_casadi_function_of_the_wrong_size_names_the_size():
    q, xi, r, p = ca.SX.sym("q", 2), ca.SX.sym("xi", 3), ca.SX.sym("r", 3), ca.SX.sym("p", 3)
    u, y = ca.SX.sym("u", 1), ca.SX.sym("y", 2)
    law = ca.Function("law", [q, xi, r, p], [control(q, xi, r, p)])
    memory = ca.Function("memory", [q, xi, u, y, r, p], [update(q, xi, u, y, r, p)])
    keywords = dict(controller_update=memory, measurement=sensor, sample_period=PERIOD)
    with pytest.raises(ValueError, match="n_r = 2 does not match control"):
        st.ClosedLoopSystem(plant, law, 2, 1, 3, 2, n_xi=3, n_y=2, **keywords)
    with pytest.raises(ValueError, match="n_y = 1 does not match controller_update"):
        st.ClosedLoopSystem(plant, law, 2, 1, 3, 3, n_xi=3, n_y=1, **keywords)
    with pytest.raises(ValueError, match="n_xi = 2 does not match control"):
        st.ClosedLoopSystem(plant, law, 2, 1, 3, 3, n_xi=2, n_y=2, **keywords)
    continuous = ca.Function("law", [q, ca.SX.sym("xi", 0), r, p], [p[0] * (r[0] - q[0])])
    with pytest.raises(ValueError, match="n_r = 4"):
        st.ClosedLoopSystem(plant, continuous, 2, 1, 3, 4)


def test_no_initial_state_bounds_means_no_uncertain_initial_state(compile):
    system = system_for("rk4", 1, compile)
    open_size = st.Uncertainty(parameter_bounds=0.05 * P, initial_state_bounds=None)
    zeros = st.Uncertainty(0.05 * P, np.zeros(2))
    assert open_size.n_q is None and open_size.sized(2).n_q == 2
    a = system.tubes(Q0, P, reference, PERIOD, N_STEPS, open_size)
    b = system.tubes(Q0, P, reference, PERIOD, N_STEPS, zeros)
    np.testing.assert_array_equal(a.state, b.state)
    trajectory = system.propagate(Q0, P, reference, PERIOD, N_STEPS)
    np.testing.assert_array_equal(open_size.state_tubes(trajectory), zeros.state_tubes(trajectory))
    np.testing.assert_array_equal(open_size.input_tubes(trajectory), zeros.input_tubes(trajectory))
    with pytest.raises(ValueError, match=r"sized\(n_q\)"):
        open_size.sample(np.random.default_rng(0), 3)
    d_p, d_q0 = open_size.sized(2).sample(np.random.default_rng(0), 3)
    assert d_q0.shape == (3, 2) and np.all(d_q0 == 0)


def test_a_sampled_system_pickles_and_rebuilds():
    system = system_for("rk4", 4, None)
    copy = pickle.loads(pickle.dumps(system))
    assert copy.discretisation == system.discretisation
    np.testing.assert_array_equal(copy.propagate(Q0, P, reference, PERIOD, 20).Pi,
                                  system.propagate(Q0, P, reference, PERIOD, 20).Pi)


def test_the_casadi_functions_are_those_of_the_discrete_map():
    system = system_for("euler", 4, False)
    stages = system.reference_stages(reference, PERIOD, N_STEPS)
    S0 = np.hstack([np.zeros((5, 3)), np.vstack([np.eye(2), np.zeros((3, 2))])])
    X, S = system.propagation_function(N_STEPS)(np.r_[Q0, 0, 0, 0], S0, stages.T, P, PERIOD)
    trajectory = system.propagate(Q0, P, reference, PERIOD, N_STEPS)
    np.testing.assert_allclose(np.array(X)[:2, -1], trajectory.q[-1], rtol=0, atol=1e-13)
    last = np.array(S)[:, -5:]
    np.testing.assert_allclose(last[:2, :3], trajectory.Pi[-1], rtol=0, atol=1e-13)


# ---------------------------------------------------------------- the planner
def test_the_planner_takes_a_sampled_loop_at_its_period():
    system = system_for("rk4", 4, None)
    bounds = st.Uncertainty(np.array([0.3, 0.0, 0.2]), np.array([0.02, 0.0]))
    reference = st.PolynomialReference([0.0], [1.0], 1.0, order=7, n_free=2)
    problem = st.RobustTrajectoryProblem(system, reference, P, Q0, bounds, dt=PERIOD,
                                         n_steps=60)
    problem.minimise(lambda q, u, p: -q[0])
    problem.output_constraint(lambda q, p: q[0], upper=1.03, name="x")
    c = np.array([0.3, -0.2])
    g = np.array(problem.constraint_function(True)(c)).reshape(60, -1)
    margins = problem.evaluate(c)["margins"][1:]  # through propagate and the exact tubes
    np.testing.assert_allclose(g, margins, atol=1e-6 + 1e-11, rtol=0)
    with pytest.raises(ValueError, match="does not match sample_period"):
        st.RobustTrajectoryProblem(system, reference, P, Q0, bounds, dt=0.01, n_steps=60)
    with pytest.raises(ValueError, match="sensitivity_stride = 2"):
        st.RobustTrajectoryProblem(system, reference, P, Q0, bounds, dt=PERIOD, n_steps=60,
                                   sensitivity_stride=2)


def test_a_diverging_sampled_loop_names_the_step(compile):
    def runaway(q, xi, u, y, r, p):  # the integral state grows by 1e10 a period
        return ca.vertcat(1e10 * xi[0] + 1.0, y[1], u[0])

    system = st.ClosedLoopSystem(plant, control, 2, 1, 3, 3, n_xi=3,
                                 controller_update=runaway, measurement=sensor, n_y=2,
                                 sample_period=PERIOD, integrator="euler", compile=compile)
    for call in (lambda: system.simulate(Q0, P, reference, PERIOD, N_STEPS),
                 lambda: system.propagate(Q0, P, reference, PERIOD, N_STEPS)):
        with pytest.raises(st.DivergenceError) as error:
            call()
        assert 5 < error.value.step < N_STEPS
