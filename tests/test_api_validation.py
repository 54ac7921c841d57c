"""Bad arguments to the public API are a ValueError or TypeError that names the
argument, never a NaN, an inf, an IndexError or a CasADi assertion."""

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from conftest import DT, msd_control, msd_dynamics, msd_integrator, sine_reference
from sensitube.core.sampling import linear_worst_case

G = np.array([[1.0, 0.5, 0.0], [0.0, 2.0, -1.0]])
N = np.array([1.0, 0.0])


# ----------------------------------------------------------------------- W
@pytest.mark.parametrize("W, message", [
    (np.array([1.0, -0.1, 2.0]), r"W must be >= 0 .* -0\.1 at index 1"),
    (np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]),
     "W must be positive semi-definite"),
    (np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "W must be symmetric"),
    (np.ones((2, 2)), r"W must be a length-3 vector or an \(3, 3\) matrix"),
    (np.array([1.0, np.nan, 1.0]), "W must be finite"),
])
def test_linear_worst_case_checks_w(W, message):
    with pytest.raises(ValueError, match=message):
        linear_worst_case(G, W, N)
    with pytest.raises(ValueError, match=message):  # the same rules as the tubes
        st.tube_radius(G, W, N)


def test_a_valid_w_still_gives_the_support_point():
    W = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.0], [0.0, 0.0, 0.5]])
    case = linear_worst_case(G, W, N)
    # n^T G delta is the tube radius sqrt(n^T G W G^T n), and sigma is a unit vector.
    assert np.linalg.norm(case.sigma) == pytest.approx(1.0)
    assert N @ G @ case.delta == pytest.approx(float(st.tube_radius(G, W, N)), rel=1e-12)


# ----------------------------------------------------------------------- radii
def test_legacy_tube_radius_refuses_a_zero_direction():
    with pytest.raises(ValueError, match="n must be non-zero"):
        st.legacy_tube_radius(G, np.ones(3), np.zeros(2))
    with pytest.raises(ValueError, match="zero direction at index 1"):
        st.legacy_tube_radius(G, np.ones(3), np.array([[1.0, 0.0], [0.0, 0.0]]))


def test_tube_radius_does_not_overflow_when_the_radius_is_representable():
    # The squares (1e400) overflow; the radius sqrt(n^T G W G^T n) does not.
    big = 1e200 * G
    W = np.array([1.0, 4.0, 0.25])
    radius = st.tube_radius(big, W)
    np.testing.assert_allclose(radius, 1e200 * st.tube_radius(G, W), rtol=1e-14)
    np.testing.assert_allclose(st.tube_radius(G, 1e300 * W), 1e150 * st.tube_radius(G, W),
                               rtol=1e-14)
    matrix = np.diag(W)
    np.testing.assert_allclose(st.tube_radius(big, matrix), radius, rtol=1e-14)


def test_tube_radius_that_exceeds_the_largest_float_is_an_error():
    with pytest.raises(ValueError, match="tube_radius overflows float64"):
        st.tube_radius(1e300 * G, np.array([1e300, 1.0, 1.0]))
    with pytest.raises(ValueError, match="overflows float64"):
        st.legacy_tube_radius(1e300 * G, np.array([1e300, 1.0, 1.0]))


# ----------------------------------------------------------------------- systems
@pytest.fixture(scope="module")
def msd():
    system = st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=2, n_u=1, n_p=3, n_r=3,
                                 controller_dynamics=msd_integrator, n_xi=1)
    return system, np.array([0.1, -0.2]), np.array([1.0, 4.0, 0.6])


@pytest.mark.parametrize("dt, error", [("0.01", TypeError), (True, TypeError),
                                       (None, TypeError), (np.array([0.01]), TypeError),
                                       (0.0, ValueError), (-0.01, ValueError),
                                       (np.inf, ValueError)])
def test_dt_must_be_a_positive_real_number(msd, dt, error):
    system, q0, p = msd
    for call in (system.propagate, system.simulate):
        with pytest.raises(error, match="dt must be"):
            call(q0, p, sine_reference, dt, 5)


def test_dt_accepts_numpy_scalars(msd):
    system, q0, p = msd
    a = system.simulate(q0, p, sine_reference, np.float64(DT), 5)
    b = system.simulate(q0, p, sine_reference, DT, 5)
    np.testing.assert_array_equal(a.q, b.q)


def test_worst_case_step_must_be_on_the_grid(msd):
    system, q0, p = msd
    trajectory = system.propagate(q0, p, sine_reference, DT, 10)
    uncertainty = st.Uncertainty(0.1 * p, [0.01, 0.01])
    for step in (999, 11, -1):
        with pytest.raises(ValueError, match=r"step must lie in \[0, 11\)"):
            uncertainty.worst_case(trajectory, step, [1.0, 0.0])
    with pytest.raises(TypeError, match="step must be an integer"):
        uncertainty.worst_case(trajectory, 2.0, [1.0, 0.0])
    d_p, d_q0 = uncertainty.worst_case(trajectory, 10, [1.0, 0.0])  # the last step is fine
    assert np.all(np.abs(d_p) <= 0.1 * p + 1e-15)


@pytest.mark.parametrize("sizes, argument", [
    (dict(n_q=2, n_u=1, n_p=2, n_r=3), "n_p = 2 is too small for control: .* argument p"),
    (dict(n_q=2, n_u=1, n_p=3, n_r=2), "n_r = 2 is too small for control: .* argument r"),
    (dict(n_q=2, n_u=1, n_p=3, n_r=0), "n_r = 0 is too small for control"),
])
def test_too_small_a_size_names_it(sizes, argument):
    with pytest.raises(ValueError, match=argument):
        st.ClosedLoopSystem(msd_dynamics, msd_control, controller_dynamics=msd_integrator,
                            n_xi=1, **sizes)


def test_too_small_an_input_size_names_it():
    with pytest.raises(ValueError, match="n_u = 1 is too small for dynamics: .* argument u"):
        st.ClosedLoopSystem(lambda q, u, p: ca.vertcat(q[1], u[0] + u[1]),
                            lambda q, xi, r, p: -q[0], n_q=2, n_u=1, n_p=0, n_r=0)


def test_an_error_that_no_size_explains_is_left_as_it_is():
    def broken(q, u, p):
        raise RuntimeError("a bug in the user's model")

    with pytest.raises(RuntimeError, match="a bug in the user's model"):
        st.ClosedLoopSystem(broken, lambda q, xi, r, p: -q[0], n_q=2, n_u=1, n_p=0, n_r=0)
