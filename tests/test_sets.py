"""Uncertainty sets (issue 12): support functions, extreme points, samples, CasADi radii."""

import itertools
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from hypothesis.extra.numpy import arrays
from scipy import stats

import sensitube as st

# Entries are 0 or of magnitude >= 1e-100: eq. (17) squares products of them, which
# underflow below about 1e-154 (documented in sensitube.core.tubes), far outside any
# physical sensitivity or bound.
finite = hs.one_of(hs.just(0.0), hs.floats(1e-100, 10), hs.floats(-10, -1e-100))
nonnegative = hs.one_of(hs.just(0.0), hs.floats(1e-100, 3))


@hs.composite
def problems(draw, max_m=6):
    rows = draw(hs.integers(1, 4))
    m = draw(hs.integers(1, max_m))
    G = draw(arrays(float, (rows, m), elements=finite))
    a = draw(arrays(float, (m,), elements=nonnegative))
    n = draw(arrays(float, (rows,), elements=finite))
    return G, a, n


def all_sets(a):
    return [st.Ellipsoid(a), st.Box(a), st.Superquadric(a, 2.0), st.Superquadric(a, 3.5),
            st.Superquadric(a, 40.0)]


# ---------------------------------------------------------------------- radius
@settings(max_examples=150, deadline=None)
@given(problems())
def test_box_radius_is_the_maximum_over_all_vertices(problem):
    G, a, n = problem
    vertices = np.array(list(itertools.product((-1.0, 1.0), repeat=a.size))) * a
    brute = (vertices @ G.T @ n).max()
    assert st.Box(a).radius(G, n) == pytest.approx(brute, rel=1e-12, abs=1e-12)
    # along the rows (n = None), each row is its own brute-force maximum
    per_row = (vertices @ G.T).max(axis=0)
    np.testing.assert_allclose(st.Box(a).radius(G), per_row, rtol=1e-12, atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(problems())
def test_superquadric_with_p_2_is_the_ellipsoid(problem):
    G, a, n = problem
    ellipsoid, superquadric = st.Ellipsoid(a), st.Superquadric(a, 2.0)
    tiny = 1e-100  # eq. (17) squares the semi-axes, which underflows below 1e-154
    np.testing.assert_allclose(superquadric.radius(G, n), ellipsoid.radius(G, n),
                               rtol=1e-12, atol=tiny)
    np.testing.assert_allclose(superquadric.radius(G), ellipsoid.radius(G), rtol=1e-12, atol=tiny)
    np.testing.assert_allclose(superquadric.worst_case(G, n), ellipsoid.worst_case(G, n),
                               rtol=1e-12, atol=1e-14 * max(1.0, a.max(initial=0)))


def test_superquadric_grows_with_p_towards_the_box_within_the_norm_bound():
    rng = np.random.default_rng(1)
    m = 10
    a = rng.uniform(0.1, 2.0, m)
    G = rng.standard_normal((50, 3, m))  # 50 random sensitivities, 3 rows each
    box = st.Box(a).radius(G)
    previous = st.Ellipsoid(a).radius(G)
    for p in (2.5, 3.0, 4.0, 8.0, 16.0, 64.0, 256.0):
        radius = st.Superquadric(a, p).radius(G)
        assert np.all(radius >= previous * (1 - 1e-12)), p  # the l_p balls grow with p
        assert np.all(radius <= box * (1 + 1e-12)), p
        assert np.all(box <= m ** (1.0 / p) * radius * (1 + 1e-12)), p  # Hoelder
        previous = radius
    assert np.all(box / radius <= 1.01)  # p = 256, m = 10: within 1 %


def test_radius_broadcasts_over_leading_axes_and_direction_stacks():
    rng = np.random.default_rng(2)
    a = rng.uniform(0.0, 1.0, 5)
    G = rng.standard_normal((4, 3, 2, 5))
    n = rng.standard_normal((6, 2))
    for uncertainty_set in all_sets(a):
        stacked = uncertainty_set.radius(G, n)
        assert stacked.shape == (4, 3, 6)
        assert stacked[2, 1, 4] == pytest.approx(uncertainty_set.radius(G[2, 1], n[4]), rel=1e-12)
        assert uncertainty_set.radius(G).shape == (4, 3, 2)


# ---------------------------------------------------------------------- extreme points
@settings(max_examples=100, deadline=None)
@given(problems())
def test_extreme_points_attain_the_radius_and_nothing_in_the_set_does_better(problem):
    G, a, n = problem
    rng = np.random.default_rng(0)
    product = st.ProductSet(st.Box(a[:1]), st.Superquadric(a[1:], 5.0))
    for uncertainty_set in all_sets(a) + [product]:
        radius = uncertainty_set.radius(G, n)
        worst = uncertainty_set.worst_case(G, n)
        assert uncertainty_set.contains(worst, tolerance=1e-12)
        assert n @ G @ worst == pytest.approx(radius, rel=1e-9, abs=1e-9)
        samples = uncertainty_set.sample(rng, 300)
        assert np.all(samples @ G.T @ n <= radius + 1e-9)


def test_product_set_radii_add():
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0.1, 1, 3), rng.uniform(0.1, 1, 4)
    G = rng.standard_normal((5, 2, 7))
    product = st.ProductSet(st.Box(a), st.Ellipsoid(b))
    np.testing.assert_allclose(product.radius(G),
                               st.Box(a).radius(G[..., :3]) + st.Ellipsoid(b).radius(G[..., 3:]),
                               rtol=1e-14)


# ---------------------------------------------------------------------- samples
def lp_ball_second_moment(d: int, p: float) -> float:
    """E x_1^2 for x uniform in the unit l_p ball of dimension d: the moments of the
    l_p ball, E prod |x_i|^{k_i} = Gamma(1 + d/p) / Gamma(1 + (d + sum k)/p)
    prod Gamma((k_i + 1)/p) / Gamma(1/p) (from its volume (2 Gamma(1 + 1/p))^d / Gamma(1 + d/p))."""
    return math.exp(math.lgamma(1 + d / p) - math.lgamma(1 + (d + 2) / p)
                    + math.lgamma(3 / p) - math.lgamma(1 / p))


def test_the_second_moment_formula_on_cases_known_by_hand():
    assert lp_ball_second_moment(1, 2.0) == pytest.approx(1 / 3)  # uniform on [-1, 1]
    assert lp_ball_second_moment(3, 2.0) == pytest.approx(1 / 5)  # unit ball: E x^2 = 1/(d+2)
    assert lp_ball_second_moment(4, 1e6) == pytest.approx(1 / 3, rel=1e-5)  # the cube


@pytest.mark.parametrize("uncertainty_set,p", [
    (st.Superquadric([0.5, 2.0, 0.0, 1.0, 3.0], 4.0), 4.0),
    (st.Superquadric([0.5, 2.0, 0.0, 1.0, 3.0], 2.0), 2.0),
    (st.Superquadric([0.5, 2.0, 0.0, 1.0, 3.0], 25.0), 25.0),
    (st.Ellipsoid([0.5, 2.0, 0.0, 1.0, 3.0]), 2.0),
    (st.Box([0.5, 2.0, 0.0, 1.0, 3.0]), math.inf),
])
def test_samples_are_inside_and_uniform(uncertainty_set, p):
    rng = np.random.default_rng(4)
    count = 20000
    samples = uncertainty_set.sample(rng, count)
    a = uncertainty_set.semi_axes
    assert samples.shape == (count, a.size)
    assert np.all(uncertainty_set.contains(samples, tolerance=1e-12))
    assert np.all(samples[:, a == 0] == 0)
    d = int((a > 0).sum())
    sigma = samples[:, a > 0] / a[a > 0]
    # second moments against the closed form of the l_p ball (d active axes) ...
    expected = 1 / 3 if math.isinf(p) else lp_ball_second_moment(d, p)
    squares = sigma**2
    standard_error = squares.std(axis=0) / math.sqrt(count)
    assert np.all(np.abs(squares.mean(axis=0) - expected) < 4.5 * standard_error)
    # ... and the radial law P(||sigma|| <= r) = r^d of a uniform point.
    gauge = uncertainty_set.norm(samples)
    assert stats.kstest(gauge**d, "uniform").pvalue > 1e-3


def test_a_wrong_sampler_fails_the_moment_check():
    """The check above can fail: a normalised Gaussian direction scaled by U^(1/d) (the
    ellipsoid's sampler) is not uniform in the l_4 ball."""
    rng = np.random.default_rng(4)
    d, p = 4, 4.0
    x = st.sample_ellipsoid(rng, np.ones(d), 20000)
    x = x / np.linalg.norm(x, ord=p, axis=1, keepdims=True) * np.linalg.norm(x, axis=1, keepdims=True)
    squares = x**2
    standard_error = squares.std(axis=0) / math.sqrt(x.shape[0])
    assert np.any(np.abs(squares.mean(axis=0) - lp_ball_second_moment(d, p)) > 4.5 * standard_error)


def test_product_samples_are_uniform_in_each_block():
    rng = np.random.default_rng(5)
    product = st.ProductSet(st.Box([1.0, 2.0]), st.Ellipsoid([1.0, 1.0, 1.0]))
    samples = product.sample(rng, 20000)
    assert np.all(product.contains(samples))
    assert np.allclose((samples[:, :2] / [1.0, 2.0]).__pow__(2).mean(0), 1 / 3, atol=0.01)
    assert np.allclose((samples[:, 2:] ** 2).mean(0), 1 / 5, atol=0.01)


def test_sampling_is_reproducible_from_the_generator():
    for uncertainty_set in all_sets(np.array([1.0, 0.5, 2.0])):
        first = uncertainty_set.sample(np.random.default_rng(7), 10)
        assert np.array_equal(first, uncertainty_set.sample(np.random.default_rng(7), 10))


# ---------------------------------------------------------------------- CasADi radii
def casadi_value(uncertainty_set, G, n=None, epsilon=0.0):
    return np.array(uncertainty_set.radius_casadi(ca.DM(G), n, epsilon)).reshape(-1)


@pytest.mark.parametrize("epsilon", [0.0, 1e-3, 0.3])
def test_casadi_radius_equals_the_numpy_radius_up_to_epsilon(epsilon):
    rng = np.random.default_rng(6)
    a = np.array([0.3, 0.0, 1.0, 2.0])
    G = rng.standard_normal((3, 4))
    G[2, 0] = 0.0
    n = rng.standard_normal((2, 3))
    product = st.ProductSet(st.Box(a[:2]), st.Superquadric(a[2:], 6.0))
    for uncertainty_set in all_sets(a) + [product]:
        for direction in (None, n, n[0]):
            exact = np.atleast_1d(uncertainty_set.radius(G, direction))
            smooth = casadi_value(uncertainty_set, G, direction, epsilon)
            assert np.all(smooth >= exact - 1e-12)
            assert np.all(smooth <= exact + epsilon + 1e-12)
            if epsilon == 0:
                np.testing.assert_allclose(smooth, exact, rtol=1e-12)


def test_casadi_superquadric_with_p_2_is_the_planner_ellipsoid_tube():
    rng = np.random.default_rng(8)
    a, G = rng.uniform(0.1, 1.0, 5), rng.standard_normal((4, 5))
    epsilon = 0.05
    planner = np.sqrt((G**2) @ a**2 + epsilon**2)  # planning._tube: sqrt(G W G^T + eps^2)
    np.testing.assert_allclose(casadi_value(st.Superquadric(a, 2.0), G, None, epsilon), planner,
                               rtol=1e-12)
    np.testing.assert_allclose(casadi_value(st.Ellipsoid(a), G, None, epsilon), planner, rtol=1e-12)


@pytest.mark.parametrize("uncertainty_set", [st.Superquadric([0.3, 1.0, 2.0], 4.0),
                                             st.Ellipsoid([0.3, 1.0, 2.0]),
                                             st.Box([0.3, 1.0, 2.0])])
def test_casadi_radius_gradient_matches_finite_differences(uncertainty_set):
    """The planner differentiates the radius in G: AD against central differences of the
    numpy radius (smoothed box: against its own smoothed numpy formula)."""
    rng = np.random.default_rng(9)
    G0 = rng.standard_normal((2, 3))
    n = np.array([0.6, -0.8])
    epsilon = 1e-2 if isinstance(uncertainty_set, st.Box) else 0.0
    G = ca.SX.sym("G", 2, 3)
    radius = uncertainty_set.radius_casadi(G, n, epsilon)
    gradient = ca.Function("g", [G], [ca.jacobian(radius, ca.vec(G))])
    automatic = np.array(gradient(G0)).reshape(-1)

    def numeric(matrix):
        if epsilon:
            z = uncertainty_set.semi_axes * (n @ matrix)
            return np.sqrt(z**2 + (epsilon / 3) ** 2).sum()
        return uncertainty_set.radius(matrix, n)

    h = 1e-6
    central = []
    for column in range(3):  # ca.vec stacks columns
        for row in range(2):
            step = np.zeros((2, 3))
            step[row, column] = h
            central.append((numeric(G0 + step) - numeric(G0 - step)) / (2 * h))
    np.testing.assert_allclose(automatic, central, rtol=1e-6, atol=1e-8)


def test_smoothed_superquadric_has_a_finite_hessian_where_a_term_vanishes():
    uncertainty_set = st.Superquadric([1.0, 1.0], 4.0)
    G = ca.SX.sym("G", 1, 2)
    radius = uncertainty_set.radius_casadi(G, None, 1e-3)
    hessian = ca.Function("h", [G], [ca.hessian(radius, ca.vec(G))[0]])
    assert np.all(np.isfinite(np.array(hessian(ca.DM([[1.0, 0.0]])))))


# ---------------------------------------------------------------------- projections
@pytest.mark.parametrize("uncertainty_set", [st.Ellipsoid(np.ones(4)), st.Box(np.ones(4)),
                                             st.Superquadric(np.ones(4), 3.0),
                                             st.Superquadric(np.ones(4), 12.0),
                                             st.ProductSet(st.Box(np.ones(2)),
                                                           st.Superquadric(np.ones(2), 5.0))])
def test_project_normalised_is_the_euclidean_projection(uncertainty_set):
    """P(y) is in the ball, fixes points inside it, and satisfies the variational
    inequality (y - P(y)) . (z - P(y)) <= 0 for every z in the ball, which characterises
    the Euclidean projection onto a closed convex set."""
    rng = np.random.default_rng(10)
    y = 2.0 * rng.standard_normal((40, 4))
    projected = uncertainty_set.project_normalised(y)
    assert np.all(uncertainty_set.norm(projected) <= 1 + 1e-9)
    inside = uncertainty_set.sample(rng, 40)
    np.testing.assert_allclose(uncertainty_set.project_normalised(inside), inside, atol=1e-15)
    z = np.concatenate([uncertainty_set.sample(rng, 3000),
                        uncertainty_set.project_normalised(3 * rng.standard_normal((3000, 4)))])
    inequality = np.einsum("bm,zbm->zb", y - projected, z[:, None, :] - projected[None])
    assert inequality.max() <= 1e-7


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize("make,name", [
    (lambda v: st.Ellipsoid(v), "semi_axes"),
    (lambda v: st.Box(v), "half_widths"),
    (lambda v: st.Superquadric(v, 4.0), "semi_axes"),
    (lambda v: st.Uncertainty(v, [0.1]), "parameter_bounds"),
    (lambda v: st.Uncertainty([0.1], v), "initial_state_bounds"),
])
@pytest.mark.parametrize("value", [[1.0, -0.1], [1.0, np.nan], [1.0, np.inf], [[1.0, 2.0]]])
def test_bad_bounds_raise_naming_the_argument(make, name, value):
    if name.endswith("bounds") and np.ndim(value) == 2:
        return  # Uncertainty takes any shape of bounds and flattens it
    with pytest.raises(ValueError, match=name):
        make(value)


@pytest.mark.parametrize("p", [1.99, 1.0, -3.0, np.nan, np.inf])
def test_superquadric_exponent_below_2_or_not_finite_raises(p):
    with pytest.raises(ValueError, match="p must"):
        st.Superquadric([1.0, 2.0], p)
    with pytest.raises(ValueError, match="p must"):
        st.Uncertainty([1.0], [1.0], set="superquadric", p=p)


def test_wrong_length_sensitivities_and_directions_raise():
    for uncertainty_set in all_sets(np.ones(3)):
        with pytest.raises(ValueError, match="G must have m = 3"):
            uncertainty_set.radius(np.ones((2, 4)))
        with pytest.raises(ValueError, match="n must have shape"):
            uncertainty_set.radius(np.ones((2, 3)), np.ones(3))
        with pytest.raises(ValueError, match="G must have m = 3"):
            uncertainty_set.radius_casadi(ca.SX.sym("G", 2, 4))
        with pytest.raises(ValueError, match="epsilon"):
            uncertainty_set.radius_casadi(np.ones((2, 3)), None, -1.0)
        with pytest.raises(TypeError, match="rng"):
            uncertainty_set.sample(0, 3)
        with pytest.raises(ValueError, match="delta must have shape"):
            uncertainty_set.norm(np.ones(4))


def test_uncertainty_rejects_unknown_sets():
    with pytest.raises(ValueError, match="set must be one of"):
        st.Uncertainty([1.0], [1.0], set="sphere")
    with pytest.raises(ValueError, match="initial_state_set must be one of"):
        st.Uncertainty([1.0], [1.0], set="box", initial_state_set="cube")


# ---------------------------------------------------------------------- Uncertainty
@pytest.fixture(scope="module")
def msd_run(msd):
    system, q0, p, reference = msd
    trajectory = system.propagate(q0, p, reference, 0.01, 150)
    output = st.output_sensitivity(trajectory, lambda q, p: q[0] * p[1])
    return trajectory, output, np.array([0.1, 0.4, 0.05]), np.array([0.02, 0.03])


def test_default_uncertainty_is_the_paper_ellipsoid_bit_for_bit(msd_run):
    trajectory, output, bounds_p, bounds_q = msd_run
    uncertainty = st.Uncertainty(bounds_p, bounds_q)
    W = np.concatenate([bounds_p, bounds_q]) ** 2
    Gamma = np.concatenate([trajectory.Pi, trajectory.Psi], axis=-1)
    assert np.array_equal(uncertainty.state_tubes(trajectory), st.tube_radius(Gamma, W))
    assert np.array_equal(uncertainty.state_tubes(trajectory, radius=st.legacy_tube_radius),
                          st.legacy_tube_radius(Gamma, W))
    assert np.array_equal(uncertainty.input_tubes(trajectory),
                          st.tube_radius(np.concatenate([trajectory.Theta, trajectory.Phi], -1), W))
    assert np.array_equal(uncertainty.without_initial_state().state_tubes(trajectory),
                          st.tube_radius(trajectory.Pi, bounds_p**2))
    d_p, d_q0 = uncertainty.sample(np.random.default_rng(3), 50)
    expected = st.sample_ellipsoid(np.random.default_rng(3), np.sqrt(W), 50)
    assert np.array_equal(np.hstack([d_p, d_q0]), expected)
    worst = np.hstack(uncertainty.worst_case(trajectory, 80, [0.0, 1.0]))
    assert np.array_equal(worst, st.linear_worst_case(Gamma[80], W, [0.0, 1.0]).delta)


@pytest.mark.parametrize("kind,make", [("box", lambda a: st.Box(a)),
                                       ("superquadric", lambda a: st.Superquadric(a, 6.0))])
def test_uncertainty_tubes_use_the_chosen_set(msd_run, kind, make):
    trajectory, output, bounds_p, bounds_q = msd_run
    uncertainty = st.Uncertainty(bounds_p, bounds_q, set=kind, p=6.0)
    a = np.concatenate([bounds_p, bounds_q])
    Gamma = np.concatenate([trajectory.Pi, trajectory.Psi], axis=-1)
    np.testing.assert_array_equal(uncertainty.state_tubes(trajectory), make(a).radius(Gamma))
    np.testing.assert_array_equal(uncertainty.state_tubes(trajectory, [[1.0, 1.0]])[:, 0],
                                  make(a).radius(Gamma, [1.0, 1.0]))
    np.testing.assert_array_equal(
        uncertainty.input_tubes(trajectory),
        make(a).radius(np.concatenate([trajectory.Theta, trajectory.Phi], axis=-1)))
    np.testing.assert_array_equal(
        uncertainty.output_tubes(output),
        make(a).radius(np.concatenate([output.Pi_y, output.Psi_y], axis=-1)))
    np.testing.assert_array_equal(uncertainty.without_initial_state().state_tubes(trajectory),
                                  make(bounds_p).radius(trajectory.Pi))
    # the box tube contains the ellipsoid's, and is at most sqrt(m) wider
    ellipsoid = st.Uncertainty(bounds_p, bounds_q).state_tubes(trajectory)
    assert np.all(uncertainty.state_tubes(trajectory) >= ellipsoid * (1 - 1e-12))
    d_p, d_q0 = uncertainty.sample(np.random.default_rng(0), 100)
    assert np.all(uncertainty.uncertainty_set.contains(np.hstack([d_p, d_q0])))
    step, direction = 90, np.array([1.0, 0.0])
    worst = np.hstack(uncertainty.worst_case(trajectory, step, direction))
    assert direction @ Gamma[step] @ worst == pytest.approx(
        uncertainty.state_tubes(trajectory)[step, 0], rel=1e-12)
    with pytest.raises(ValueError, match="radius= takes a formula"):
        uncertainty.state_tubes(trajectory, radius=st.tube_radius)


def test_mixed_sets_add_the_parameter_and_initial_state_radii(msd_run):
    trajectory, _, bounds_p, bounds_q = msd_run
    uncertainty = st.Uncertainty(bounds_p, bounds_q, set="box", initial_state_set="ellipsoid")
    expected = st.Box(bounds_p).radius(trajectory.Pi) + st.Ellipsoid(bounds_q).radius(trajectory.Psi)
    np.testing.assert_allclose(uncertainty.state_tubes(trajectory), expected, rtol=1e-14)
    np.testing.assert_array_equal(uncertainty.without_initial_state().state_tubes(trajectory),
                                  st.Box(bounds_p).radius(trajectory.Pi))
    d_p, d_q0 = uncertainty.sample(np.random.default_rng(1), 200)
    assert np.all(np.abs(d_p) <= bounds_p)
    assert np.all(np.sum((d_q0 / bounds_q) ** 2, axis=1) <= 1 + 1e-12)


def test_uncertainty_checks_the_trajectory_layout(msd_run):
    trajectory = msd_run[0]
    with pytest.raises(ValueError, match="parameter and 1 initial-state bounds"):
        st.Uncertainty([0.1, 0.2, 0.3], [0.1], set="box").state_tubes(trajectory)
