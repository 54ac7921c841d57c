"""The momentum observer for any rigid body (observers.momentum.rigid_body_momentum):
the Tilthex's closed-form terms again, and a UR5 with a payload its controller ignores."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sensitube.observers.momentum import (estimate_rigid_body_residual, first_order_filter,
                                          momentum_terms, rigid_body_momentum)
from sensitube.robots import get_robot
from sensitube.robots.tilthex import model as th


def test_the_generic_terms_are_the_tilthex_closed_form_on_so3():
    """Mdot nu by a directional derivative along the plant's flow equals the derived
    closed form (observers.momentum docstring) at random states with a CoM offset."""
    terms = rigid_body_momentum(get_robot("tilthex"), th.N_INPUTS, th.N_PARAMETERS)
    rng = np.random.default_rng(3)
    p = th.nominal_parameters()
    p[1:4] = [0.01, -0.02, 0.015]  # a CoM offset: Mdot is not zero
    for _ in range(5):
        R = Rotation.random(random_state=rng).as_matrix()
        q = np.concatenate([rng.normal(size=3), R.reshape(-1, order="F"), rng.normal(size=6)])
        u = rng.uniform(1e4, 3e5, th.N_INPUTS)
        momentum, sigma = (np.array(value).ravel() for value in terms(q, u, p))
        closed_momentum, closed_sigma = momentum_terms(q[None], u[None], p)
        np.testing.assert_allclose(momentum, closed_momentum[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(sigma, closed_sigma[0], rtol=1e-12, atol=1e-12)


def test_a_robot_without_rigid_body_terms_is_named():
    import sensitube as st
    from conftest import msd_control, msd_dynamics, msd_integrator

    class Spring:  # a robot of the protocol that gives no (M, h, F)
        name, twist_rows = "spring", slice(1, 2)

        def make_system(self, compile=None):
            return st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=2, n_u=1, n_p=3, n_r=3,
                                       controller_dynamics=msd_integrator, n_xi=1)

        def rigid_body_terms(self, q, p):
            return None

    with pytest.raises(ValueError, match="'spring' gives no"):
        rigid_body_momentum(Spring(), 1, 3)


def test_the_observer_follows_the_filtered_payload_torque_of_an_arm():
    """A UR5 carries 1 kg more payload than its controller knows. The true residual is
    W = M_n nu_dot + h_n - F_n u with the true plant's accelerations; the observer, which
    sees only states and inputs, must return W low-pass filtered at K_O."""
    pytest.importorskip("adam")
    import casadi as ca

    robot = get_robot("ur5")
    system = robot.make_system(compile=False)
    p_n = robot.nominal_parameters()
    names = list(robot.robot.parameter_names)
    p_true = p_n.copy()
    p_true[names.index("m_payload")] += 1.0
    case = robot.default_cases[0]
    dt, n_steps, gain = 0.005, 200, 25.0
    run = system.simulate(robot.initial_state(case["start"]), p_true,
                          robot.reference(case["start"], case["goal"], 1.0), dt, n_steps,
                          p_controller=p_n)
    terms = rigid_body_momentum(robot, system.n_u, system.n_p)
    estimate = estimate_rigid_body_residual(terms, run.q, run.u, p_n, dt, gain)

    q, u, p = ca.SX.sym("q", system.n_q), ca.SX.sym("u", system.n_u), ca.SX.sym("p", system.n_p)
    M, h, F = robot.rigid_body_terms(q, ca.DM(p_n))
    nu_dot = robot.plant_dynamics(q, u, p)[robot.twist_rows]  # the true plant's
    residual = ca.Function("W", [q, u, p], [ca.mtimes(M, nu_dot) + h - ca.mtimes(F, u)])
    W = np.array(residual.map(n_steps + 1)(run.q.T, run.u.T, p_true)).T
    a = float(np.exp(-gain * dt))
    reference = first_order_filter((1 - a) / dt * 0.5 * dt * (W[:-1] + W[1:]), a)

    scale = np.abs(reference).max()
    assert scale > 1.0  # 1 kg at the tip: newton-metres at the shoulder and elbow
    assert np.abs(estimate - reference).max() < 0.02 * scale
    # and a model without the mismatch sees nothing of it
    assert np.abs(estimate_rigid_body_residual(terms, run.q, run.u, p_true, dt, gain)).max() \
        < 0.02 * scale
