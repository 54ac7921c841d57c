"""Tests of the Tilthex model and controller (paper Sect. IV)."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sensitube import ClosedLoopSystem
from sensitube.robots.tilthex.reference import REFERENCE_SIZE, rest_to_rest, rotation_to_rpy
from sensitube.robots.tilthex import model as th

E3 = np.array([0.0, 0.0, 1.0])


def random_rotation(rng) -> np.ndarray:
    return Rotation.random(random_state=rng).as_matrix()


def state(position, R, velocity, omega) -> np.ndarray:
    return np.concatenate([position, np.asarray(R).reshape(-1, order="F"), velocity, omega])


def perturbed_parameters(rng, residual=False) -> np.ndarray:
    p = th.nominal_parameters(residual)
    p[0] *= 1 + 0.1 * rng.uniform(-1, 1)
    p[1:4] = 0.03 * rng.uniform(-1, 1, 3)
    p[4:22] *= 1 + 0.1 * rng.uniform(-1, 1, 18)
    if residual:
        p[22:25] = rng.uniform(-2, 2, 3)
        p[25:28] = rng.uniform(-0.2, 0.2, 3)
    return p


def f(q, u, p, model=th.NOMINAL_MODEL) -> np.ndarray:
    return np.array(th.dynamics(q, u, p, model=model)).reshape(-1)


# --------------------------------------------------------------------------- layout
def test_layout_and_names():
    assert len(th.STATE_NAMES) == th.N_STATES == 18
    assert len(th.INPUT_NAMES) == 6
    assert len(th.PARAMETER_NAMES) == 22
    assert th.parameter_names(True)[22:] == th.RESIDUAL_WRENCH_NAMES
    p = th.nominal_parameters()
    assert p.shape == (22,)
    assert p[0] == pytest.approx(2.1)
    np.testing.assert_allclose(p[th.PARAMETER_SLICES["tilt_angles"]], np.deg2rad(20.0))
    np.testing.assert_array_equal(th.nominal_parameters(True)[22:], 0.0)
    q = th.hover_state((1.0, 2.0, 3.0), (0.1, -0.2, 0.3))
    np.testing.assert_array_equal(q[0:3], [1.0, 2.0, 3.0])
    R = q[3:12].reshape(3, 3, order="F")
    np.testing.assert_allclose(R, Rotation.from_euler("ZYX", [0.3, -0.2, 0.1]).as_matrix(),
                               atol=1e-15)


def test_make_system_sizes():
    system = th.make_system()
    assert isinstance(system, ClosedLoopSystem)
    assert (system.n_q, system.n_u, system.n_p, system.n_r, system.n_xi) == (18, 6, 22, 18, 6)
    assert system.parameter_names == th.PARAMETER_NAMES
    assert th.make_system(residual_wrench=True).n_p == 28


def test_invalid_arguments_are_named():
    with pytest.raises(ValueError, match="p must have 22"):
        th.dynamics(th.hover_state(), np.zeros(6), np.zeros(5))
    with pytest.raises(ValueError, match="q must have 18"):
        th.dynamics(np.zeros(17), np.zeros(6), th.nominal_parameters())
    with pytest.raises(ValueError, match="speed_min"):
        th.TilthexModel(speed_min=700.0)
    with pytest.raises(ValueError, match="mass"):
        th.TilthexModel(mass=-1.0)


# --------------------------------------------------------------------------- statics
def test_hover_is_an_equilibrium_at_nominal_inputs():
    p = th.nominal_parameters()
    u = th.hover_input(p)
    np.testing.assert_allclose(u, u[0])  # symmetric airframe: all propellers alike
    assert np.sqrt(u[0]) == pytest.approx(th.NOMINAL_MODEL.hover_speed)
    dq = f(th.hover_state((0.5, -1.0, 2.0)), u, p)
    assert np.abs(dq).max() < 1e-10


@pytest.mark.parametrize("residual", [False, True])
def test_hover_with_offsets_and_tilted_attitude(residual):
    rng = np.random.default_rng(3)
    p = perturbed_parameters(rng, residual)
    rpy = (0.05, -0.04, 1.0)
    u = th.hover_input(p, rpy)
    dq = f(th.hover_state((0.0, 0.0, 1.0), rpy), u, p)
    assert np.abs(dq).max() < 1e-10
    # moving the hover input breaks the equilibrium (the test can fail)
    assert np.abs(f(th.hover_state((0.0, 0.0, 1.0), rpy), 1.01 * u, p)).max() > 1e-3


def test_hover_sits_well_inside_the_speed_limits():
    lower, upper = th.input_bounds()
    u = th.hover_input()
    assert np.all(lower < u) and np.all(u < upper)
    speed = np.sqrt(u)
    assert 2 * th.NOMINAL_MODEL.speed_min < speed.min()
    assert speed.max() < 0.75 * th.NOMINAL_MODEL.speed_max


def test_allocation_full_rank_and_well_conditioned():
    F = th.allocation_matrix(th.nominal_parameters())
    assert np.linalg.matrix_rank(F) == 6
    assert np.linalg.cond(F) < 10.0
    rng = np.random.default_rng(0)
    for _ in range(20):
        assert np.linalg.cond(th.allocation_matrix(perturbed_parameters(rng))) < 15.0
    # zero tilt loses full actuation
    no_tilt = th.nominal_parameters()
    no_tilt[16:22] = 0.0
    assert np.linalg.matrix_rank(th.allocation_matrix(no_tilt)) < 6


def independent_allocation(p, model=th.NOMINAL_MODEL):
    """Body-frame wrench per unit u_i, built with scipy rotations (eqs. 21-22)."""
    columns = []
    for i in range(6):
        theta = i * np.pi / 3
        tilt = (-1) ** i * p[16 + i]
        R_p = Rotation.from_euler("ZX", [theta, tilt]).as_matrix()  # intrinsic: Rz Rx
        z = R_p @ E3
        position = model.arm_length * np.array([np.cos(theta), np.sin(theta), 0.0])
        spin = (-1) ** i  # counter-clockwise for positively tilted propellers
        force = p[4 + i] * z
        columns.append(np.concatenate([force, np.cross(position, force) - spin * p[10 + i] * z]))
    return np.array(columns).T


def test_allocation_matches_propeller_geometry():
    rng = np.random.default_rng(1)
    p = perturbed_parameters(rng)
    np.testing.assert_allclose(th.allocation_matrix(p), independent_allocation(p),
                               rtol=1e-12, atol=1e-18)


def test_propeller_positions():
    rng = np.random.default_rng(2)
    R = random_rotation(rng)
    q = state([1.0, 2.0, 3.0], R, np.zeros(3), np.zeros(3))
    centres = th.propeller_positions(q)
    assert centres.shape == (3, 6)
    np.testing.assert_allclose(np.linalg.norm(centres - q[0:3, None], axis=0), 0.39)
    np.testing.assert_allclose(R.T @ (centres[:, 0] - q[0:3]), [0.39, 0.0, 0.0], atol=1e-15)
    symbolic = th.propeller_positions(ca.SX.sym("q", 18))
    assert isinstance(symbolic, ca.SX) and symbolic.shape == (3, 6)


# --------------------------------------------------------------------------- dynamics
def test_mass_matrix_is_the_kinetic_energy_hessian():
    rng = np.random.default_rng(4)
    p = perturbed_parameters(rng)
    m, r_c, I_c = p[0], p[1:4], np.diag(th.NOMINAL_MODEL.inertia)
    R = random_rotation(rng)
    nu = ca.SX.sym("nu", 6)
    v_com = nu[0:3] + ca.mtimes(ca.DM(R), ca.cross(nu[3:6], ca.DM(r_c)))
    energy = 0.5 * m * ca.dot(v_com, v_com) + 0.5 * ca.mtimes([nu[3:6].T, ca.DM(I_c), nu[3:6]])
    hessian = np.array(ca.evalf(ca.hessian(energy, nu)[0]))
    M = np.array(th.mass_matrix(state(np.zeros(3), R, np.zeros(3), np.zeros(3)), p))
    np.testing.assert_allclose(M, hessian, atol=1e-14)
    np.testing.assert_allclose(M, M.T, atol=1e-15)
    assert np.linalg.eigvalsh(M).min() > 0


def newton_euler_about_com(q, u, p, model=th.NOMINAL_MODEL):
    """(p_ddot, omega_dot) from Newton for the CoM and Euler about the CoM, world frame."""
    R = q[3:12].reshape(3, 3, order="F")
    w = q[15:18]
    m, r_c, I_c = p[0], p[1:4], np.diag(model.inertia)
    W_f, W_t = (p[22:25], p[25:28]) if p.size > 22 else (np.zeros(3), np.zeros(3))
    wrench = independent_allocation(p, model) @ u
    f_body, tau_origin = wrench[:3], wrench[3:]
    com_acceleration = (R @ f_body + W_f) / m - model.gravity * E3
    # torques about the CoM, world frame; all forces act at O_v = p_com - R r_c
    arm = -R @ r_c
    torque = R @ tau_origin + np.cross(arm, R @ f_body) + R @ W_t + np.cross(arm, W_f)
    # d/dt (R I_c w) = torque  ->  R (I_c w_dot + w x I_c w) = torque
    w_dot = np.linalg.solve(I_c, R.T @ torque - np.cross(w, I_c @ w))
    # p = p_com - R r_c  ->  p_ddot = a_com - R (w_dot x r_c + w x (w x r_c))
    p_ddot = com_acceleration - R @ (np.cross(w_dot, r_c) + np.cross(w, np.cross(w, r_c)))
    return p_ddot, w_dot


@pytest.mark.parametrize("residual", [False, True])
def test_accelerations_match_independent_newton_euler(residual):
    rng = np.random.default_rng(5)
    for _ in range(5):
        p = perturbed_parameters(rng, residual)
        q = state(rng.normal(size=3), random_rotation(rng), rng.normal(size=3),
                  rng.normal(scale=2.0, size=3))
        u = rng.uniform(*th.input_bounds())
        dq = f(q, u, p)
        p_ddot, w_dot = newton_euler_about_com(q, u, p)
        np.testing.assert_allclose(dq[12:15], p_ddot, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(dq[15:18], w_dot, rtol=1e-10, atol=1e-10)
        # and the closed form solves the compact form M nu_dot + h = F u + W (eq. 24)
        lhs = np.array(th.mass_matrix(q, p)) @ dq[12:18] + np.array(th.bias_wrench(q, p)).ravel()
        rhs = np.array(th.input_wrench_matrix(q, p)) @ u
        if residual:
            rhs = rhs + p[22:28]
        np.testing.assert_allclose(lhs, rhs, rtol=1e-10, atol=1e-10)


def test_free_flight_conserves_momentum_and_energy():
    model = dataclasses.replace(th.NOMINAL_MODEL, gravity=0.0)
    p = th.nominal_parameters(model=model)
    p[1:4] = [0.03, -0.02, 0.04]
    m, r_c, I_c = p[0], p[1:4], np.diag(model.inertia)
    q0 = state([0.1, 0.2, 0.3], Rotation.from_euler("ZYX", [0.3, 0.2, -0.1]).as_matrix(),
               [0.4, -0.3, 0.2], [1.5, -1.0, 2.5])
    qs = ca.SX.sym("q", 18)
    rhs = ca.Function("f", [qs], [th.dynamics(qs, np.zeros(6), p, model=model)])
    dt = 1e-3
    k1 = rhs(qs)
    k2 = rhs(qs + dt / 2 * k1)
    k3 = rhs(qs + dt / 2 * k2)
    k4 = rhs(qs + dt * k3)
    step = ca.Function("step", [qs], [qs + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    trajectory = np.array(step.mapaccum(2000)(q0)).T  # 2 s

    def invariants(q):
        R = q[3:12].reshape(3, 3, order="F")
        v_com = q[12:15] + R @ np.cross(q[15:18], r_c)
        linear = m * v_com
        angular = R @ I_c @ q[15:18]  # about the CoM, world frame
        energy = 0.5 * m * v_com @ v_com + 0.5 * q[15:18] @ I_c @ q[15:18]
        return linear, angular, energy

    L0, H0, E0 = invariants(q0)
    for q in trajectory[::100]:
        L, H, E = invariants(q)
        np.testing.assert_allclose(L, L0, rtol=0, atol=1e-10 * np.linalg.norm(L0))
        np.testing.assert_allclose(H, H0, rtol=0, atol=1e-10 * np.linalg.norm(H0))
        assert abs(E - E0) < 1e-10 * E0
    # the rotation actually moved: the invariants are not trivially constant
    assert np.linalg.norm(trajectory[-1, 3:12] - q0[3:12]) > 1.0
    assert th.orthonormality_error(trajectory).max() < 1e-10


def test_orthonormalisation_pulls_back_to_so3():
    p = th.nominal_parameters()
    R = 1.001 * Rotation.from_euler("ZYX", [0.3, 0.2, -0.1]).as_matrix()
    q0 = state(np.zeros(3), R, np.zeros(3), [0.5, -0.3, 0.2])
    qs = ca.SX.sym("q", 18)
    rhs = ca.Function("f", [qs], [th.dynamics(qs, th.hover_input(p), p)])
    dt = 0.01
    k1 = rhs(qs)
    k2 = rhs(qs + dt / 2 * k1)
    k3 = rhs(qs + dt / 2 * k2)
    k4 = rhs(qs + dt * k3)
    step = ca.Function("step", [qs], [qs + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    trajectory = np.array(step.mapaccum(200)(q0)).T
    errors = th.orthonormality_error(np.vstack([q0, trajectory]))
    k = th.NOMINAL_MODEL.orthonormalisation_gain
    # first order: the symmetric error decays like exp(-k t)
    assert errors[-1] == pytest.approx(errors[0] * np.exp(-2 * k), rel=0.05)


# --------------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def system():
    return th.make_system()


@pytest.fixture(scope="module")
def reference():
    free = np.array([[0.1, -0.05], [0.05, 0.1], [0.0, 0.05], [0.02, 0.0], [-0.02, 0.01],
                     [0.1, 0.0]])
    return rest_to_rest([0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [1.0, -0.5, 1.5, 0.05, -0.08, 0.8],
                        3.0, free)


def reference_start(reference):
    r0 = reference(0.0)
    return th.hover_state(r0[0:3], r0[9:12])


def test_controller_tracks_the_nominal_reference_exactly(system, reference):
    p = th.nominal_parameters()
    run = system.simulate(reference_start(reference), p, reference, 0.01, 300)
    r = reference(run.t)
    assert np.abs(run.q[:, 0:3] - r[:, 0:3]).max() < 1e-6
    rpy = np.array([rotation_to_rpy(q[3:12].reshape(3, 3, order="F")) for q in run.q])
    assert np.abs(rpy - r[:, 9:12]).max() < 1e-6
    assert np.abs(run.q[:, 15:18] - r[:, 12:15]).max() < 1e-5
    assert np.abs(run.xi).max() < 1e-6
    assert th.orthonormality_error(run.q).max() < 1e-8
    lower, upper = th.input_bounds()
    assert np.all(run.u > lower) and np.all(run.u < upper)


def test_controller_rejects_initial_offset_and_constant_wrench():
    system = th.make_system(residual_wrench=True)
    p = th.nominal_parameters(True)
    p[22:28] = [0.8, -0.5, 1.0, 0.02, -0.03, 0.01]  # unknown to the controller
    p_controller = th.nominal_parameters(True)
    target = np.array([0.0, 0.0, 1.0])
    # 8 s: the triple position pole at 2 rad/s settles to 1e-4 of the offset in about 7 s
    steps = 800
    reference = np.tile(np.concatenate([target, np.zeros(REFERENCE_SIZE - 3)]), (steps + 1, 1))
    q0 = th.hover_state(target + [0.05, -0.04, 0.03], (0.03, -0.02, 0.05))
    run = system.simulate(q0, p, reference, 0.01, steps, p_controller=p_controller)
    assert np.abs(run.q[0, 0:3] - target).max() > 0.03
    assert np.abs(run.q[-1, 0:3] - target).max() < 1e-3  # integral action: no offset left
    # the 0.05 rad attitude jump excites fast transients (RK4 error ~1e-7), then decays
    errors = th.orthonormality_error(run.q)
    assert errors.max() < 1e-6 and errors[-1] < 1e-8
    # with integral action off, the unknown wrench leaves a steady offset
    no_integral = dataclasses.replace(th.DEFAULT_GAINS, position_i=0.0, attitude_i=0.0)
    run = th.make_system(True, gains=no_integral).simulate(q0, p, reference, 0.01, steps,
                                                           p_controller=p_controller)
    assert np.abs(run.q[-1, 0:3] - target).max() > 1e-3


def test_controller_ignores_the_residual_wrench_entries():
    rng = np.random.default_rng(6)
    q = state(rng.normal(size=3), random_rotation(rng), rng.normal(size=3), rng.normal(size=3))
    xi, r = rng.normal(size=6), rng.normal(size=18)
    p = th.nominal_parameters(True)
    u0 = np.array(th.control(q, xi, r, p))
    p[22:28] = 5.0
    np.testing.assert_allclose(np.array(th.control(q, xi, r, p)), u0, rtol=1e-14)


def test_feedback_linearisation_realises_the_virtual_input():
    rng = np.random.default_rng(7)
    p = perturbed_parameters(rng)
    q = state(rng.normal(size=3), random_rotation(rng), rng.normal(size=3), rng.normal(size=3))
    xi, r = rng.normal(size=6), rng.normal(size=18)
    u = np.array(th.control(q, xi, r, p)).ravel()
    nu = np.array(th.virtual_input(q, xi, r)).ravel()
    np.testing.assert_allclose(f(q, u, p)[12:18], nu, rtol=1e-9, atol=1e-9)


def test_gains_are_a_triple_pole():
    gains = th.TilthexGains.critically_damped(th.DEFAULT_POSITION_POLE, th.DEFAULT_ATTITUDE_POLE)
    assert gains == th.DEFAULT_GAINS
    for kp, kd, ki in ((gains.position_p, gains.position_d, gains.position_i),
                       (gains.attitude_p, gains.attitude_d, gains.attitude_i)):
        roots = np.roots([1.0, kd, kp, ki])
        np.testing.assert_allclose(roots.real, -kd / 3, rtol=1e-4)
        assert np.abs(roots.imag).max() < 1e-3 * kd


def test_mass_sensitivity_matches_finite_differences(system, reference):
    p = th.nominal_parameters()
    q0 = reference_start(reference)
    nominal = system.propagate(q0, p, reference, 0.01, 100)
    h = 1e-4
    plus, minus = p.copy(), p.copy()
    plus[0] += h
    minus[0] -= h
    runs = [system.simulate(q0, x, reference, 0.01, 100, p_controller=p) for x in (plus, minus)]
    fd = (runs[0].q - runs[1].q) / (2 * h)
    np.testing.assert_allclose(nominal.Pi[:, :, 0], fd, atol=1e-6 * np.abs(fd).max())
    assert np.abs(fd[:, 2]).max() > 1e-3  # a heavier robot sags
