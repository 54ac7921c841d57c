"""Second-order bounds of the uncertainty sets: ``second_order_radius``, ``quadratic_bound``
and ``euclidean_extent`` against brute-force maximisation over the sets."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from scipy.optimize import minimize

import sensitube as st


def symmetric(rng, shape):
    """Random symmetric matrices ``shape + (m, m)`` with ``m = shape[-1]`` repeated."""
    H = rng.standard_normal(shape)
    return 0.5 * (H + np.swapaxes(H, -1, -2))


def make_sets(a):
    """The set kinds under test over semi-axes ``a`` (m = 5)."""
    return {
        "ellipsoid": st.Ellipsoid(a),
        "box": st.Box(a),
        "superquadric": st.Superquadric(a, 4.0),
        "box x ellipsoid": st.ProductSet(st.Box(a[:2]), st.Ellipsoid(a[2:])),
        "ellipsoid x superquadric": st.ProductSet(st.Ellipsoid(a[:3]), st.Superquadric(a[3:], 4.0)),
    }


KINDS = list(make_sets(np.ones(5)))


def leaves(uncertainty_set, start=0):
    """The non-product sets of ``uncertainty_set`` with their column blocks."""
    if isinstance(uncertainty_set, st.ProductSet):
        found = []
        for part in uncertainty_set.parts:
            found += leaves(part, start)
            start += part.size
        return found
    return [(uncertainty_set, slice(start, start + uncertainty_set.size))]


def half_quadratic(delta, Hn):
    """``½ δᵀ H_n δ`` for ``delta (..., m)``, straight from the definition."""
    return 0.5 * np.einsum("...i,ij,...j->...", delta, Hn, delta)


def brute_force(uncertainty_set, Hn, rng, count=3000, starts=3):
    """``max ½|δᵀ H_n δ|`` over the set: samples, vertices of the box blocks, and SLSQP
    from the best of them on each sign of the quadratic form."""
    a = uncertainty_set.semi_axes
    m = a.size
    candidates = [uncertainty_set.sample(rng, count)]
    for leaf, block in leaves(uncertainty_set):
        if isinstance(leaf, st.Box):  # all vertices of the box block, the rest sampled
            vertices = np.array(list(itertools.product((-1.0, 1.0), repeat=leaf.size)))
            cornered = uncertainty_set.sample(rng, len(vertices))
            cornered[:, block] = vertices * leaf.semi_axes
            candidates.append(cornered)
    candidates = np.concatenate(candidates)
    assert np.all(uncertainty_set.contains(candidates))
    values = half_quadratic(candidates, Hn)
    best = np.abs(values).max()

    active = a > 0
    d = int(active.sum())

    def to_delta(x):
        delta = np.zeros(m)
        delta[active] = a[active] * x
        return delta

    constraints = []
    for leaf, block in leaves(uncertainty_set):
        if not isinstance(leaf, st.Box):  # the box blocks are in the bounds below
            constraints.append({"type": "ineq", "fun": lambda x, leaf=leaf, block=block:
                                1.0 - leaf.norm(to_delta(x)[block]) ** 2})
    for sign in (1.0, -1.0):
        for index in np.argsort(-sign * values)[:starts]:
            x0 = candidates[index][active] / a[active]
            result = minimize(
                lambda x: -sign * half_quadratic(to_delta(x), Hn),
                x0,
                jac=lambda x: -sign * (Hn @ to_delta(x))[active] * a[active],
                method="SLSQP", bounds=[(-1.0, 1.0)] * d, constraints=constraints,
                options={"ftol": 1e-15, "maxiter": 500})
            delta = to_delta(np.clip(result.x, -1.0, 1.0))
            gauge = uncertainty_set.norm(delta)
            if gauge > 1.0:  # the gauge is homogeneous: scale back into the set
                delta = delta / gauge
            assert uncertainty_set.contains(delta, tolerance=1e-12)
            best = max(best, abs(half_quadratic(delta, Hn)))
    return best


# ---------------------------------------------------------------------- against brute force
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_second_order_radius_bounds_the_brute_force_maximum(kind, seed):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.2, 2.0, 5)
    uncertainty_set = make_sets(a)[kind]
    rows = 3
    H = symmetric(rng, (rows, 5, 5))
    bounds = uncertainty_set.second_order_radius(H)
    assert bounds.shape == (rows,)
    # the unit balls all contain the Euclidean unit ball, so the maximum is at least
    # ½ ρ(D H_i D); every bound is at most ½ e² ρ (e = euclidean_extent) or, for the
    # product, ½ (Σ_b e_b)² ρ: a ceiling that catches a bound far too loose
    if isinstance(uncertainty_set, st.ProductSet):
        ceiling = sum(part.euclidean_extent for part in uncertainty_set.parts) ** 2
    else:
        ceiling = uncertainty_set.euclidean_extent ** 2
    for i in range(rows):
        brute = brute_force(uncertainty_set, H[i], rng)
        assert bounds[i] >= brute * (1 - 1e-9), (kind, i)
        assert bounds[i] <= ceiling * brute * (1 + 1e-9), (kind, i)
        if kind == "ellipsoid":  # exact
            assert bounds[i] == pytest.approx(brute, rel=1e-6)
    direction = rng.standard_normal(rows)
    Hn = np.einsum("i,ijk->jk", direction, H)
    assert uncertainty_set.second_order_radius(H, direction) >= (
        brute_force(uncertainty_set, Hn, rng) * (1 - 1e-9))


@settings(max_examples=40, deadline=None)
@given(hs.integers(1, 4), hs.integers(0, 2**32 - 1), hs.sampled_from([2.0, 3.0, 4.0, 10.0]))
def test_no_sample_exceeds_the_bound(m, seed, p):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.0, 2.0, m) * (rng.uniform(size=m) > 0.2)  # some zero semi-axes
    H = symmetric(rng, (2, m, m)) * 10.0 ** rng.uniform(-3, 3)
    for uncertainty_set in (st.Ellipsoid(a), st.Box(a), st.Superquadric(a, p)):
        samples = uncertainty_set.sample(rng, 500)
        worst = np.abs(np.einsum("bi,rij,bj->br", samples, H, samples)).max(axis=0) / 2
        assert np.all(uncertainty_set.second_order_radius(H) >= worst * (1 - 1e-12))


def test_box_bound_is_exact_for_a_rank_one_hessian():
    """A = D s sᵀ D: the entrywise sum (Σ a_j |s_j|)² is attained at the vertex a ⊙ sign(s)
    (the spectral bound m ||D s||² is larger unless |a ⊙ s| is constant)."""
    rng = np.random.default_rng(3)
    for m in (2, 3, 5):
        a = rng.uniform(0.2, 2.0, m)
        s = rng.standard_normal(m)
        H = np.outer(s, s)[None]
        box = st.Box(a)
        expected = 0.5 * (a * np.abs(s)).sum() ** 2
        assert box.second_order_radius(H)[0] == pytest.approx(expected, rel=1e-12)
        vertices = np.array(list(itertools.product((-1.0, 1.0), repeat=m))) * a
        brute = np.abs(half_quadratic(vertices, H[0])).max()
        assert box.second_order_radius(H)[0] == pytest.approx(brute, rel=1e-12)
        assert box.second_order_radius(H)[0] < 0.5 * m * np.sum((a * s) ** 2)  # min picked


def test_the_spectral_bound_wins_for_a_dense_indefinite_hessian_and_counts_active_axes():
    """A Hadamard matrix (ρ = 2, Σ|A| = 16, m = 4 active axes): the spectral term binds,
    m ρ = 8 for the box and m^(1/2) ρ = 4 for p = 4, also with a fifth, zero, semi-axis
    (a bound using all 5 axes would give 10 and 2 sqrt(5))."""
    hadamard = np.array([[1, 1, 1, 1], [1, -1, 1, -1], [1, 1, -1, -1], [1, -1, -1, 1]], float)
    padded = np.zeros((5, 5))
    padded[:4, :4] = hadamard
    for a, A in ((np.ones(4), hadamard), (np.array([1.0, 1.0, 1.0, 1.0, 0.0]), padded)):
        assert st.Box(a).quadratic_bound(A) == pytest.approx(8.0, rel=1e-12)
        assert st.Superquadric(a, 4.0).quadratic_bound(A) == pytest.approx(4.0, rel=1e-12)
        assert st.Ellipsoid(a).quadratic_bound(A) == pytest.approx(2.0, rel=1e-12)
        vertices = np.array(list(itertools.product((-1.0, 1.0), repeat=a.size))) * a
        assert np.abs(np.einsum("bi,ij,bj->b", vertices, A, vertices)).max() <= 8.0
    assert st.Box(np.ones(4)).quadratic_bound(np.eye(4)) == pytest.approx(4.0, rel=1e-12)


def test_superquadric_with_p_2_is_the_ellipsoid_and_grows_to_the_box():
    rng = np.random.default_rng(4)
    a = rng.uniform(0.2, 2.0, 5)
    H = symmetric(rng, (6, 3, 5, 5))
    ellipsoid = st.Ellipsoid(a).second_order_radius(H)
    np.testing.assert_allclose(st.Superquadric(a, 2.0).second_order_radius(H), ellipsoid,
                               rtol=1e-12)
    previous = ellipsoid
    for p in (3.0, 4.0, 8.0, 64.0):
        bound = st.Superquadric(a, p).second_order_radius(H)
        assert np.all(bound >= previous * (1 - 1e-12))
        previous = bound
    assert np.all(previous <= st.Box(a).second_order_radius(H) * (1 + 1e-12))


def test_product_of_ellipsoids_is_exact_for_block_diagonal_psd_hessians():
    """Block-diagonal PSD A: max over the product of σ₁ᵀA₁σ₁ + σ₂ᵀA₂σ₂ is ρ(A₁) + ρ(A₂),
    and the coupling term must vanish (its blocks are zero)."""
    rng = np.random.default_rng(5)
    B1, B2 = rng.standard_normal((2, 2)), rng.standard_normal((3, 3))
    A = np.zeros((5, 5))
    A[:2, :2], A[2:, 2:] = B1 @ B1.T, B2 @ B2.T
    product = st.ProductSet(st.Ellipsoid(np.ones(2)), st.Ellipsoid(np.ones(3)))
    expected = np.linalg.eigvalsh(A[:2, :2]).max() + np.linalg.eigvalsh(A[2:, 2:]).max()
    assert product.quadratic_bound(A) == pytest.approx(expected, rel=1e-12)
    # with coupling, the bound adds 2 min(||A_12||_2 e_1 e_2, Σ|A_12|), e = 1 here
    A[:2, 2:] = rng.standard_normal((2, 3))
    A[2:, :2] = A[:2, 2:].T
    coupling = min(np.linalg.norm(A[:2, 2:], 2), np.abs(A[:2, 2:]).sum())
    assert product.quadratic_bound(A) == pytest.approx(expected + 2 * coupling, rel=1e-12)
    assert product.quadratic_bound(A) >= brute_force(product, A, rng) * (1 - 1e-9)


# ---------------------------------------------------------------------- euclidean extent
def test_euclidean_extent_is_the_longest_vector_in_the_unit_ball():
    a = np.array([1.0, 0.0, 2.0, 0.5, 3.0])  # 4 active axes
    assert st.Ellipsoid(a).euclidean_extent == 1.0
    assert st.Box(a).euclidean_extent == pytest.approx(2.0)
    assert st.Superquadric(a, 4.0).euclidean_extent == pytest.approx(4 ** 0.25)
    assert st.Superquadric(a, 2.0).euclidean_extent == pytest.approx(1.0)
    product = st.ProductSet(st.Box(a[:3]), st.Superquadric(a[3:], 6.0))
    assert product.euclidean_extent == pytest.approx(np.sqrt(2 + 2 ** (1 - 2 / 6)))
    for empty in (st.Ellipsoid(np.zeros(3)), st.Box(np.zeros(3)), st.Superquadric(np.zeros(3), 2.0)):
        assert empty.euclidean_extent == 0.0
    # attained (σ_j = ±m^{-1/p}) and never exceeded by samples
    rng = np.random.default_rng(6)
    for uncertainty_set in (st.Ellipsoid(a), st.Box(a), st.Superquadric(a, 4.0), product):
        sigma = uncertainty_set.normalised(uncertainty_set.sample(rng, 2000))
        assert np.linalg.norm(sigma, axis=1).max() <= uncertainty_set.euclidean_extent + 1e-12
    corner = (a > 0) * 4 ** (-1 / 4)
    assert st.Superquadric(a, 4.0).norm(corner * a) == pytest.approx(1.0)
    assert np.linalg.norm(corner) == pytest.approx(st.Superquadric(a, 4.0).euclidean_extent)


# ---------------------------------------------------------------------- directions and shapes
@pytest.mark.parametrize("kind", KINDS)
def test_directions_agree_with_the_hessian_combined_by_hand(kind):
    rng = np.random.default_rng(7)
    uncertainty_set = make_sets(rng.uniform(0.2, 2.0, 5))[kind]
    rows = 4
    H = symmetric(rng, (rows, 5, 5))
    per_row = uncertainty_set.second_order_radius(H)
    for i in range(rows):  # n = None is n = e_i row by row
        assert uncertainty_set.second_order_radius(H, np.eye(rows)[i]) == pytest.approx(
            per_row[i], rel=1e-12)
        assert uncertainty_set.second_order_radius(H[i:i + 1])[0] == pytest.approx(
            per_row[i], rel=1e-12)
    directions = rng.standard_normal((3, rows))
    stacked = uncertainty_set.second_order_radius(H, directions)
    assert stacked.shape == (3,)
    for k, n in enumerate(directions):
        Hn = sum(n[i] * H[i] for i in range(rows))
        by_hand = uncertainty_set.second_order_radius(Hn[None])[0]
        assert uncertainty_set.second_order_radius(H, n) == pytest.approx(by_hand, rel=1e-12)
        assert stacked[k] == pytest.approx(by_hand, rel=1e-12)
        # and through quadratic_bound in normalised coordinates, D H_n D
        D = np.diag(uncertainty_set.semi_axes)
        assert 0.5 * uncertainty_set.quadratic_bound(D @ Hn @ D) == pytest.approx(by_hand,
                                                                                  rel=1e-12)
    # a linear direction scales the bound linearly, |t|: β(t n) = |t| β(n)
    assert uncertainty_set.second_order_radius(H, -3.0 * directions[0]) == pytest.approx(
        3.0 * stacked[0], rel=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_leading_axes_broadcast_like_a_loop(kind):
    rng = np.random.default_rng(8)
    uncertainty_set = make_sets(rng.uniform(0.2, 2.0, 5))[kind]
    T, rows = 7, 3
    H = symmetric(rng, (T, rows, 5, 5))
    directions = rng.standard_normal((2, rows))
    batched = uncertainty_set.second_order_radius(H)
    along = uncertainty_set.second_order_radius(H, directions)
    single = uncertainty_set.second_order_radius(H, directions[1])
    assert batched.shape == (T, rows) and along.shape == (T, 2) and single.shape == (T,)
    for t in range(T):
        np.testing.assert_allclose(batched[t], uncertainty_set.second_order_radius(H[t]),
                                   rtol=1e-12)
        np.testing.assert_allclose(along[t], uncertainty_set.second_order_radius(H[t], directions),
                                   rtol=1e-12)
        assert single[t] == pytest.approx(along[t, 1], rel=1e-12)
    deeper = uncertainty_set.second_order_radius(H.reshape(T, 1, rows, 5, 5), directions)
    assert deeper.shape == (T, 1, 2)
    np.testing.assert_allclose(deeper[:, 0], along, rtol=1e-12)
    quadratic = uncertainty_set.quadratic_bound(H)  # (T, rows, m, m) -> (T, rows)
    assert quadratic.shape == (T, rows)
    assert quadratic[4, 2] == pytest.approx(uncertainty_set.quadratic_bound(H[4, 2]), rel=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_a_nonsymmetric_hessian_counts_through_its_symmetric_part(kind):
    rng = np.random.default_rng(9)
    uncertainty_set = make_sets(rng.uniform(0.2, 2.0, 5))[kind]
    H = rng.standard_normal((2, 5, 5))
    np.testing.assert_allclose(uncertainty_set.second_order_radius(H),
                               uncertainty_set.second_order_radius(0.5 * (H + H.swapaxes(1, 2))),
                               rtol=1e-12)


# ---------------------------------------------------------------------- semi-axes
@pytest.mark.parametrize("kind", KINDS)
def test_a_zero_semi_axis_ignores_its_hessian_entries(kind):
    rng = np.random.default_rng(10)
    a = rng.uniform(0.2, 2.0, 5)
    a[1] = 0.0  # in the first block of each product
    a[4] = 0.0  # in the last block
    uncertainty_set = make_sets(a)[kind]
    H = symmetric(rng, (3, 5, 5))
    wild = H.copy()
    for j in (1, 4):
        noise = 1e6 * rng.standard_normal((3, 5))
        wild[:, j, :], wild[:, :, j] = noise, noise
    bound = uncertainty_set.second_order_radius(H)
    np.testing.assert_array_equal(uncertainty_set.second_order_radius(wild), bound)
    # the same as the set without those quantities (for the box: m counts active axes)
    keep = a > 0
    reduced = {
        "ellipsoid": lambda b: st.Ellipsoid(b),
        "box": lambda b: st.Box(b),
        "superquadric": lambda b: st.Superquadric(b, 4.0),
        "box x ellipsoid": lambda b: st.ProductSet(st.Box(b[:1]), st.Ellipsoid(b[1:])),
        "ellipsoid x superquadric": lambda b: st.ProductSet(st.Ellipsoid(b[:2]),
                                                            st.Superquadric(b[2:], 4.0)),
    }[kind](a[keep])
    np.testing.assert_allclose(bound, reduced.second_order_radius(H[:, keep][:, :, keep]),
                               rtol=1e-12)
    assert uncertainty_set.euclidean_extent == pytest.approx(reduced.euclidean_extent)
    # quadratic_bound (normalised coordinates) ignores them too
    A = symmetric(rng, (5, 5))
    wild_A = A.copy()
    wild_A[1, :], wild_A[:, 1] = 1e6, 1e6
    assert uncertainty_set.quadratic_bound(wild_A) == uncertainty_set.quadratic_bound(
        np.where(np.outer(keep, keep), A, 0.0))


def test_all_zero_semi_axes_give_zero():
    H = symmetric(np.random.default_rng(11), (2, 3, 3))
    for uncertainty_set in (st.Ellipsoid(np.zeros(3)), st.Box(np.zeros(3)),
                            st.Superquadric(np.zeros(3), 4.0),
                            st.ProductSet(st.Box(np.zeros(1)), st.Ellipsoid(np.zeros(2)))):
        np.testing.assert_array_equal(uncertainty_set.second_order_radius(H), np.zeros(2))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("scale", [1e-3, 0.5, 7.0])
def test_scaling_the_semi_axes_scales_the_bound_quadratically(kind, scale):
    rng = np.random.default_rng(12)
    a = rng.uniform(0.2, 2.0, 5)
    H = symmetric(rng, (4, 3, 5, 5))
    base = make_sets(a)[kind].second_order_radius(H)
    np.testing.assert_allclose(make_sets(scale * a)[kind].second_order_radius(H),
                               scale**2 * base, rtol=1e-12)
    # and the Hessian linearly
    np.testing.assert_allclose(make_sets(a)[kind].second_order_radius(scale * H),
                               scale * base, rtol=1e-12)


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kind", KINDS)
def test_bad_hessians_and_directions_raise_naming_the_argument(kind):
    uncertainty_set = make_sets(np.ones(5))[kind]
    good = np.zeros((3, 5, 5))
    for shape in [(5, 5), (5,), (3, 5, 4), (3, 4, 5), (3, 4, 4), (2, 3, 6, 6)]:
        with pytest.raises(ValueError, match=r"H must have shape \(\.\.\., rows, 5, 5\)"):
            uncertainty_set.second_order_radius(np.zeros(shape))
    for bad in (np.nan, np.inf, -np.inf):
        H = good.copy()
        H[1, 2, 3] = bad
        with pytest.raises(ValueError, match="H must be finite"):
            uncertainty_set.second_order_radius(H)
    for n in (np.ones(4), np.ones(2), np.ones((2, 4)), np.ones((2, 2, 3)), 1.0):
        with pytest.raises(ValueError, match=r"n must have shape \(3,\) or \(k, 3\)"):
            uncertainty_set.second_order_radius(good, n)
    with pytest.raises(ValueError, match="n must be finite"):
        uncertainty_set.second_order_radius(good, [1.0, np.nan, 0.0])
    with pytest.raises(TypeError, match="H must be numeric"):
        uncertainty_set.second_order_radius("hessian")
    for shape in [(5,), (4, 4), (3, 5, 4)]:
        with pytest.raises(ValueError, match=r"A must have shape \(\.\.\., 5, 5\)"):
            uncertainty_set.quadratic_bound(np.zeros(shape))
    with pytest.raises(ValueError, match="A must be finite"):
        uncertainty_set.quadratic_bound(np.full((5, 5), np.nan))


def test_large_batches_are_fast():
    """The tube pipeline calls this on (steps, rows, m, m) stacks: no Python loop per step."""
    import time
    rng = np.random.default_rng(13)
    a = rng.uniform(0.1, 1.0, 25)
    H = symmetric(rng, (301, 18, 25, 25))
    for uncertainty_set in (st.Ellipsoid(a), st.Box(a), st.Superquadric(a, 4.0),
                            st.ProductSet(st.Box(a[:12]), st.Ellipsoid(a[12:]))):
        start = time.perf_counter()
        bound = uncertainty_set.second_order_radius(H)
        assert bound.shape == (301, 18) and np.all(np.isfinite(bound))
        assert time.perf_counter() - start < 3.0
