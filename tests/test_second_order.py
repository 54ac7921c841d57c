"""Second-order closed-loop sensitivities (``propagate(order=2)``) and the order-2 tubes.

The oracle is the derivative of the first-order sensitivities: central differences of
``Pi, Psi, Theta, Phi, Pi_xi, Psi_xi`` of a closed loop whose controller keeps the
nominal parameters (only the plant's parameters are uncertain, Sect. II).
"""

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from conftest import DT, msd_control, msd_dynamics, msd_integrator, sine_reference
from sensitube._engine.spectral import RELATIVE_TOLERANCE

N_STEPS = 80
STEP = 1e-5


def frozen_controller(system: st.ClosedLoopSystem, p_nominal) -> st.ClosedLoopSystem:
    """The same closed loop with the controller's parameters fixed at ``p_nominal``, so
    that ``propagate`` at ``p + dp`` moves the plant alone."""
    n_q = system.n_q
    fixed = ca.DM(p_nominal)

    def control(q, xi, r, p_n):
        return system.control_law(ca.vertcat(q, xi), r, fixed)

    def update(q, xi, r, p_n):
        return system.closed_loop(ca.vertcat(q, xi), r, fixed, fixed)[n_q:]

    return st.ClosedLoopSystem(system.plant, control, system.n_q, system.n_u, system.n_p,
                               system.n_r, controller_dynamics=update if system.n_xi else None,
                               n_xi=system.n_xi, compile=system.compile)


def first_order(trajectory):
    """The first-order sensitivities over γ: state, controller state and input rows."""
    return (np.concatenate([trajectory.Pi, trajectory.Psi], axis=-1),
            np.concatenate([trajectory.Pi_xi, trajectory.Psi_xi], axis=-1),
            np.concatenate([trajectory.Theta, trajectory.Phi], axis=-1))


def finite_difference_hessians(system, q0, p, reference, dt, n_steps, columns, **selection):
    """Central differences of the first-order sensitivities, one γ column at a time:
    ``(state, xi, input)``, each ``(N+1, rows, n_gamma, len(columns))``."""
    frozen = frozen_controller(system, p)
    n_p = system.n_p
    results = [[], [], []]
    for column in columns:
        d_p, d_q = np.zeros(n_p), np.zeros(system.n_q)
        if column < n_p:
            d_p[column] = STEP
        else:
            d_q[column - n_p] = STEP
        plus = frozen.propagate(q0 + d_q, p + d_p, reference, dt, n_steps, **selection)
        minus = frozen.propagate(q0 - d_q, p - d_p, reference, dt, n_steps, **selection)
        for result, a, b in zip(results, first_order(plus), first_order(minus)):
            result.append((a - b) / (2 * STEP))
    return [np.stack(result, axis=-1) for result in results]


def assert_hessians_match(trajectory, expected, columns, tolerance):
    for name, reference in zip(("state", "xi", "input"), expected):
        if reference.size == 0:  # no controller state
            continue
        computed = trajectory.hessian(name)[..., columns]
        scale = max(np.abs(reference).max(), 1e-300)
        error = np.abs(computed - reference).max() / scale
        assert error < tolerance, (name, error)


@pytest.fixture(scope="module", params=[True, False], ids=["kernels", "casadi"])
def msd_both(request):
    if request.param and not st.ClosedLoopSystem(msd_dynamics, msd_control, 2, 1, 3, 3,
                                                 controller_dynamics=msd_integrator,
                                                 n_xi=1).uses_kernels:
        pytest.skip("no C compiler: the kernel path is not available")
    system = st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=2, n_u=1, n_p=3, n_r=3,
                                 controller_dynamics=msd_integrator, n_xi=1,
                                 compile=request.param)
    return system, np.array([0.1, -0.2]), np.array([1.0, 4.0, 0.6]), sine_reference


def test_second_order_equals_differences_of_first_order_on_every_column(any_system):
    system, q0, p, reference = any_system
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS, order=2)
    assert trajectory.order == 2
    columns = np.arange(system.n_gamma)
    np.testing.assert_array_equal(trajectory.hessian_columns, columns)
    expected = finite_difference_hessians(system, q0, p, reference, DT, N_STEPS, columns)
    assert_hessians_match(trajectory, expected, columns, 1e-6)


def test_both_paths_agree_with_differences_and_with_each_other(msd_both):
    system, q0, p, reference = msd_both
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS, order=2)
    columns = np.arange(system.n_gamma)
    expected = finite_difference_hessians(system, q0, p, reference, DT, N_STEPS, columns)
    assert_hessians_match(trajectory, expected, columns, 1e-6)
    # and its first-order part is the first-order propagation (round-off)
    plain = system.propagate(q0, p, reference, DT, N_STEPS)
    for a, b in zip(first_order(trajectory), first_order(plain)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * max(np.abs(b).max(), 1.0))
    np.testing.assert_array_equal(trajectory.q, plain.q)


def test_tracked_columns_only_and_symmetry(msd_both):
    system, q0, p, reference = msd_both
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS, order=2,
                                  parameters=[0, 2], initial_states=[1])
    columns = np.array([0, 2, system.n_p + 1])
    np.testing.assert_array_equal(trajectory.hessian_columns, columns)
    assert trajectory.state_hessian.shape == (N_STEPS + 1, system.n_q, 3, 3)
    H = trajectory.state_hessian
    np.testing.assert_array_equal(H, H.transpose(0, 1, 3, 2))
    full = system.propagate(q0, p, reference, DT, N_STEPS, order=2)
    np.testing.assert_allclose(H, full.state_hessian[..., columns[:, None], columns[None, :]],
                               rtol=1e-10, atol=1e-14)
    assert np.all(trajectory.Pi[..., 1] == 0.0)  # untracked first-order columns are zero


def test_tilthex_second_order_against_differences_for_every_column():
    from sensitube.robots.tilthex import model as tilthex
    from sensitube.robots.tilthex.reference import rest_to_rest

    system = tilthex.make_system()
    uncertainty = tilthex.physical_uncertainty()
    p = tilthex.nominal_parameters()
    q0 = tilthex.hover_state([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    duration, dt = 1.0, 0.01
    reference = rest_to_rest([0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [0.5, 0.3, 1.2, 0.0, 0.0, 0.2],
                             duration)
    n_steps = int(round(duration / dt))
    selection = dict(parameters=uncertainty.parameter_bounds > 0,
                     initial_states=uncertainty.initial_state_bounds > 0)
    trajectory = system.propagate(q0, p, reference, dt, n_steps, order=2, **selection)
    columns = trajectory.hessian_columns
    assert columns.size == np.count_nonzero(uncertainty.semi_axes)
    # Steps scaled to each quantity (a rotor coefficient is 3e-5, a mass 2 kg), small
    # enough that the differences' own error (O(h^2), checked: it falls 100 times per
    # tenfold smaller step) stays below the tolerance.
    expected = []
    frozen = frozen_controller(system, p)
    for column in columns:
        step = 1e-6 * max(abs(np.concatenate([p, q0])[column]), 1e-2)
        d = np.zeros(system.n_gamma)
        d[column] = step
        plus = frozen.propagate(q0 + d[system.n_p:], p + d[: system.n_p], reference, dt,
                                n_steps, **selection)
        minus = frozen.propagate(q0 - d[system.n_p:], p - d[: system.n_p], reference, dt,
                                 n_steps, **selection)
        expected.append([(a - b) / (2 * step) for a, b in zip(first_order(plus),
                                                               first_order(minus))])
    for index, name in enumerate(("state", "xi", "input")):
        reference_h = np.stack([e[index] for e in expected], axis=-1)[..., columns, :]
        computed = trajectory.hessian(name)[..., columns[:, None], columns[None, :]]
        # compare column by column, relative to each column's own scale
        for j in range(columns.size):
            scale = np.abs(reference_h[..., j]).max()
            if scale == 0:
                assert np.abs(computed[..., j]).max() == 0
                continue
            error = np.abs(computed[..., j] - reference_h[..., j]).max() / scale
            assert error < 1e-5, (name, int(columns[j]), error)


def test_batched_second_order_is_the_runs_alone(msd_both):
    system, q0, p, reference = msd_both
    P = p * np.array([[1.0, 1.0, 1.0], [1.1, 0.9, 1.0], [0.95, 1.05, 1.2]])
    batch = system.propagate(q0, P, reference, DT, N_STEPS, order=2)
    for b, trajectory in enumerate(batch):
        alone = system.propagate(q0, P[b], reference, DT, N_STEPS, order=2)
        np.testing.assert_array_equal(trajectory.state_hessian, alone.state_hessian)
        np.testing.assert_array_equal(trajectory.input_hessian, alone.input_hessian)


def test_order_two_tube_is_first_order_plus_the_exact_ellipsoid_term(msd_both):
    """Dropping the second-order term, or mis-scaling it, fails here: the term is
    recomputed independently from the full Hessians (eigenvalues of W^1/2 H W^1/2)."""
    system, q0, p, reference = msd_both
    uncertainty = st.Uncertainty(np.array([0.2, 0.4, 0.1]), np.array([0.05, 0.05]))
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS, order=2)
    first = uncertainty.state_tubes(trajectory)
    second = uncertainty.state_tubes(trajectory, order=2)
    D = np.diag(uncertainty.semi_axes)
    A = D @ trajectory.hessian("state") @ D
    term = 0.5 * np.abs(np.linalg.eigvalsh(A)).max(axis=-1)
    np.testing.assert_allclose(second, first + term, rtol=1e-12, atol=1e-15)
    assert np.all(term[1:] > 0) and np.all(second >= first)
    inputs = uncertainty.input_tubes(trajectory, order=2)
    A_u = D @ trajectory.hessian("input") @ D
    np.testing.assert_allclose(inputs, uncertainty.input_tubes(trajectory)
                               + 0.5 * np.abs(np.linalg.eigvalsh(A_u)).max(axis=-1),
                               rtol=1e-12, atol=1e-15)
    # ClosedLoopSystem.tubes(order=2) gives the same radii: with the kernels, its second-
    # order term is the C bound on rho, never below the exact one and within its tolerance
    tubes = system.tubes(q0, p, reference, DT, N_STEPS, uncertainty, order=2)
    for got, first_order, exact in ((tubes.state, first, second),
                                    (tubes.input, uncertainty.input_tubes(trajectory), inputs)):
        term, exact_term = got - first_order, exact - first_order
        assert np.all(term >= exact_term * (1 - 1e-12) - 1e-15)
        assert np.all(term <= exact_term * (1 + RELATIVE_TOLERANCE) + 1e-15)


def test_second_order_tubes_bound_the_nonlinear_runs_where_first_order_ones_do_not(msd_both):
    """A large set on a nonlinear loop: the first-order tube of the pendulum-like msd
    leaves runs outside; the second-order one holds every run (fixed seed)."""
    system, q0, p, reference = msd_both
    uncertainty = st.Uncertainty(0.3 * p, np.array([0.02, 0.02]))
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS, order=2)
    d_p, d_q0 = uncertainty.sample(np.random.default_rng(3), 400)
    runs = system.simulate(q0 + d_q0, p + d_p, reference, DT, N_STEPS,
                           p_controller=np.broadcast_to(p, d_p.shape))
    deviation = np.abs(runs.q - trajectory.q)
    first = uncertainty.state_tubes(trajectory)
    second = uncertainty.state_tubes(trajectory, order=2)
    outside_first = np.any(deviation > first + 1e-12, axis=(1, 2)).sum()
    outside_second = np.any(deviation > second + 1e-12, axis=(1, 2)).sum()
    assert outside_first > 0
    assert outside_second == 0


def test_output_second_order_against_differences(any_system):
    system, q0, p, reference = any_system

    def output(q, p_):
        return ca.vertcat(ca.sin(q[0]) * p_[1] + q[1] ** 2, q[0] * q[1])

    trajectory = system.propagate(q0, p, reference, DT, N_STEPS, order=2)
    computed = st.output_sensitivity(trajectory, output)
    frozen = frozen_controller(system, p)
    for column in range(system.n_gamma):
        d = np.zeros(system.n_gamma)
        d[column] = STEP

        def gamma_row(t):
            out = st.output_sensitivity(t, output)
            return np.concatenate([out.Pi_y, out.Psi_y], axis=-1)

        plus = frozen.propagate(q0 + d[system.n_p:], p + d[: system.n_p], reference, DT, N_STEPS)
        minus = frozen.propagate(q0 - d[system.n_p:], p - d[: system.n_p], reference, DT,
                                 N_STEPS)
        # d/dp of Pi_y also moves the output's own p-dependence: output_sensitivity uses
        # the trajectory's p, which is the perturbed one here.
        expected = (gamma_row(plus) - gamma_row(minus)) / (2 * STEP)
        error = np.abs(computed.hessian[..., column] - expected).max()
        assert error < 1e-6 * max(np.abs(expected).max(), 1.0), (column, error)


def test_order_two_on_a_first_order_trajectory_says_how_to_get_one(any_system):
    system, q0, p, reference = any_system
    uncertainty = st.Uncertainty(0.1 * p, np.full(system.n_q, 0.01))
    trajectory = system.propagate(q0, p, reference, DT, 10)
    for call in (lambda: uncertainty.state_tubes(trajectory, order=2),
                 lambda: uncertainty.input_tubes(trajectory, order=2)):
        with pytest.raises(ValueError, match=r"propagate\(\.\.\., order=2\)"):
            call()
    output = st.output_sensitivity(trajectory, lambda q, p_: q[0])
    with pytest.raises(ValueError, match="order=2"):
        uncertainty.output_tubes(output, order=2)
    with pytest.raises(ValueError, match="order must be 1 or 2"):
        system.propagate(q0, p, reference, DT, 10, order=3)
    with pytest.raises(ValueError, match="order must be 1 or 2"):
        uncertainty.state_tubes(trajectory, order=True)


def test_untracked_bounded_columns_are_refused(any_system):
    system, q0, p, reference = any_system
    uncertainty = st.Uncertainty(0.1 * p, np.full(system.n_q, 0.01))
    trajectory = system.propagate(q0, p, reference, DT, 10, order=2, parameters=[0])
    with pytest.raises(ValueError, match=r"leave out the γ columns \[1, 2"):
        uncertainty.state_tubes(trajectory, order=2)
    # without the initial state in the tubes, the initial-state columns are not needed
    only_p = st.Uncertainty(np.array([0.1, 0.0, 0.0]), np.full(system.n_q, 0.01),
                            include_initial_state=False)
    assert np.all(np.isfinite(only_p.state_tubes(trajectory, order=2)))


@pytest.mark.parametrize("kind", ["box", "superquadric"])
def test_other_sets_and_products_use_their_own_bound(msd_both, kind):
    system, q0, p, reference = msd_both
    uncertainty = st.Uncertainty(0.2 * p, np.array([0.05, 0.05]), set=kind,
                                 initial_state_set="ellipsoid")
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS, order=2)
    second = uncertainty.state_tubes(trajectory, order=2)
    term = uncertainty.tube_set.second_order_radius(trajectory.hessian("state"))
    np.testing.assert_allclose(second, uncertainty.state_tubes(trajectory) + term, rtol=1e-12,
                               atol=1e-15)


def every_operation_dynamics(q, u, p):
    """A plant that uses every operation of the second-order kernel's table at once
    (the arguments stay inside each function's domain along the run)."""
    x, v = q[0], q[1]
    a = (u[0] - p[1] * x - p[2] * v) / p[0]
    smooth = (ca.sin(x) * ca.cos(v) + ca.exp(0.1 * x) + ca.log(2.0 + x ** 2) + ca.sqrt(1.5 + v)
              + ca.tan(0.2 * x) + ca.asin(0.3 * ca.tanh(x)) + ca.acos(0.2 * ca.tanh(v))
              + ca.atan(v) + ca.sinh(0.1 * x) + ca.cosh(0.1 * v) + ca.asinh(x) + ca.acosh(2.0 + v ** 2)
              + ca.atanh(0.4 * ca.tanh(x)) + ca.erf(v) + ca.log1p(0.5 + x ** 2) + ca.expm1(0.1 * v)
              + ca.atan2(x, 2.0 + v ** 2) + ca.hypot(x, 1.0 + v) + (1.2 + x ** 2) ** (0.5 + 0.1 * v)
              + 1.0 / (3.0 + v) + ca.fabs(x + 3.0) + (x + 5.0) ** 3
              + ca.fmin(x, 10.0) + ca.fmax(v, -10.0) + ca.if_else(x > 100.0, 1.0, x))
    return ca.vertcat(v, a + 1e-2 * p[1] * smooth)


def test_the_kernel_differentiates_every_operation_of_its_table_as_casadi_does():
    kernel = st.ClosedLoopSystem(every_operation_dynamics, msd_control, 2, 1, 3, 3,
                                 controller_dynamics=msd_integrator, n_xi=1)
    if not kernel.uses_kernels:
        pytest.skip("no C compiler: the kernel path is not available")
    casadi = st.ClosedLoopSystem(every_operation_dynamics, msd_control, 2, 1, 3, 3,
                                 controller_dynamics=msd_integrator, n_xi=1, compile=False)
    q0, p = np.array([0.1, -0.2]), np.array([1.0, 4.0, 0.6])
    a = kernel.propagate(q0, p, sine_reference, DT, N_STEPS, order=2)
    assert kernel._pair_kernel() is not None
    b = casadi.propagate(q0, p, sine_reference, DT, N_STEPS, order=2)
    for name in ("state", "xi", "input"):
        expected = b.hessian(name)
        np.testing.assert_allclose(a.hessian(name), expected, rtol=1e-9,
                                   atol=1e-11 * np.abs(expected).max())
    columns = np.arange(kernel.n_gamma)
    assert_hessians_match(a, finite_difference_hessians(kernel, q0, p, sine_reference, DT,
                                                        N_STEPS, columns), columns, 1e-6)


def test_an_operation_without_a_c_second_derivative_goes_through_casadi(capsys):
    def plant(q, u, p):
        return ca.vertcat(q[1], (u[0] - p[1] * ca.fmod(q[0] + 10.0, 7.0) - p[2] * q[1]) / p[0])

    system = st.ClosedLoopSystem(plant, msd_control, 2, 1, 3, 3,
                                 controller_dynamics=msd_integrator, n_xi=1)
    if not system.uses_kernels:
        pytest.skip("no C compiler: the kernel path is not available")
    q0, p = np.array([0.1, -0.2]), np.array([1.0, 4.0, 0.6])
    trajectory = system.propagate(q0, p, sine_reference, DT, N_STEPS, order=2)
    assert system._pair_kernel() is None
    assert "through CasADi's virtual machine" in capsys.readouterr().err
    reference = st.ClosedLoopSystem(plant, msd_control, 2, 1, 3, 3,
                                    controller_dynamics=msd_integrator, n_xi=1, compile=False)
    np.testing.assert_allclose(trajectory.state_hessian, reference.propagate(
        q0, p, sine_reference, DT, N_STEPS, order=2).state_hessian, rtol=1e-12, atol=1e-14)


def test_a_run_split_over_threads_is_the_run_on_one(msd_both):
    system, q0, p, reference = msd_both
    one = system.propagate(q0, p, reference, DT, N_STEPS, order=2, threads=1)
    two = system.propagate(q0, p, reference, DT, N_STEPS, order=2, threads=2)
    for name in ("state", "xi", "input"):
        np.testing.assert_array_equal(one.hessian(name), two.hessian(name))
    np.testing.assert_array_equal(one.Pi, two.Pi)


def test_order_two_tubes_with_nothing_uncertain_are_zero(msd_both):
    """No column with a non-zero bound: no pair, and tubes of zero (both paths)."""
    system, q0, p, reference = msd_both
    nothing = st.Uncertainty(np.zeros(3), np.zeros(2))
    tubes = system.tubes(q0, p, reference, DT, N_STEPS, nothing, order=2)
    assert np.array_equal(tubes.state, np.zeros_like(tubes.state))
    assert np.array_equal(tubes.input, np.zeros_like(tubes.input))
    np.testing.assert_allclose(tubes.q, system.simulate(q0, p, reference, DT, N_STEPS).q,
                               rtol=0, atol=1e-12)
