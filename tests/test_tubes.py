"""Tube radii (Sect. III): support function, legacy reading of [11], properties."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from hypothesis.extra.numpy import arrays

import sensitube as st

finite = hs.floats(-10, 10, allow_nan=False, allow_infinity=False)


@hs.composite
def problems(draw):
    rows = draw(hs.integers(1, 5))
    m = draw(hs.integers(1, 6))
    G = draw(arrays(float, (rows, m), elements=finite))
    W = draw(arrays(float, (m,), elements=hs.floats(0, 4, allow_nan=False)))
    n = draw(arrays(float, (rows,), elements=finite))
    return G, W, n


@settings(max_examples=200, deadline=None)
@given(problems())
def test_radius_is_the_support_function_of_the_ellipsoid(problem):
    G, W, n = problem
    alpha = st.tube_radius(G, W, n)
    worst = st.linear_worst_case(G, W, n)
    # sigma* is in the unit ball and attains the radius ...
    assert np.linalg.norm(worst.sigma) <= 1 + 1e-12
    attained = n @ G @ worst.delta
    assert attained == pytest.approx(alpha, rel=1e-9, abs=1e-9)
    # ... and no point of the unit ball does better.
    rng = np.random.default_rng(0)
    sigma = st.sample_ellipsoid(rng, np.ones(G.shape[1]), 200)
    assert np.all(sigma @ (np.sqrt(W)[:, None] * G.T) @ n <= alpha + 1e-9)


@settings(max_examples=200, deadline=None)
@given(problems())
def test_legacy_radius_never_exceeds_the_proposed_one(problem):
    G, W, n = problem
    if np.linalg.norm(n) < 1e-6:
        return
    unit = n / np.linalg.norm(n)
    assert st.legacy_tube_radius(G, W, unit) <= st.tube_radius(G, W, unit) * (1 + 1e-7) + 1e-12
    assert np.all(st.legacy_tube_radius(G, W) <= st.tube_radius(G, W) * (1 + 1e-7) + 1e-12)


@settings(max_examples=100, deadline=None)
@given(problems(), hs.floats(0.01, 100))
def test_radius_scales_with_the_bounds(problem, scale):
    # Scaling every maximum deviation by s scales the tube by s; re-scaling a parameter's
    # units (column of G by 1/s, bound by s) leaves the tube unchanged.
    G, W, n = problem
    np.testing.assert_allclose(st.tube_radius(G, W * scale**2, n), scale * st.tube_radius(G, W, n),
                               rtol=1e-9, atol=1e-12)
    units = np.linspace(0.5, 3, G.shape[1]) * scale
    np.testing.assert_allclose(st.tube_radius(G / units, W * units**2, n), st.tube_radius(G, W, n),
                               rtol=1e-9, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(problems())
def test_diagonal_and_matrix_weights_agree(problem):
    G, W, n = problem
    np.testing.assert_allclose(st.tube_radius(G, np.diag(W), n), st.tube_radius(G, W, n),
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(st.tube_radius(G, np.diag(W)), st.tube_radius(G, W),
                               rtol=1e-9, atol=1e-12)


def test_legacy_radius_is_the_boundary_distance_along_the_direction():
    # K = diag(a^2, b^2): along e1 both formulas give a; along the diagonal the boundary
    # point t (1, 1)/sqrt2 has t^2/2 (1/a^2 + 1/b^2) = 1, while the support radius is
    # sqrt((a^2 + b^2) / 2).
    a, b = 2.0, 0.5
    G = np.diag([a, b])
    W = np.ones(2)
    n = np.array([1.0, 1.0]) / np.sqrt(2)
    assert st.legacy_tube_radius(G, W, [1.0, 0.0]) == pytest.approx(a)
    assert st.legacy_tube_radius(G, W, n) == pytest.approx(np.sqrt(2 / (1 / a**2 + 1 / b**2)))
    assert st.tube_radius(G, W, n) == pytest.approx(np.sqrt((a**2 + b**2) / 2))
    # A flat ellipsoid: a direction leaving its span has zero boundary distance.
    assert st.legacy_tube_radius(np.array([[1.0], [0.0]]), [1.0], n) == 0.0


def test_tube_radius_broadcasts_over_time_and_direction_stacks():
    rng = np.random.default_rng(1)
    G = rng.normal(size=(7, 4, 3, 5))
    W = rng.random(5)
    directions = rng.normal(size=(2, 3))
    stacked = st.tube_radius(G, W, directions)
    assert stacked.shape == (7, 4, 2)
    assert stacked[3, 2, 1] == pytest.approx(st.tube_radius(G[3, 2], W, directions[1]))
    rows = st.tube_radius(G, W)
    assert rows.shape == (7, 4, 3)
    assert rows[1, 1, 2] == pytest.approx(np.sqrt(np.sum(G[1, 1, 2] ** 2 * W)))


@pytest.mark.parametrize(
    "W, message",
    [([1.0, -1.0], "W must be >= 0"), ([[1.0, 0.0], [0.0, -1.0]], "positive semi-definite"),
     ([[1.0, 2.0], [0.0, 1.0]], "symmetric"), ([1.0, np.nan], "finite"), ([1.0], "length")],
)
def test_bad_weights_are_rejected(W, message):
    with pytest.raises(ValueError, match=message):
        st.tube_radius(np.ones((3, 2)), W)


def test_bad_direction_is_rejected():
    with pytest.raises(ValueError, match="n must have shape"):
        st.tube_radius(np.ones((3, 2)), [1.0, 1.0], n=[1.0, 0.0])
