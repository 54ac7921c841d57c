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


def _worst_case_ratios(system, q0, p, reference, uncertainty, trajectory, tubes, k):
    """Per state axis and sign, the linearly worst deviation at step ``k`` divided by ``tubes[k]``."""
    ratios = []
    for axis in range(trajectory.q.shape[1]):
        for sign in (1.0, -1.0):
            direction = np.zeros(trajectory.q.shape[1])
            direction[axis] = sign
            d_p, d_q0 = uncertainty.worst_case(trajectory, k, direction)
            run = system.simulate(q0 + d_q0, p + d_p, reference, DT, N_STEPS, p_controller=p)
            ratios.append(sign * (run.q[k, axis] - trajectory.q[k, axis]) / tubes[k, axis])
    return np.array(ratios)


def test_tubes_without_initial_state_or_legacy_underestimate(msd):
    system, q0, p, reference = msd
    uncertainty = st.Uncertainty(0.05 * p, [0.05, 0.05])
    full, _, trajectory, tubes = coverage(system, q0, p, reference, uncertainty, 200,
                                          np.random.default_rng(5))
    no_psi, _, _, tubes_no_psi = coverage(system, q0, p, reference,
                                          uncertainty.without_initial_state(), 200,
                                          np.random.default_rng(5))
    legacy, _, _, tubes_legacy = coverage(system, q0, p, reference, uncertainty, 200,
                                          np.random.default_rng(5), radius=st.legacy_tube_radius)
    assert full == 200
    # Fig. 2b and 2c: the two smaller tubes let runs out...
    assert no_psi < full and legacy < full
    # ... because they are too small, not by chance: the perturbation that is linearly
    # worst on the full set reaches the proposed tube's boundary (ratio 1 to first
    # order) and goes well beyond the Π-only and the legacy tubes.
    for k in (20, 50):
        proposed = _worst_case_ratios(system, q0, p, reference, uncertainty, trajectory, tubes, k)
        assert np.all(np.abs(proposed - 1.0) < 0.05), proposed
        for smaller in (tubes_no_psi, tubes_legacy):
            ratios = _worst_case_ratios(system, q0, p, reference, uncertainty, trajectory,
                                        smaller, k)
            assert ratios.max() > 1.5, ratios


def test_input_and_output_tubes_hold_monte_carlo_and_are_reached(pendulum):
    system, q0, p, reference = pendulum
    uncertainty = st.Uncertainty(0.05 * p, [0.05, 0.05])
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS)
    input_tube = uncertainty.input_tubes(trajectory)
    output = st.output_sensitivity(trajectory, tip)
    output_tube = uncertainty.output_tubes(output)
    assert input_tube.shape == (N_STEPS + 1, 1) and output_tube.shape == (N_STEPS + 1, 2)

    d_p, d_q0 = uncertainty.sample(np.random.default_rng(11), 300)
    runs = system.simulate(q0 + d_q0, p + d_p, reference, DT, N_STEPS, p_controller=p)
    tips = st.output_sensitivity(runs, tip).y  # each run's tip with its own length p[1]
    for values, nominal, tube in ((runs.u, trajectory.u, input_tube),
                                  (tips, output.y, output_tube)):
        deviation = np.abs(values - nominal)
        assert np.all(deviation <= tube * (1 + 1e-9) + 1e-12)
        assert (deviation[:, 1:] / tube[1:]).max() > 0.4  # and not vacuous

    # The linear worst case of the input at step k lands on the input tube's boundary,
    # up to the second-order remainder: relative to the radius it halves with the bounds.
    def boundary_error(scale, k):
        small = st.Uncertainty(scale * p, [scale, scale])
        tube = small.input_tubes(trajectory)
        delta = st.linear_worst_case(small.input_gamma(trajectory)[k], small.W, [1.0]).delta
        run = system.simulate(q0 + delta[3:], p + delta[:3], reference, DT, N_STEPS,
                              p_controller=p)
        return (run.u[k, 0] - trajectory.u[k, 0]) / tube[k, 0] - 1.0

    for k in (40, 120):
        coarse, fine = boundary_error(0.02, k), boundary_error(0.01, k)
        assert abs(coarse) < 0.03
        assert 0.35 < fine / coarse < 0.65, (coarse, fine)


def _boundary_distance_by_search(A, axis):
    """Independent oracle for the distance from 0 to the boundary of {A s : |s| <= 1}
    along the canonical axis ``axis``: by convex duality, ``t e`` lies in the set iff
    ``t m.e <= |A^T m|`` for every ``m``, so the distance is the minimum of ``|A^T m|``
    over ``m = e + v``, ``v`` orthogonal to ``e``, found here by a numerical search."""
    from scipy.optimize import minimize

    rows = np.arange(A.shape[0])
    a, B = A[axis], A[rows != axis]

    def objective(v):
        residual = a + v @ B
        return residual @ residual, 2.0 * B @ residual

    best = minimize(objective, np.zeros(B.shape[0]), jac=True, method="BFGS",
                    options={"gtol": 1e-14, "maxiter": 10_000})
    return np.sqrt(max(best.fun, 0.0))


def test_legacy_radius_matches_a_boundary_search_on_campaign_like_kernels():
    # The kernels of the validation campaign: batched over time, W with zero entries
    # (initial states known exactly), non-diagonal, and of rank below the number of rows
    # (the whole-state ellipsoid is flat), evaluated with n=None along every axis.
    rng = np.random.default_rng(3)
    rows, m, known = 4, 7, 3
    W = np.concatenate([rng.uniform(0.5, 2.0, m - known), np.zeros(known)])
    # Rank 3: the range is span(e0, e1, (e2 + e3)/sqrt2), so e0 and e1 lie in it and
    # e2, e3 do not (their legacy radius is 0); the known columns point anywhere.
    basis = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]]) / np.array([1, 1, np.sqrt(2)])
    flat = np.stack([np.concatenate([basis @ rng.normal(size=(3, m - known)),
                                     rng.normal(size=(rows, known))], axis=1) for _ in range(3)])
    full = rng.normal(size=(3, rows, m))  # full rank, as the position rows are
    G = np.concatenate([flat, full])
    radius = st.legacy_tube_radius(G, W)
    assert radius.shape == (6, rows)
    for b in range(6):
        A = G[b] * np.sqrt(W)
        for axis in range(rows):
            expected = _boundary_distance_by_search(A, axis)
            assert radius[b, axis] == pytest.approx(expected, rel=1e-6, abs=1e-7), (b, axis)
    assert np.all(radius[:3, 2:] == 0.0) and np.all(radius[:3, :2] > 0.1)
    assert np.all(radius[3:] > 0) and np.all(radius < st.tube_radius(G, W) * (1 - 1e-3))
