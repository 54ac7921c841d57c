"""The sensitivities are the exact derivatives of the RK4 closed loop (Sect. II)."""

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm

import sensitube as st
from conftest import DT, N_STEPS

STEP = 1e-6


def central_difference(simulate, nominal, index, field):
    plus, minus = nominal.copy(), nominal.copy()
    plus[index] += STEP
    minus[index] -= STEP
    return (getattr(simulate(plus), field) - getattr(simulate(minus), field)) / (2 * STEP)


@pytest.mark.parametrize("field, sensitivity", [("q", "Pi"), ("xi", "Pi_xi"), ("u", "Theta")])
def test_parameter_sensitivities_match_finite_differences(any_system, field, sensitivity):
    system, q0, p, reference = any_system
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS)
    for j in range(system.n_p):
        # Only the plant is perturbed: the controller keeps the nominal parameters.
        fd = central_difference(
            lambda pp: system.simulate(q0, pp, reference, DT, N_STEPS, p_controller=p), p, j, field
        )
        exact = getattr(trajectory, sensitivity)[:, :, j]
        assert exact.shape == fd.shape
        scale = max(1.0, np.abs(exact).max(initial=0.0))
        assert np.abs(exact - fd).max(initial=0.0) < 1e-6 * scale, (sensitivity, j)


@pytest.mark.parametrize("field, sensitivity", [("q", "Psi"), ("xi", "Psi_xi"), ("u", "Phi")])
def test_initial_state_sensitivities_match_finite_differences(any_system, field, sensitivity):
    system, q0, p, reference = any_system
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS)
    for j in range(system.n_q):
        fd = central_difference(
            lambda qq: system.simulate(qq, p, reference, DT, N_STEPS), q0, j, field
        )
        exact = getattr(trajectory, sensitivity)[:, :, j]
        scale = max(1.0, np.abs(exact).max(initial=0.0))
        assert np.abs(exact - fd).max(initial=0.0) < 1e-6 * scale, (sensitivity, j)


def test_initial_conditions_of_the_sensitivities(any_system):
    system, q0, p, reference = any_system
    trajectory = system.propagate(q0, p, reference, DT, 5)
    np.testing.assert_array_equal(trajectory.Pi[0], 0.0)
    np.testing.assert_array_equal(trajectory.Psi[0], np.eye(system.n_q))
    np.testing.assert_array_equal(trajectory.Psi_xi[0], 0.0)


def test_nominal_of_propagate_is_the_simulation(any_system):
    system, q0, p, reference = any_system
    propagated = system.propagate(q0, p, reference, DT, N_STEPS)
    simulated = system.simulate(q0, p, reference, DT, N_STEPS)
    np.testing.assert_allclose(propagated.q, simulated.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(propagated.u, simulated.u, rtol=0, atol=1e-10)


def test_lti_closed_loop_state_transition_is_the_matrix_exponential():
    # x'' = u, u = -K x gives q' = A q with A = [[0, 1], [-k1, -k2]]; Psi(t) = expm(A t).
    A = np.array([[0.0, 1.0], [-4.0, -1.5]])
    system = st.ClosedLoopSystem(
        lambda q, u, p: ca.vertcat(q[1], u[0]),
        lambda q, xi, r, p: ca.vertcat(-4.0 * q[0] - 1.5 * q[1]),
        n_q=2, n_u=1, n_p=0, n_r=0,
    )
    dt, n = 0.005, 400
    trajectory = system.propagate([1.0, 0.0], [], lambda t: ca.SX(0, 1), dt, n)
    for k in (0, 100, 250, 400):
        np.testing.assert_allclose(trajectory.Psi[k], expm(A * k * dt), atol=1e-9)
    # Phi = du/dq0 = -K Psi.
    np.testing.assert_allclose(trajectory.Phi[:, 0, :], -np.array([4.0, 1.5]) @ trajectory.Psi,
                               atol=1e-12)


def test_lti_parameter_sensitivity_has_its_closed_form():
    # q' = -a q + b with q(0) = 0: dq/db = (1 - e^{-a t}) / a.
    a = 2.0
    system = st.ClosedLoopSystem(
        lambda q, u, p: ca.vertcat(-a * q[0] + p[0] + u[0]),
        lambda q, xi, r, p: ca.vertcat(0 * q[0]),
        n_q=1, n_u=1, n_p=1, n_r=0,
    )
    trajectory = system.propagate([0.0], [0.7], np.zeros((201, 0)), 0.01, 200)
    exact = (1 - np.exp(-a * trajectory.t)) / a
    np.testing.assert_allclose(trajectory.Pi[:, 0, 0], exact, atol=1e-9)
