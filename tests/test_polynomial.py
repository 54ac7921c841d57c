"""PolynomialReference: boundary conditions, CasADi against numpy, derivatives, basis."""

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from sensitube.robots.tilthex.reference import rest_to_rest_basis

CASES = [  # (order, n_free)
    (7, 2), (7, 0), (9, 4), (5, 0), (8, 1),
]


def random_reference(rng, order=7, n_free=2, n=3, duration=1.7, output=None):
    start, goal = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)
    return st.PolynomialReference(start, goal, duration, order=order, n_free=n_free,
                                  coefficients=rng.uniform(-1, 1, (n, n_free)), output=output)


@pytest.mark.parametrize("order, n_free", CASES)
def test_boundary_conditions_hold_for_any_coefficients(order, n_free):
    ref = random_reference(np.random.default_rng(order + 10 * n_free), order, n_free)
    n, T = ref.n, ref.duration
    ends = ref.sample([0.0, T])
    np.testing.assert_allclose(ends[0, :n], ref.start, atol=1e-12)
    np.testing.assert_allclose(ends[1, :n], ref.goal, atol=1e-12)
    np.testing.assert_allclose(ends[:, n:], 0.0, atol=1e-10)  # velocities and accelerations


def test_before_and_after_the_motion_the_reference_holds_at_rest():
    ref = random_reference(np.random.default_rng(3))
    values = ref.sample([-1.0, -0.1, ref.duration + 0.2, ref.duration + 5.0])
    n = ref.n
    np.testing.assert_allclose(values[:2, :n], np.tile(ref.start, (2, 1)), atol=1e-12)
    np.testing.assert_allclose(values[2:, :n], np.tile(ref.goal, (2, 1)), atol=1e-12)
    np.testing.assert_allclose(values[:, n:], 0.0, atol=1e-10)


def test_free_coefficients_change_the_motion_inside():
    rng = np.random.default_rng(4)
    ref = random_reference(rng)
    straight = ref.with_coefficients(np.zeros((ref.n, ref.n_free)))
    t = np.linspace(0.1, 1.6, 9)
    assert np.abs(ref.sample(t) - straight.sample(t))[:, : ref.n].max() > 1e-2


@pytest.mark.parametrize("with_output", [False, True])
def test_casadi_evaluation_equals_numpy_sample(with_output):
    output = (lambda pos, vel, acc: ca.vertcat(ca.sin(pos), pos * vel, acc[0])) if with_output \
        else None
    ref = random_reference(np.random.default_rng(5), output=output)
    times = np.linspace(-0.3, ref.duration + 0.3, 57)
    sampled = ref.sample(times)
    t = ca.SX.sym("t")
    traced = ca.Function("r", [t], [ref(t)])
    symbolic = np.array([np.array(traced(ti)).reshape(-1) for ti in times])
    numeric = np.array([np.array(ref(float(ti))).reshape(-1) for ti in times])
    assert sampled.shape == (times.size, ref.size)
    assert ref.size == (2 * ref.n + 1 if with_output else 3 * ref.n)
    np.testing.assert_allclose(symbolic, sampled, rtol=0, atol=1e-12)
    np.testing.assert_allclose(numeric, sampled, rtol=0, atol=1e-12)


def test_output_maps_position_velocity_acceleration():
    ref = random_reference(np.random.default_rng(6), output=lambda pos, vel, acc: 2 * acc)
    mapped = ref.with_coefficients(ref.coefficients)
    t = np.linspace(0, ref.duration, 11)
    base = st.PolynomialReference(ref.start, ref.goal, ref.duration,
                                  coefficients=ref.coefficients).sample(t)
    np.testing.assert_allclose(mapped.sample(t), 2 * base[:, 2 * ref.n:], atol=1e-12)


def test_velocities_and_accelerations_are_time_derivatives():
    ref = random_reference(np.random.default_rng(7), order=9, n_free=3)
    n, h = ref.n, 1e-5
    t = np.linspace(0.05, ref.duration - 0.05, 23)
    plus, minus, centre = ref.sample(t + h), ref.sample(t - h), ref.sample(t)
    np.testing.assert_allclose((plus[:, :n] - minus[:, :n]) / (2 * h), centre[:, n:2 * n],
                               rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose((plus[:, n:2 * n] - minus[:, n:2 * n]) / (2 * h),
                               centre[:, 2 * n:], rtol=1e-7, atol=1e-5)


def test_with_coefficients_round_trip_and_flat_layout():
    rng = np.random.default_rng(8)
    ref = random_reference(rng)
    c = rng.uniform(-1, 1, (ref.n, ref.n_free))
    again = ref.with_coefficients(c)
    np.testing.assert_array_equal(again.coefficients, c)
    np.testing.assert_array_equal(again.with_coefficients(again.coefficients).coefficients, c)
    flat = ref.with_coefficients(c.reshape(-1))  # coordinate-major
    t = np.linspace(0, ref.duration, 13)
    np.testing.assert_allclose(flat.sample(t), again.sample(t), atol=0)
    assert (again.start is not None) and np.array_equal(again.goal, ref.goal)


def test_basis_is_the_tilthex_rest_to_rest_basis_and_has_unit_peaks():
    T = 2.5
    ref = st.PolynomialReference(np.zeros(1), np.ones(1), T, order=7, n_free=2)
    B = ref.basis()
    np.testing.assert_allclose(B * T ** -np.arange(8), rest_to_rest_basis(T), atol=1e-12)
    s = np.linspace(0, 1, 200001)
    wide = st.PolynomialReference(np.zeros(1), np.ones(1), 1.0, order=11, n_free=6).basis()
    for row in wide[2:]:
        assert np.abs(np.polynomial.polynomial.polyval(s, row)).max() == pytest.approx(1, abs=1e-9)
    assert np.linalg.matrix_rank(wide[2:]) == 6


def test_symbolic_coefficients_give_a_reference_differentiable_in_them():
    ref = random_reference(np.random.default_rng(9))
    c = ca.SX.sym("c", ref.n * ref.n_free)
    t = 0.6
    expression = ref.with_coefficients(c)(t)
    jacobian = np.array(ca.Function("J", [c], [ca.jacobian(expression, c)])(np.zeros(c.numel())))
    h, j = 1e-6, 4
    e = np.zeros(c.numel())
    e[j] = h
    fd = (ref.with_coefficients(e).sample([t]) - ref.with_coefficients(-e).sample([t]))[0] / (2 * h)
    np.testing.assert_allclose(jacobian[:, j], fd, atol=1e-7)


@pytest.mark.parametrize("kwargs, error, name", [
    (dict(n_free=3), ValueError, "n_free"),
    (dict(order=4, n_free=0), ValueError, "order"),
    (dict(duration=0.0), ValueError, "duration"),
    (dict(goal=[1.0]), ValueError, "goal"),
    (dict(start=[0.0, np.nan]), ValueError, "start"),
    (dict(coefficients=np.zeros((2, 3))), ValueError, "coefficients"),
    (dict(output=3), TypeError, "output"),
    (dict(output=lambda pos: pos), TypeError, "output"),
])
def test_bad_arguments_are_named(kwargs, error, name):
    arguments = dict(start=[0.0, 0.0], goal=[1.0, 2.0], duration=1.0, order=7, n_free=2)
    arguments.update(kwargs)
    with pytest.raises(error, match=name):
        st.PolynomialReference(**arguments)
