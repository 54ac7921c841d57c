"""Uniform sampling inside the uncertainty ellipsoid (Sect. V-A)."""

import numpy as np
import pytest

import sensitube as st


def test_samples_lie_inside_and_are_uniform_in_volume():
    rng = np.random.default_rng(42)
    axes = np.array([0.5, 2.0, 0.0, 1.0])  # one exactly known quantity
    samples = st.sample_ellipsoid(rng, axes, 40000)
    assert samples.shape == (40000, 4)
    np.testing.assert_array_equal(samples[:, 2], 0.0)
    radius = np.sqrt(np.sum((samples[:, [0, 1, 3]] / axes[[0, 1, 3]]) ** 2, axis=1))
    assert radius.max() <= 1.0
    # Uniform in a 3-ball: P(radius <= s) = s^3.
    for s in (0.3, 0.6, 0.9):
        assert np.mean(radius <= s) == pytest.approx(s**3, abs=0.01)
    # Symmetric about the centre, with E[x_i^2] = a_i^2 / (d + 2).
    np.testing.assert_allclose(samples.mean(axis=0), 0.0, atol=0.02)
    np.testing.assert_allclose(np.mean(samples[:, [0, 1, 3]] ** 2, axis=0),
                               axes[[0, 1, 3]] ** 2 / 5, rtol=0.03)


def test_sampling_is_reproducible_with_a_seed():
    a = st.sample_ellipsoid(np.random.default_rng(7), [1.0, 2.0], 10)
    b = st.sample_ellipsoid(np.random.default_rng(7), [1.0, 2.0], 10)
    np.testing.assert_array_equal(a, b)


def test_sampling_rejects_bad_arguments():
    with pytest.raises(TypeError, match="rng"):
        st.sample_ellipsoid(0, [1.0], 3)
    with pytest.raises(ValueError, match="semi_axes must be >= 0"):
        st.sample_ellipsoid(np.random.default_rng(), [1.0, -1.0], 3)


def test_uncertainty_splits_samples_and_worst_cases(msd):
    system, q0, p, reference = msd
    trajectory = system.propagate(q0, p, reference, 0.01, 100)
    uncertainty = st.Uncertainty(0.1 * p, [0.05, 0.0])
    d_p, d_q0 = uncertainty.sample(np.random.default_rng(0), 5)
    assert d_p.shape == (5, 3) and d_q0.shape == (5, 2)
    np.testing.assert_array_equal(d_q0[:, 1], 0.0)
    d_p, d_q0 = uncertainty.worst_case(trajectory, 60, [1.0, 0.0])
    linear = trajectory.Pi[60, 0] @ d_p + trajectory.Psi[60, 0] @ d_q0
    assert linear == pytest.approx(uncertainty.state_tubes(trajectory)[60, 0])
