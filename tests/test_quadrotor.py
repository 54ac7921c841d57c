"""The quadrotor model against an independent Newton-Euler, its flat references and sensitivities."""

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from sensitube.robots import quadrotor as quad

G = quad.NOMINAL_MODEL.gravity
DT, N_STEPS = 0.01, 300


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def newton_euler_about_com(R, w, u, p):
    """Hand-derived: Newton for the CoM, Euler about the CoM; returns (p_ddot, w_dot).

    Rotors at L (1,0,0), (0,1,0), (-1,0,0), (0,-1,0); spins -1, +1, -1, +1 about body z;
    thrust k_f u along body z, reaction moment -spin k_tau u about body z.
    """
    m, J, r_c = p[0], np.diag(p[1:4]), p[4:7]
    k_f, k_tau, L = p[7:11], p[11:15], p[15]
    rotors = L * np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]])
    spins = [-1, 1, -1, 1]
    e3 = np.array([0.0, 0.0, 1.0])
    thrust_body = sum(k_f[i] * u[i] * e3 for i in range(4))
    torque_com = sum(np.cross(rotors[i] - r_c, k_f[i] * u[i] * e3)
                     - spins[i] * k_tau[i] * u[i] * e3 for i in range(4))
    w_dot = np.linalg.solve(J, torque_com - np.cross(w, J @ w))
    com_acceleration = R @ thrust_body / m - G * e3
    # the CoM is at p + R r_c: its acceleration is p_ddot + R (w_dot x r_c + w x (w x r_c))
    p_ddot = com_acceleration - R @ (np.cross(w_dot, r_c) + np.cross(w, np.cross(w, r_c)))
    return p_ddot, w_dot


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dynamics_match_an_independent_newton_euler(seed):
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    w, v, pos = rng.normal(size=3) * 2.0, rng.normal(size=3), rng.normal(size=3)
    p = quad.nominal_parameters() * (1 + 0.2 * rng.uniform(-1, 1, size=16))
    p[4:7] = rng.uniform(-0.02, 0.02, size=3)
    u = rng.uniform(300.0, 700.0, size=4) ** 2
    q = np.concatenate([pos, R.reshape(-1, order="F"), v, w])
    qdot = np.array(quad.dynamics(q, u, p)).reshape(-1)
    p_ddot, w_dot = newton_euler_about_com(R, w, u, p)
    np.testing.assert_allclose(qdot[0:3], v, rtol=1e-13)
    np.testing.assert_allclose(qdot[3:12].reshape(3, 3, order="F"), R @ skew(w), atol=1e-12)
    np.testing.assert_allclose(qdot[12:15], p_ddot, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(qdot[15:18], w_dot, rtol=1e-10, atol=1e-9)


def test_hover_input_holds_the_robot_at_rest_for_perturbed_parameters():
    p = quad.nominal_parameters()
    p[[0, 7, 8, 12]] *= (1.1, 0.95, 1.05, 0.9)
    p[4:6] = (0.004, -0.003)
    q = quad.hover_state((0.5, -1.0, 2.0, 0.0))
    qdot = np.array(quad.dynamics(q, quad.hover_input(p), p)).reshape(-1)
    np.testing.assert_allclose(qdot, 0.0, atol=1e-12)
    speeds = np.sqrt(quad.hover_input())
    np.testing.assert_allclose(speeds, quad.NOMINAL_MODEL.hover_speed, rtol=1e-12)
    low, high = quad.input_bounds()
    assert np.all((speeds**2 > low) & (speeds**2 < high))


def test_flat_reference_attitude_and_rates_are_consistent():
    reference = quad.reference((0, 0, 1, 0), (2, 1, 1.5, 0.8), 3.0)
    h = 1e-5
    for t in (0.4, 1.3, 2.2):
        r = reference(t)
        R = reference.rotation(t)
        # thrust axis along a + g e3, heading from the yaw
        thrust = r[6:9] + np.array([0, 0, G])
        np.testing.assert_allclose(R[:, 2], thrust / np.linalg.norm(thrust), atol=1e-12)
        assert abs(np.cross(R[:, 2], [np.cos(r[9]), np.sin(r[9]), 0]) @ R[:, 0]) < 1e-12
        # omega = vee(R^T dR/dt) and its derivative, by central differences in time
        dR = (reference.rotation(t + h) - reference.rotation(t - h)) / (2 * h)
        S = R.T @ dR
        np.testing.assert_allclose([S[2, 1], S[0, 2], S[1, 0]], r[10:13], atol=1e-7)
        dw = (reference(t + h)[10:13] - reference(t - h)[10:13]) / (2 * h)
        np.testing.assert_allclose(dw, r[13:16], atol=1e-5)
        # velocity and acceleration are the derivatives of the position
        np.testing.assert_allclose((reference(t + h)[0:3] - reference(t - h)[0:3]) / (2 * h),
                                   r[3:6], atol=1e-8)
    np.testing.assert_allclose(reference(-1.0)[:4], (0, 0, 1, 0), atol=1e-15)
    end = reference(5.0)
    np.testing.assert_allclose(end[:3], (2, 1, 1.5))
    np.testing.assert_allclose(end[3:9], 0.0, atol=1e-12)
    np.testing.assert_allclose(end[10:], 0.0, atol=1e-12)
    times = np.linspace(0, 3, 7)
    np.testing.assert_allclose(reference.sample(times), np.array([reference(t) for t in times]))


@pytest.fixture(scope="module")
def system():
    return quad.make_system()


def test_nominal_closed_loop_tracks_the_flat_reference_exactly(system):
    """With the true parameters the feed-forward is exact: errors stay at round-off."""
    start, goal = (0.0, 0.0, 1.0, 0.0), (2.0, 1.0, 1.5, 0.8)
    reference = quad.reference(start, goal, 3.0)
    run = system.simulate(quad.hover_state(start), quad.nominal_parameters(), reference,
                          DT, N_STEPS)
    r = reference.sample(run.t)
    assert np.abs(run.q[:, 0:3] - r[:, 0:3]).max() < 1e-6
    assert np.abs(run.q[:, 15:18] - r[:, 10:13]).max() < 1e-5
    low, high = quad.input_bounds()
    assert np.all(run.u > low) and np.all(run.u < high)


def test_controller_recovers_from_an_initial_offset_within_the_input_limits(system):
    start = (0.0, 0.0, 1.0, 0.0)
    q0 = quad.hover_state(start)
    q0[0:3] += 0.15
    run = system.simulate(q0, quad.nominal_parameters(), quad.reference(start, start, 1.0),
                          DT, 500)
    assert np.linalg.norm(run.q[-1, 0:3] - start[:3]) < 0.01
    low, high = quad.input_bounds()
    assert np.all(run.u >= low) and np.all(run.u <= high)


@pytest.mark.parametrize("column", ["m", "J_xx", "r_cx", "k_f2", "k_tau1", "L", "q0_x"])
def test_sensitivities_match_finite_differences_of_simulate(system, column):
    start, goal = (0.0, 0.0, 1.0, 0.0), (1.5, -1.0, 1.5, 0.5)
    reference = quad.reference(start, goal, 2.5)
    q0, p = quad.hover_state(start), quad.nominal_parameters()
    nominal = system.propagate(q0, p, reference, DT, 250)
    dp, dq0 = np.zeros(16), np.zeros(18)
    if column == "q0_x":
        dq0[0] = 1e-4
        analytic = nominal.Psi[:, :, 0] * 1e-4
    else:
        i = quad.PARAMETER_NAMES.index(column)
        step = 1e-4 * (abs(p[i]) if p[i] else 1e-2)
        dp[i] = step
        analytic = nominal.Pi[:, :, i] * step
    plus = system.simulate(q0 + dq0, p + dp, reference, DT, 250, p_controller=p)
    minus = system.simulate(q0 - dq0, p - dp, reference, DT, 250, p_controller=p)
    central = 0.5 * (plus.q - minus.q)
    scale = np.abs(central).max()
    assert scale > 0
    np.testing.assert_allclose(analytic, central, atol=1e-5 * scale)


def test_rotor_positions_are_an_output_with_sensitivities(system):
    q = quad.hover_state((1.0, 2.0, 3.0, np.pi / 2))
    centres = quad.rotor_positions(q)
    L = quad.NOMINAL_MODEL.arm_length
    np.testing.assert_allclose(np.linalg.norm(centres - np.array([[1.0], [2.0], [3.0]]),
                                              axis=0), L)
    np.testing.assert_allclose(centres[:, 0], (1.0, 2.0 + L, 3.0), atol=1e-15)  # front rotor
    nominal = system.propagate(quad.hover_state((0, 0, 1, 0)), quad.nominal_parameters(),
                               quad.reference((0, 0, 1, 0), (1, 0, 1, 0), 1.0), DT, 100)
    out = st.output_sensitivity(nominal, lambda q, p: ca.vec(quad.rotor_positions(q, p)))
    # d(front rotor x)/dL = R[0, 0] = 1 at the level, yaw-free hover
    np.testing.assert_allclose(out.Pi_y[0, 0, quad.PARAMETER_NAMES.index("L")], 1.0)


def test_bad_arguments_name_themselves():
    with pytest.raises(ValueError, match="start"):
        quad.reference((0, 0, 1), (1, 1, 1, 0), 2.0)
    with pytest.raises(ValueError, match="duration"):
        quad.reference((0, 0, 1, 0), (1, 1, 1, 0), 0.0)
    with pytest.raises(TypeError, match="gains"):
        quad.make_system(gains={"position_p": 1.0})
    with pytest.raises(ValueError, match="position_pole"):
        quad.QuadrotorGains.critically_damped(position_pole=-1.0)
    with pytest.raises(ValueError, match="speed_min"):
        quad.QuadrotorModel(speed_min=900.0)
    with pytest.raises(ValueError, match="p must have 16"):
        quad.dynamics(np.zeros(18), np.zeros(4), np.zeros(3))


def test_attitude_integral_is_optional_and_keeps_exact_tracking():
    gains = quad.QuadrotorGains.critically_damped(2.0, 6.0, attitude_integral=True)
    assert gains.attitude_i == 216.0 and gains.n_integrators == 6
    system = quad.make_system(gains=gains)
    assert system.n_xi == 6 and quad.make_system().n_xi == 3
    start, goal = (0.0, 0.0, 1.0, 0.0), (1.0, 1.0, 1.0, -0.5)
    reference = quad.reference(start, goal, 2.0)
    run = system.simulate(quad.hover_state(start), quad.nominal_parameters(), reference,
                          DT, 250)
    assert np.abs(run.q[:, 0:3] - reference.sample(run.t)[:, 0:3]).max() < 1e-6
