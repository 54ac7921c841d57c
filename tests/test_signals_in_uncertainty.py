"""Uncertainty(signals=BoundedSignal): constant set + bounded-signal radius (issue 12)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from sensitube import BoundedSignal, ClosedLoopSystem, Uncertainty, output_sensitivity
from sensitube.core.tubes import tube_radius

# A PID double integrator with a force signal p[0], a velocity-bias signal p[1] and a
# constant input-gain error p[2] (nominal 0): q' = (q1 + p1, (1 + p2) u + p0).
KP, KD, KI = 14.0, 4.0, 20.0
SIGNALS = BoundedSignal([0, 1], [0.7, 0.2])
BOUNDS_P, BOUNDS_Q0 = np.array([0.3, 0.4, 0.1]), np.array([0.05, 0.02])


def system_and_trajectory(dt=0.02, n_steps=120):
    system = ClosedLoopSystem(
        lambda q, u, p: ca.vertcat(q[1] + p[1], (1 + p[2]) * u[0] + p[0]),
        lambda q, xi, r, p: -KP * (q[0] - r[0]) - KD * q[1] - KI * xi[0],
        n_q=2, n_u=1, n_p=3, n_r=1, n_xi=1,
        controller_dynamics=lambda q, xi, r, p: q[0] - r[0])
    reference = np.sin(np.linspace(0.0, 2.0, n_steps + 1))[:, None]
    return system, system.propagate([0.0, 0.0], [0.0, 0.0, 0.0], reference, dt, n_steps)


def output(q, p):
    return ca.vertcat(q[0] + 0.5 * q[1], q[1] ** 2 + p[0])


@pytest.mark.parametrize("kind", ["ellipsoid", "box", "superquadric"])
def test_composed_tubes_are_the_constant_set_radius_plus_the_signal_radius(kind):
    system, trajectory = system_and_trajectory()
    composed = Uncertainty(BOUNDS_P, BOUNDS_Q0, set=kind, p=3.0, signals=SIGNALS)
    constant_bounds = BOUNDS_P.copy()
    constant_bounds[[0, 1]] = 0.0
    constant = Uncertainty(constant_bounds, BOUNDS_Q0, set=kind, p=3.0)
    # the signals' constant bounds leave the set
    np.testing.assert_array_equal(composed.parameter_bounds, constant_bounds)
    delta_p, _ = composed.sample(np.random.default_rng(1), 50)
    assert np.all(delta_p[:, :2] == 0.0) and np.any(delta_p[:, 2] != 0.0)

    state = composed.state_tubes(trajectory, system=system)
    expected = constant.state_tubes(trajectory) + SIGNALS.state_radius(system, trajectory)
    np.testing.assert_allclose(state, expected, rtol=1e-13, atol=1e-15)
    assert np.all(state[1:] > constant.state_tubes(trajectory)[1:])  # the signal term is there

    directions = np.array([[1.0, 0.0], [0.6, -0.8]])
    along = composed.state_tubes(trajectory, directions, system=system)
    for d, n in enumerate(directions):
        np.testing.assert_allclose(
            along[:, d], constant.state_tubes(trajectory, n)
            + SIGNALS.state_radius(system, trajectory, n), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(composed.state_tubes(trajectory, directions[1], system=system),
                               along[:, 1], rtol=1e-13, atol=1e-15)

    np.testing.assert_allclose(
        composed.input_tubes(trajectory, system=system),
        constant.input_tubes(trajectory) + SIGNALS.input_radius(system, trajectory),
        rtol=1e-13, atol=1e-15)

    y = output_sensitivity(trajectory, output)
    np.testing.assert_allclose(
        composed.output_tubes(y, system=system, trajectory=trajectory, output_function=output),
        constant.output_tubes(y) + SIGNALS.output_radius(system, trajectory, output),
        rtol=1e-13, atol=1e-15)

    # tubes without Psi keep the signal term (signals are not initial states)
    np.testing.assert_allclose(
        composed.without_initial_state().state_tubes(trajectory, system=system),
        constant.without_initial_state().state_tubes(trajectory)
        + SIGNALS.state_radius(system, trajectory), rtol=1e-13, atol=1e-15)


def test_without_signals_every_tube_is_bit_for_bit_the_set_radius():
    system, trajectory = system_and_trajectory()
    plain = Uncertainty(BOUNDS_P, BOUNDS_Q0)
    G = np.concatenate([trajectory.Pi, trajectory.Psi], axis=-1)
    W = np.concatenate([BOUNDS_P, BOUNDS_Q0]) ** 2
    np.testing.assert_array_equal(plain.state_tubes(trajectory), tube_radius(G, W))
    np.testing.assert_array_equal(plain.state_tubes(trajectory, system=system),
                                  tube_radius(G, W))
    np.testing.assert_array_equal(plain.input_tubes(trajectory),
                                  tube_radius(np.concatenate([trajectory.Theta, trajectory.Phi],
                                                             axis=-1), W))
    np.testing.assert_array_equal(plain.parameter_bounds, BOUNDS_P)


def test_signals_need_the_system_and_valid_indices():
    system, trajectory = system_and_trajectory(n_steps=10)
    composed = Uncertainty(BOUNDS_P, BOUNDS_Q0, signals=SIGNALS)
    for call in (lambda: composed.state_tubes(trajectory),
                 lambda: composed.input_tubes(trajectory)):
        with pytest.raises(ValueError, match="system must be given"):
            call()
    y = output_sensitivity(trajectory, output)
    with pytest.raises(ValueError, match="output_function"):
        composed.output_tubes(y, system=system)
    with pytest.raises(ValueError, match="signals"):
        Uncertainty(BOUNDS_P, BOUNDS_Q0, signals=BoundedSignal([3], [0.1]))
    with pytest.raises(TypeError, match="signals"):
        Uncertainty(BOUNDS_P, BOUNDS_Q0, signals=[0, 1])
