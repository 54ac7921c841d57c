"""Tubes along closed-loop trajectories: outputs (eq. 6), Monte Carlo coverage."""

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from conftest import DT, N_STEPS


def tip(q, p):
    """Pendulum tip position (x, y) = l (sin th, -cos th): depends on q and on p."""
    return ca.vertcat(p[1] * ca.sin(q[0]), -p[1] * ca.cos(q[0]))


def test_output_sensitivity_matches_finite_differences(pendulum):
    system, q0, p, reference = pendulum
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS)
    output = st.output_sensitivity(trajectory, tip)
    assert output.y.shape == (N_STEPS + 1, 2)
    h = 1e-6

    def tip_of(q0_, p_):
        return st.output_sensitivity(
            system.simulate(q0_, p_, reference, DT, N_STEPS, p_controller=p), tip).y

    for j in range(3):
        e = np.eye(3)[j] * h
        fd = (tip_of(q0, p + e) - tip_of(q0, p - e)) / (2 * h)
        np.testing.assert_allclose(output.Pi_y[:, :, j], fd, atol=1e-6)
    for j in range(2):
        e = np.eye(2)[j] * h
        fd = (tip_of(q0 + e, p) - tip_of(q0 - e, p)) / (2 * h)
        np.testing.assert_allclose(output.Psi_y[:, :, j], fd, atol=1e-6)


def test_output_of_a_batch_has_values_only(pendulum):
    system, q0, p, reference = pendulum
    batch = system.simulate(np.stack([q0, q0 + 0.01]), p, reference, DT, 20)
    output = st.output_sensitivity(batch, tip)
    assert output.y.shape == (2, 21, 2) and output.Pi_y is None
    single = st.output_sensitivity(system.simulate(q0 + 0.01, p, reference, DT, 20), tip)
    np.testing.assert_allclose(output.y[1], single.y, atol=1e-14)


def coverage(system, q0, p, reference, uncertainty, samples, rng, radius=st.tube_radius):
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS)
    tubes = uncertainty.state_tubes(trajectory, radius=radius)
    d_p, d_q0 = uncertainty.sample(rng, samples)
    runs = system.simulate(q0 + d_q0, p + d_p, reference, DT, N_STEPS, p_controller=p)
    inside = np.all(np.abs(runs.q - trajectory.q) <= tubes * (1 + 1e-9) + 1e-12, axis=(1, 2))
    return inside.sum(), runs, trajectory, tubes


@pytest.mark.parametrize("which", ["msd", "pendulum"])
def test_seeded_monte_carlo_stays_inside_the_tubes(request, which):
    system, q0, p, reference = request.getfixturevalue(which)
    uncertainty = st.Uncertainty(0.05 * p, [0.02, 0.02])
    inside, runs, trajectory, tubes = coverage(system, q0, p, reference, uncertainty, 300,
                                               np.random.default_rng(2024))
    # The first-order tube bounds the linearised deviation exactly; with 5 % bounds the
    # second-order remainder is small compared to the margin left by uniform sampling.
    assert inside == 300
    # ... and it is not vacuous: the worst sample reaches a sizeable part of the tube.
    ratio = np.abs(runs.q - trajectory.q)[:, 1:] / tubes[1:]
    assert ratio.max() > 0.5


def test_linear_worst_case_reaches_the_tube_boundary(pendulum):
    system, q0, p, reference = pendulum
    uncertainty = st.Uncertainty(0.02 * p, [0.01, 0.01])
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS)
    tubes = uncertainty.state_tubes(trajectory)
    k = 120
    d_p, d_q0 = uncertainty.worst_case(trajectory, k, [1.0, 0.0])
    run = system.simulate(q0 + d_q0, p + d_p, reference, DT, N_STEPS, p_controller=p)
    ratio = (run.q[k, 0] - trajectory.q[k, 0]) / tubes[k, 0]
    assert ratio == pytest.approx(1.0, abs=0.05)


def test_tubes_without_initial_state_or_legacy_cover_no_more(msd):
    system, q0, p, reference = msd
    uncertainty = st.Uncertainty(0.05 * p, [0.05, 0.05])
    full, *_ = coverage(system, q0, p, reference, uncertainty, 200, np.random.default_rng(5))
    no_psi, *_ = coverage(system, q0, p, reference, uncertainty.without_initial_state(), 200,
                          np.random.default_rng(5))
    legacy, *_ = coverage(system, q0, p, reference, uncertainty, 200, np.random.default_rng(5),
                          radius=st.legacy_tube_radius)
    assert full == 200
    assert no_psi < full and legacy <= full


def test_input_and_output_tubes_have_the_documented_shapes(pendulum):
    system, q0, p, reference = pendulum
    trajectory = system.propagate(q0, p, reference, DT, 30)
    uncertainty = st.Uncertainty(0.1 * p, [0.1, 0.0])
    assert uncertainty.input_tubes(trajectory).shape == (31, 1)
    output = st.output_sensitivity(trajectory, tip)
    tube = uncertainty.output_tubes(output)
    assert tube.shape == (31, 2)
    np.testing.assert_allclose(
        tube, st.tube_radius(np.concatenate([output.Pi_y, output.Psi_y], -1), uncertainty.W))
