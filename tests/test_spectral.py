"""The C bound on spectral radii (``_engine.spectral``) against LAPACK's eigenvalues, and
the sets' packed second-order radius against their unpacked one."""

import numpy as np
import pytest

import sensitube as st
from sensitube._engine.kernels import pool
from sensitube._engine.pairs import pair_layout, unpack_pairs
from sensitube._engine.spectral import RELATIVE_TOLERANCE, symmetric_bounds


def _symmetric(rng, shape, n):
    A = rng.normal(size=shape + (n, n))
    return A + np.swapaxes(A, -1, -2)


def _packed(A):
    a, b = pair_layout(A.shape[-1])
    return np.ascontiguousarray(A[..., a, b])


def _exact(A):
    if A.shape[-1] == 0:
        return np.zeros(A.shape[:-2])
    return np.abs(np.linalg.eigvalsh(A)).max(axis=-1)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 7, 25, 30])
def test_the_bound_is_the_spectral_radius_from_above(n):
    rng = np.random.default_rng(n)
    A = _symmetric(rng, (13, 3), n)  # 39 matrices: not a whole number of lane groups
    rho, entrywise = symmetric_bounds(_packed(A), n)
    exact = _exact(A)
    assert np.all(rho >= exact)
    assert np.all(rho <= exact * (1 + RELATIVE_TOLERANCE) + 1e-300)
    np.testing.assert_allclose(entrywise, np.abs(A).sum(axis=(-2, -1)), rtol=1e-13)
    # ... and to about the rounding of the reduction wherever the extreme eigenvalue is
    # simple (random matrices): Newton after the bisection, certified by a count
    np.testing.assert_allclose(rho, exact, rtol=1e-12)


def test_scales_rows_and_awkward_spectra():
    rng = np.random.default_rng(1)
    n = 6
    A = _symmetric(rng, (5, 4), n)
    A[0, 0] = 0.0                                   # the zero matrix
    A[0, 1] = np.eye(n)                             # a six-fold eigenvalue
    A[0, 2] = -np.outer(np.arange(n), np.arange(n)) * 1e150   # rank one, huge
    A[0, 3] = np.diag([3.0, -3.0, 1.0, 0.0, 2.0, -1.0]) * 1e-150  # a tie of +-rho, tiny
    scales = np.array([0.5, 2.0, 0.0, 1.0, 3.0, 0.1])  # one zero scale
    rho, entrywise = symmetric_bounds(_packed(A), n, rows=3, scales=scales)
    S = np.diag(scales)
    B = (S @ A @ S)[:, :3]
    assert rho.shape == entrywise.shape == (5, 3)
    exact = _exact(B)
    assert np.all(rho >= exact)
    assert np.all(rho <= exact * (1 + RELATIVE_TOLERANCE))
    assert rho[0, 0] == 0.0 and entrywise[0, 0] == 0.0
    np.testing.assert_allclose(entrywise, np.abs(B).sum(axis=(-2, -1)), rtol=1e-13)


def test_threads_give_the_same_bits():
    rng = np.random.default_rng(2)
    packed = _packed(_symmetric(rng, (41, 3), 9))
    one = symmetric_bounds(packed, 9)
    two = symmetric_bounds(packed, 9, submit=pool().submit, parts=2)
    assert all(np.array_equal(a, b) for a, b in zip(one, two))


def test_bad_input_is_refused():
    packed = _packed(_symmetric(np.random.default_rng(3), (2, 2), 4))
    with pytest.raises(ValueError, match="entries in its last axis"):
        symmetric_bounds(packed[..., :-1], 4)
    packed[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        symmetric_bounds(packed, 4)


@pytest.mark.parametrize("kind", ["ellipsoid", "box", "superquadric", "product"])
def test_packed_second_order_radius_is_the_unpacked_one(kind):
    rng = np.random.default_rng(4)
    a = np.array([0.3, 0.0, 1.2, 0.7, 0.2])
    sets = {"ellipsoid": st.Ellipsoid(a), "box": st.Box(a), "superquadric": st.Superquadric(a, 4.0),
            "product": st.ProductSet(st.Box(a[:2]), st.Ellipsoid(a[2:]))}
    uncertainty_set = sets[kind]
    H = _symmetric(rng, (11, 4), a.size)
    packed = _packed(H)
    np.testing.assert_array_equal(unpack_pairs(packed, a.size), H)
    unpacked = uncertainty_set.second_order_radius(H[:, :3])
    got = uncertainty_set.packed_second_order_radius(packed, rows=3)
    assert got.shape == (11, 3)
    assert np.all(got >= unpacked * (1 - 1e-12))
    assert np.all(got <= unpacked * (1 + RELATIVE_TOLERANCE))
