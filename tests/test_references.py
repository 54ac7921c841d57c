"""Tests of the polynomial full-pose references (paper Sect. VI)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from sensitube.robots.tilthex.reference import (
    REFERENCE_NAMES,
    REFERENCE_SIZE,
    REFERENCE_SLICES,
    PoseReference,
    rest_to_rest,
    rest_to_rest_basis,
    rotation_to_rpy,
    rpy_to_rotation,
)

finite = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)
poses = arrays(np.float64, 6, elements=finite)
frees = arrays(np.float64, (6, 2), elements=st.floats(-0.5, 0.5))
durations = st.floats(0.5, 10.0)
fractions = st.floats(0.02, 0.98)


def scale(*values) -> float:
    return 1.0 + max(np.abs(v).max() for v in values)


def test_layout():
    assert REFERENCE_SIZE == 18 == len(REFERENCE_NAMES)
    covered = sorted(i for s in REFERENCE_SLICES.values() for i in range(18)[s])
    assert covered == list(range(18))


@settings(max_examples=40, deadline=None)
@given(start=poses, goal=poses, free=frees, duration=durations)
def test_rest_to_rest_meets_boundary_conditions(start, goal, free, duration):
    ref = rest_to_rest(start, goal, duration, free)
    tol = 1e-9 * scale(start, goal, free)
    np.testing.assert_allclose(ref.derivative(0.0, 0), start, atol=tol)
    np.testing.assert_allclose(ref.derivative(duration, 0), goal, atol=tol)
    for order in (1, 2):
        np.testing.assert_allclose(ref.derivative(0.0, order), 0.0, atol=tol)
        np.testing.assert_allclose(ref.derivative(duration, order), 0.0, atol=tol)
    for t in (0.0, duration):
        r = ref(t)
        for block in ("velocity", "acceleration", "angular_velocity", "angular_acceleration"):
            np.testing.assert_allclose(r[REFERENCE_SLICES[block]], 0.0, atol=tol)
    np.testing.assert_allclose(ref(0.0)[0:3], start[0:3], atol=tol)
    np.testing.assert_allclose(ref(duration)[9:12], goal[3:6], atol=tol)


@settings(max_examples=30, deadline=None)
@given(start=poses, goal=poses, duration=durations, s=fractions)
def test_zero_free_is_the_minimum_jerk_line(start, goal, duration, s):
    ref = rest_to_rest(start, goal, duration)
    sigma = 10 * s**3 - 15 * s**4 + 6 * s**5
    np.testing.assert_allclose(ref.derivative(s * duration, 0), start + (goal - start) * sigma,
                               atol=1e-9 * scale(start, goal))
    np.testing.assert_allclose(ref.coefficients[:, 6:], 0.0, atol=1e-12 * scale(start, goal))


def test_free_directions_are_scaled_and_orthogonal():
    T = 2.5
    B = rest_to_rest_basis(T)
    s = np.linspace(0.0, 1.0, 20001)
    b1, b2 = (np.polyval(B[k][::-1], s * T) for k in (2, 3))
    assert np.abs(b1).max() == pytest.approx(1.0, abs=1e-9)
    assert np.polyval(B[2][::-1], T / 2) == pytest.approx(1.0)
    assert np.abs(b2).max() == pytest.approx(1.0, abs=1e-6)
    assert abs(np.trapezoid(b1 * b2, s)) < 1e-12
    np.testing.assert_allclose(B[0] + B[1], np.eye(8)[0])  # start + goal rows sum to 1


@settings(max_examples=20, deadline=None)
@given(start=poses, goal=poses, free=frees, other=frees)
def test_coefficients_are_affine_in_free(start, goal, free, other):
    T = 3.0
    a = rest_to_rest(start, goal, T, free).coefficients
    b = rest_to_rest(start, goal, T, other).coefficients
    c = rest_to_rest(start, goal, T, free + other).coefficients
    z = rest_to_rest(start, goal, T).coefficients
    np.testing.assert_allclose(c - z, (a - z) + (b - z), atol=1e-10 * np.abs(c).max() + 1e-12)


def central_difference(function, t, h):
    return (np.asarray(function(t + h)) - np.asarray(function(t - h))) / (2 * h)


@settings(max_examples=25, deadline=None)
@given(start=poses, goal=poses, free=frees, s=fractions)
def test_analytic_derivatives_match_finite_differences(start, goal, free, s):
    T = 3.0
    ref = rest_to_rest(start, goal, T, free)
    t, h = s * T, 1e-5
    r = ref(t)
    tol = 1e-6 * scale(r)
    np.testing.assert_allclose(r[3:6], central_difference(ref.position, t, h), atol=tol)
    np.testing.assert_allclose(r[6:9], central_difference(ref.velocity, t, h), atol=tol)
    np.testing.assert_allclose(r[15:18], central_difference(ref.angular_velocity, t, h), atol=tol)
    rpy_rate = central_difference(ref.rpy, t, h)
    np.testing.assert_allclose(ref.derivative(t, 1)[3:6], rpy_rate, atol=tol)


@settings(max_examples=25, deadline=None)
@given(start=poses, goal=poses, free=frees, s=fractions)
def test_angular_velocity_matches_rotation_finite_differences(start, goal, free, s):
    T = 3.0
    ref = rest_to_rest(start, goal, T, free)
    t, h = s * T, 1e-5
    R = ref.rotation(t)
    R_dot = central_difference(ref.rotation, t, h)
    omega_hat = R.T @ R_dot  # [omega]_x in the body frame
    np.testing.assert_allclose(omega_hat, -omega_hat.T, atol=1e-6 * scale(omega_hat))
    omega = np.array([omega_hat[2, 1], omega_hat[0, 2], omega_hat[1, 0]])
    np.testing.assert_allclose(ref.angular_velocity(t), omega, atol=1e-6 * scale(omega))


def test_symbolic_time_and_numeric_time_agree():
    ref = rest_to_rest([0, 0, 1, 0, 0, 0], [1, -1, 2, 0.1, -0.2, 1.0], 3.0,
                       np.full((6, 2), 0.1))
    t = ca.SX.sym("t")
    expression = ref(t)
    assert isinstance(expression, ca.SX) and expression.shape == (REFERENCE_SIZE, 1)
    function = ca.Function("r", [t], [expression])
    for time in (-1.0, 0.0, 0.7, 2.9, 3.0, 4.0):
        np.testing.assert_allclose(np.array(function(time)).ravel(), ref(time), atol=1e-12)
    samples = ref(np.array([0.0, 1.0, 2.0]))
    assert samples.shape == (3, REFERENCE_SIZE)
    np.testing.assert_allclose(samples[1], ref(1.0))


def test_symbolic_free_parameters_give_a_differentiable_reference():
    start, goal = np.array([0, 0, 1, 0, 0, 0.0]), np.array([1, 2, 1.5, 0.1, 0.0, -0.5])
    free = ca.MX.sym("free", 6, 2)
    ref = rest_to_rest(start, goal, 3.0, free)
    assert ref.is_symbolic
    r = ref(1.2)
    assert isinstance(r, ca.MX) and r.shape == (REFERENCE_SIZE, 1)
    function = ca.Function("r", [free], [r, ca.jacobian(r, free)])
    value = np.random.default_rng(0).uniform(-0.3, 0.3, (6, 2))
    r_value, jacobian = function(value)
    np.testing.assert_allclose(np.array(r_value).ravel(),
                               rest_to_rest(start, goal, 3.0, value)(1.2), atol=1e-12)
    assert np.array(jacobian).shape == (REFERENCE_SIZE, 12)
    assert np.abs(np.array(jacobian)[0:3]).max() > 0.1
    # symbolic start and goal work too
    sym_start = ca.SX.sym("start", 6)
    expression = rest_to_rest(sym_start, goal, 3.0)(ca.SX.sym("t"))
    assert expression.shape == (REFERENCE_SIZE, 1)


def test_reference_is_held_outside_the_horizon():
    coefficients = np.zeros((6, 8))
    coefficients[:, 1] = 1.0  # a ramp that is still moving at T
    ref = PoseReference(coefficients, 2.0)
    after = ref(5.0)
    np.testing.assert_allclose(after[0:3], 2.0)
    np.testing.assert_allclose(after[3:9], 0.0)
    np.testing.assert_allclose(after[12:18], 0.0)
    before = ref(-1.0)
    np.testing.assert_allclose(before[0:3], 0.0)
    np.testing.assert_allclose(before[3:6], 0.0)
    np.testing.assert_allclose(ref(1.0)[3:6], 1.0)


@settings(max_examples=40, deadline=None)
@given(roll=st.floats(-3.1, 3.1), pitch=st.floats(-1.5, 1.5), yaw=st.floats(-3.1, 3.1))
def test_rpy_rotation_round_trip(roll, pitch, yaw):
    R = rpy_to_rotation([roll, pitch, yaw])
    np.testing.assert_allclose(R, Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix(),
                               atol=1e-14)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(rotation_to_rpy(R), [roll, pitch, yaw], atol=1e-9)
    symbolic = rpy_to_rotation(ca.SX.sym("rpy", 3))
    assert isinstance(symbolic, ca.SX) and symbolic.shape == (3, 3)


def test_invalid_arguments_are_named():
    with pytest.raises(ValueError, match="start"):
        rest_to_rest([0, 0, 0], np.zeros(6), 1.0)
    with pytest.raises(ValueError, match="free"):
        rest_to_rest(np.zeros(6), np.zeros(6), 1.0, np.zeros((6, 3)))
    with pytest.raises(ValueError, match="duration"):
        rest_to_rest(np.zeros(6), np.zeros(6), 0.0)
    with pytest.raises(ValueError, match="coefficients"):
        PoseReference(np.zeros((6, 7)), 1.0)
    with pytest.raises(ValueError, match="rpy"):
        rpy_to_rotation([0.0, 1.0])


def test_vectorised_samples_equal_the_traced_reference():
    """reference_stages through PoseReference.sample equals tracing r(t) with CasADi."""
    from sensitube.robots.tilthex import model as tilthex

    reference = rest_to_rest([0.0, 0.0, 1.0, 0.1, -0.05, 0.2], [1.0, -2.0, 2.0, -0.1, 0.05, -0.7],
                             2.0, free=np.arange(12.0).reshape(6, 2) / 40)
    system = tilthex.make_system()
    fast = system.reference_stages(reference, 0.01, 250)      # beyond T: the hold is covered
    traced = system.reference_stages(lambda t: reference(t), 0.01, 250)
    np.testing.assert_allclose(fast, traced, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="times must be a 1-D array"):
        reference.sample(np.zeros((2, 2)))
