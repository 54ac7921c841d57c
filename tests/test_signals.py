"""Bounded-signal tubes (sensitube.core.signals): closed forms, the engine, simulation."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm

from sensitube import ClosedLoopSystem
from sensitube.core.signals import BoundedSignal, step_linearisation


# --------------------------------------------------------------------------- LTI loop
# A double integrator under PID, q = (position, velocity), xi = integral of the error.
# Two signals in the plant, p[0] a force (velocity row) and p[1] a velocity bias
# (position row), both nominal 0. Closed-loop poles (s + 2)(s^2 + 2 s + 10): the
# impulse responses oscillate, so their L1 norm exceeds the step response.
KP, KD, KI = 14.0, 4.0, 20.0
A_LTI = np.array([[0.0, 1.0, 0.0], [-KP, -KD, -KI], [1.0, 0.0, 0.0]])
B_LTI = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])


def lti_system() -> ClosedLoopSystem:
    return ClosedLoopSystem(
        lambda q, u, p: ca.vertcat(q[1] + p[1], u[0] + p[0]),
        lambda q, xi, r, p: -KP * (q[0] - r[0]) - KD * q[1] - KI * xi[0],
        n_q=2, n_u=1, n_p=2, n_r=1, n_xi=1,
        controller_dynamics=lambda q, xi, r, p: q[0] - r[0])


def lti_trajectory(dt: float, n_steps: int):
    system = lti_system()
    trajectory = system.propagate([0.0, 0.0], [0.0, 0.0], np.zeros((n_steps + 1, 1)), dt,
                                  n_steps)
    return system, trajectory


def _factorial(i: int) -> int:
    return 1 if i < 2 else i * _factorial(i - 1)


def test_lti_radius_is_the_discrete_l1_norm_of_the_impulse_response():
    dt, n_steps = 0.02, 150
    system, trajectory = lti_trajectory(dt, n_steps)
    A_d = sum(np.linalg.matrix_power(A_LTI * dt, i) / _factorial(i) for i in range(5))
    B_d = dt * sum(np.linalg.matrix_power(A_LTI * dt, i) / _factorial(i + 1)
                   for i in range(4)) @ B_LTI
    bounds = np.array([0.7, 0.2])
    # the RK4 map of x' = A x + B w, w held over the step, written out:
    # x+ = sum_{i<=4} (A dt)^i / i! x + dt sum_{i<=3} (A dt)^i / (i+1)! B w
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.3, -0.5, 2.0], [0.3, -0.5, 0.0]])
    expected = np.zeros((n_steps + 1, 4))
    powers = [np.eye(3)]
    for _ in range(n_steps):
        powers.append(powers[-1] @ A_d)
    for k in range(1, n_steps + 1):
        for s in range(k):
            expected[k] += np.abs(C @ powers[k - 1 - s] @ B_d) @ bounds
    signal = BoundedSignal([0, 1], bounds)
    np.testing.assert_allclose(signal.radius(system, trajectory, C), expected, rtol=1e-10,
                               atol=1e-14)
    np.testing.assert_allclose(signal.state_radius(system, trajectory), expected[:, :2],
                               rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(signal.state_radius(system, trajectory, [0.3, -0.5]),
                               expected[:, 3], rtol=1e-10, atol=1e-14)
    # the oscillating response: the signal tube is well above the constant-parameter one
    constant = np.abs(trajectory.Pi[:, 0, :]) @ bounds
    assert np.all(expected[:, 0] >= constant - 1e-12)
    assert expected[-1, 0] > 1.5 * constant[-1]


def test_lti_radius_tends_to_the_continuous_l1_integral():
    dt, n_steps = 1e-3, 2000
    system, trajectory = lti_trajectory(dt, n_steps)
    bounds = np.array([0.5, 0.1])
    radius = BoundedSignal([0, 1], bounds).state_radius(system, trajectory)
    # alpha(t) = sum_j b_j int_0^t |e_i^T expm(A tau) B_j| d tau, trapezoid on 20 000 points
    for t in (0.3, 1.0, 2.0):
        tau = np.linspace(0.0, t, 20_001)
        step = expm(A_LTI * (tau[1] - tau[0]))
        responses = np.empty((tau.size, 3, 2))
        responses[0] = B_LTI
        for i in range(1, tau.size):
            responses[i] = step @ responses[i - 1]
        integrand = np.abs(responses[:, :2, :]) @ bounds
        exact = np.sum(0.5 * (integrand[1:] + integrand[:-1]), axis=0) * (tau[1] - tau[0])
        # piecewise-constant pulses and RK4 differ from the integral by O(dt^2) per sign
        # change of the impulse response: a relative 1e-4 at dt = 1 ms
        np.testing.assert_allclose(radius[int(round(t / dt))], exact, rtol=1e-4)


# --------------------------------------------------------------------------- nonlinear loop
# A pendulum, q = (theta, omega), under a PID *without* gravity cancellation, so the
# linearisation about the swinging nominal varies in time (A through cos theta), and
# with a tip force entering through cos theta (B varies in time too). Parameters
# p = (m, l, w_tau, w_force): two signals, a torque and a horizontal tip force, nominal 0.
#
# To fly a time-varying signal through the engine's own simulator, the signal also
# enters through the reference: r = (theta_r, omega_r, w_tau(t), w_force(t)), which
# the control law passes to the plant as the inputs u[1], u[2], and the plant adds them
# to p[2], p[3]. With all three RK4 stage references of step s set to w_s, the signal
# is piecewise constant per step, the convention of the tube.
G = 9.81
PENDULUM_P = np.array([0.8, 0.6, 0.0, 0.0])


def _pendulum_dynamics(q, u, p):
    m, l, w_tau, w_force = p[0], p[1], p[2] + u[1], p[3] + u[2]
    torque = u[0] - m * G * l * ca.sin(q[0]) - 0.05 * q[1] + w_tau + w_force * l * ca.cos(q[0])
    return ca.vertcat(q[1], torque / (m * l * l))


def _pendulum_control(q, xi, r, p):
    m, l = p[0], p[1]
    e, e_dot = q[0] - r[0], q[1] - r[1]
    tau = m * G * l * ca.sin(r[0]) - 12.0 * e - 3.0 * e_dot - 10.0 * xi[0]
    return ca.vertcat(tau, r[2], r[3])


def pendulum_system() -> ClosedLoopSystem:
    return ClosedLoopSystem(_pendulum_dynamics, _pendulum_control, n_q=2, n_u=3, n_p=4,
                            n_r=4, n_xi=1,
                            controller_dynamics=lambda q, xi, r, p: q[0] - r[0])


DT, N_STEPS = 0.01, 300


def pendulum_stages(signal=None) -> np.ndarray:
    """Stage references (N, 12): the swing theta_r = 1.2 sin(1.5 t), and the signal
    ``(N, 2)`` held over each step (zero for the nominal)."""
    t = DT * np.arange(N_STEPS)
    stages = np.zeros((N_STEPS, 12))
    for column, offset in enumerate((0.0, 0.5 * DT, DT)):
        tau = t + offset
        stages[:, 4 * column] = 1.2 * np.sin(1.5 * tau)
        stages[:, 4 * column + 1] = 1.8 * np.cos(1.5 * tau)
        if signal is not None:
            stages[:, 4 * column + 2: 4 * column + 4] = signal
    return stages


@pytest.fixture(scope="module")
def pendulum():
    system = pendulum_system()
    trajectory = system.propagate([0.0, 1.8], PENDULUM_P, pendulum_stages(), DT, N_STEPS)
    return system, trajectory


def _fly(system, signal):
    return system.simulate([0.0, 1.8], PENDULUM_P, pendulum_stages(signal), DT, N_STEPS)


def test_the_step_linearisation_is_the_engine_s_sensitivity_recursion(pendulum):
    system, trajectory = pendulum
    A, B = step_linearisation(system, trajectory, [0, 2, 3])
    assert A.shape == (N_STEPS, 3, 3) and B.shape == (N_STEPS, 3, 3)
    # S_{k+1} = A_k S_k + B_k is what propagate integrates (Pi, Pi_xi; Psi, Psi_xi)
    S_p, S_q = np.zeros((3, 3)), np.eye(3)[:, :2]
    for k in range(N_STEPS):
        S_p, S_q = A[k] @ S_p + B[k], A[k] @ S_q
        Pi = np.vstack([trajectory.Pi[k + 1], trajectory.Pi_xi[k + 1]])[:, [0, 2, 3]]
        Psi = np.vstack([trajectory.Psi[k + 1], trajectory.Psi_xi[k + 1]])
        np.testing.assert_allclose(S_p, Pi, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(S_q, Psi, rtol=1e-9, atol=1e-12)
    # and the loop is time varying: the linearisation changes along the swing
    assert np.abs(A[0] - A[N_STEPS // 3]).max() > 1e-3
    assert np.abs(B[0] - B[N_STEPS // 3]).max() > 1e-5


@pytest.mark.parametrize("step, direction", [(120, [1.0, 0.0]), (300, [0.0, 1.0]),
                                             (210, [0.6, -0.8])])
def test_bang_bang_signals_attain_the_radius(pendulum, step, direction):
    system, trajectory = pendulum
    nominal = _fly(system, None)
    errors = []
    for scale in (1e-3, 5e-4):
        signal = BoundedSignal([2, 3], scale * np.array([1.0, 2.0]))
        radius = signal.state_radius(system, trajectory, direction)[step]
        w = signal.worst_case(system, trajectory, step, direction)
        assert np.all(np.abs(w[:step]) == signal.bounds) and not w[step:].any()
        deviation = np.dot(direction, _fly(system, w).q[step] - nominal.q[step])
        errors.append(abs(deviation / radius - 1.0))
    # first order: attained up to a relative error that shrinks with the bounds
    assert errors[0] < 5e-4
    assert errors[1] < 0.7 * errors[0] or errors[1] < 1e-6


def test_random_bounded_signals_stay_inside_the_tube(pendulum):
    system, trajectory = pendulum
    signal = BoundedSignal([2, 3], [0.01, 0.02])
    state = signal.state_radius(system, trajectory)
    torque = signal.input_radius(system, trajectory)[:, 0]
    tip = signal.output_radius(system, trajectory, lambda q, p: p[1] * ca.sin(q[0]))[:, 0]
    nominal = _fly(system, None)
    rng = np.random.default_rng(12)
    ratios = []
    for run in range(40):
        if run % 2:  # uniform values, new every step
            w = rng.uniform(-1.0, 1.0, size=(N_STEPS, 2))
        else:  # a random telegraph at the bounds, switching every 0.05-0.5 s
            w = np.empty((N_STEPS, 2))
            for j in range(2):
                switches = np.cumsum(rng.integers(5, 50, size=N_STEPS))
                flips = np.searchsorted(switches, np.arange(N_STEPS), side="right")
                w[:, j] = rng.choice([-1.0, 1.0]) * (-1.0) ** flips
        flight = _fly(system, w * signal.bounds)
        deviation = np.abs(flight.q - nominal.q)
        d_torque = np.abs(flight.u[:, 0] - nominal.u[:, 0])
        d_tip = np.abs(PENDULUM_P[1] * (np.sin(flight.q[:, 0]) - np.sin(nominal.q[:, 0])))
        for value, radius in ((deviation, state), (d_torque, torque), (d_tip, tip)):
            assert np.all(value <= radius * (1 + 1e-3) + 1e-12)
        ratios.append((deviation[100:] / state[100:]).max())
    assert max(ratios) > 0.6  # after 1 s, the best random run comes close: not vacuous


def test_input_and_output_radii_are_the_radii_of_their_jacobians(pendulum):
    system, trajectory = pendulum
    signal = BoundedSignal([2, 3], [0.01, 0.02])
    # du/dx of the torque by central differences of the control law (independent)
    x = np.hstack([trajectory.q, trajectory.xi])
    stages = trajectory.reference_stages
    refs = np.vstack([stages[:, :4], stages[-1:, 8:]])
    C = np.zeros((N_STEPS + 1, 1, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-6
        for k in range(N_STEPS + 1):
            plus = float(system.control_law(x[k] + e, refs[k], PENDULUM_P)[0])
            minus = float(system.control_law(x[k] - e, refs[k], PENDULUM_P)[0])
            C[k, 0, i] = (plus - minus) / 2e-6
    np.testing.assert_allclose(signal.input_radius(system, trajectory)[:, 0],
                               signal.radius(system, trajectory, C)[:, 0], rtol=1e-6,
                               atol=1e-12)
    # an output that reads the signal directly adds b_j |dy/dp_j| at every time
    y = signal.output_radius(system, trajectory, lambda q, p: ca.vertcat(q[0] + 3.0 * p[3],
                                                                         q[1]))
    np.testing.assert_allclose(y[:, 0], signal.state_radius(system, trajectory, [1.0, 0.0])
                               + 3.0 * 0.02, rtol=1e-12)
    np.testing.assert_allclose(y[:, 1], signal.state_radius(system, trajectory)[:, 1],
                               rtol=1e-12)


@pytest.mark.parametrize(
    "parameters, bounds, message",
    [([0, 0], [1.0, 1.0], "parameters must be distinct"),
     ([0, -1], [1.0, 1.0], "parameters must be indices >= 0"),
     ([0.5], [1.0], "parameters must be integer indices"),
     ([], [], "parameters must be a non-empty"),
     ([0, 1], [1.0], "bounds must have one entry per parameter"),
     ([0], [-1.0], "bounds must be >= 0"),
     ([0], [np.inf], "bounds must be finite")],
)
def test_bad_signals_are_value_errors_naming_the_argument(parameters, bounds, message):
    with pytest.raises(ValueError, match=message):
        BoundedSignal(parameters, bounds)


def test_bad_uses_are_value_errors(pendulum):
    system, trajectory = pendulum
    with pytest.raises(ValueError, match=r"parameters must be indices in \[0, 4\)"):
        BoundedSignal([7], [1.0]).state_radius(system, trajectory)
    signal = BoundedSignal([2], [1.0])
    with pytest.raises(ValueError, match="C must have shape"):
        signal.radius(system, trajectory, np.eye(2))
    with pytest.raises(ValueError, match="directions must have shape"):
        signal.state_radius(system, trajectory, [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="no reference_stages"):
        signal.state_radius(system, _fly(system, None))
    with pytest.raises(ValueError, match="step must be an integer"):
        signal.worst_case(system, trajectory, N_STEPS + 1, [1.0, 0.0])
