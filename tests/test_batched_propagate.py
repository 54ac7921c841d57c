"""Batched propagate and the tube kernel: a batch is bitwise its runs one at a time, and
the tubes computed as the propagation runs are the tubes of the propagated trajectory."""

import tracemalloc

import numpy as np
import pytest

import sensitube as st
from conftest import DT, N_STEPS, msd_control, msd_dynamics, msd_integrator, sine_reference

FIELDS = ("q", "xi", "u", "Pi", "Psi", "Pi_xi", "Psi_xi", "Theta", "Phi")


@pytest.fixture(scope="module")
def kernels(msd):
    system = msd[0]
    if not system.uses_kernels:
        pytest.skip("the kernels are not in use (no C compiler, or SENSITUBE_COMPILE=0)")
    return msd


def _parameters(p, count, seed=3):
    rng = np.random.default_rng(seed)
    return p * (1.0 + 0.2 * rng.uniform(-1.0, 1.0, (count, p.size)))


def _assert_same_trajectory(a, b):
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_a_batch_of_parameters_is_bitwise_its_runs_one_at_a_time(kernels, threads):
    system, q0, p, reference = kernels
    P = _parameters(p, 7)
    batch = system.propagate(q0, P, reference, DT, N_STEPS, threads=threads)
    assert isinstance(batch, list) and len(batch) == 7
    for b in range(7):
        one = system.propagate(q0, P[b], reference, DT, N_STEPS)
        _assert_same_trajectory(batch[b], one)
        np.testing.assert_array_equal(batch[b].p, P[b])
    assert not np.array_equal(batch[0].Pi, batch[1].Pi)  # the runs do differ


def test_batches_of_initial_states_and_references_are_bitwise_their_runs(kernels):
    system, q0, p, reference = kernels
    Q0 = q0 + np.linspace(-0.1, 0.1, 4)[:, None]
    times = DT * np.arange(N_STEPS + 1)
    samples = np.stack([np.array([0.5 * a * np.sin(2 * times), a * np.cos(2 * times),
                                  -2.0 * a * np.sin(2 * times)]).T for a in (0.5, 1.0, 1.5, 2.0)])
    cases = [
        (dict(q0=Q0, reference=reference), [dict(q0=Q0[b], reference=reference) for b in range(4)], {}),
        (dict(q0=q0, reference=samples), [dict(q0=q0, reference=samples[b]) for b in range(4)], {}),
        (dict(q0=Q0, reference=[sine_reference] * 4),
         [dict(q0=Q0[b], reference=sine_reference) for b in range(4)], dict(parameters=[0, 2])),
    ]
    for batched, runs, columns in cases:
        batch = system.propagate(p=p, dt=DT, n_steps=N_STEPS, **batched, **columns)
        assert len(batch) == 4
        for b, run in enumerate(runs):
            _assert_same_trajectory(batch[b], system.propagate(p=p, dt=DT, n_steps=N_STEPS,
                                                               **run, **columns))


def test_a_batch_that_diverges_names_its_first_diverging_sample(kernels):
    system, q0, p, reference = kernels
    P = np.tile(p, (5, 1))
    P[3, 0] = P[4, 0] = 1e-300  # a vanishing mass: the state blows up
    with pytest.raises(st.DivergenceError) as raised:
        system.propagate(q0, P, reference, DT, N_STEPS, threads=2)
    assert raised.value.sample == 3


def test_batch_sizes_that_disagree_are_a_value_error(kernels):
    system, q0, p, reference = kernels
    with pytest.raises(ValueError, match="batch sizes"):
        system.propagate(np.tile(q0, (3, 1)), np.tile(p, (2, 1)), reference, DT, 5)
    with pytest.raises(TypeError, match="uncertainty"):
        system.tubes(q0, p, reference, DT, 5, uncertainty=[0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="initial-state bounds"):
        system.tubes(q0, p, reference, DT, 5, st.Uncertainty([0.1] * 3, [0.1] * 3))


UNCERTAINTIES = {
    "ellipsoid": st.Uncertainty([0.2, 0.5, 0.1], [0.02, 0.05]),
    "ellipsoid, parameters only": st.Uncertainty([0.2, 0.5, 0.1], [0.02, 0.05],
                                                 include_initial_state=False),
    "ellipsoid, a zero bound": st.Uncertainty([0.2, 0.0, 0.1], [0.0, 0.05]),
    "box": st.Uncertainty([0.2, 0.5, 0.1], [0.02, 0.05], set="box"),
    "box x ellipsoid": st.Uncertainty([0.2, 0.5, 0.1], [0.02, 0.05], set="box",
                                      initial_state_set="ellipsoid"),
    "superquadric (through propagate)": st.Uncertainty([0.2, 0.5, 0.1], [0.02, 0.05],
                                                       set="superquadric", p=4.0),
}


@pytest.mark.parametrize("name", list(UNCERTAINTIES))
def test_tubes_in_the_kernel_are_the_tubes_of_the_propagated_trajectory(kernels, name):
    system, q0, p, reference = kernels
    uncertainty = UNCERTAINTIES[name]
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS)
    tubes = system.tubes(q0, p, reference, DT, N_STEPS, uncertainty)
    expected_state = uncertainty.state_tubes(trajectory)
    expected_input = uncertainty.input_tubes(trajectory)
    assert expected_state[1:].min() > 0 and expected_input.max() > 0
    np.testing.assert_allclose(tubes.state, expected_state, rtol=1e-12, atol=0)
    np.testing.assert_allclose(tubes.input, expected_input, rtol=1e-12, atol=0)
    for field in ("q", "xi", "u"):  # the nominal is the propagation's, bitwise
        np.testing.assert_array_equal(getattr(tubes, field), getattr(trajectory, field))
    np.testing.assert_array_equal(tubes.t, trajectory.t)


def test_tubes_of_a_batch_are_bitwise_the_tubes_of_each_run(kernels):
    system, q0, p, reference = kernels
    uncertainty = UNCERTAINTIES["ellipsoid"]
    P = _parameters(p, 6)
    batch = system.tubes(q0, P, reference, DT, N_STEPS, uncertainty, threads=2)
    assert batch.state.shape == (6, N_STEPS + 1, 2) and batch.input.shape == (6, N_STEPS + 1, 1)
    for b in range(6):
        one = system.tubes(q0, P[b], reference, DT, N_STEPS, uncertainty, threads=1)
        for field in ("q", "xi", "u", "state", "input"):
            np.testing.assert_array_equal(getattr(batch, field)[b], getattr(one, field))


def test_tubes_through_casadi_are_the_same_tubes(msd):
    system, q0, p, reference = msd
    slow = st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=2, n_u=1, n_p=3, n_r=3,
                               controller_dynamics=msd_integrator, n_xi=1, compile=False)
    uncertainty = UNCERTAINTIES["ellipsoid"]
    fast = system.tubes(q0, p, reference, DT, 40, uncertainty)
    again = slow.tubes(q0, p, reference, DT, 40, uncertainty)
    np.testing.assert_allclose(fast.state, again.state, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(fast.input, again.input, rtol=1e-10, atol=1e-14)


def test_tubes_of_a_long_horizon_store_no_sensitivities(kernels):
    """Peak traced memory of a 10 000-step tube run is a few arrays of the nominal's size,
    while propagate holds (N+1) x (n_x + n_u) x n_gamma sensitivities."""
    system, q0, p, reference = kernels
    uncertainty = UNCERTAINTIES["ellipsoid"]
    n_steps = 10_000
    stages = system.reference_stages(reference, DT, n_steps)
    system.tubes(q0, p, reference, DT, 10, uncertainty)  # kernels built outside the count
    tracemalloc.start()
    system.tubes(q0, p, stages, DT, n_steps, uncertainty)
    _, tubes_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    tracemalloc.start()
    system.propagate(q0, p, stages, DT, n_steps)
    _, propagate_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    steps, rows = n_steps + 1, system.n_x + system.n_u
    # X, U, the row sums (2 per tube row) and the radii: no n_gamma factor
    nominal_bytes = 8 * steps * (rows + 2 * (system.n_q + system.n_u) + system.n_q + system.n_u)
    assert tubes_peak < 1.5 * nominal_bytes + 100_000
    assert propagate_peak > 8 * steps * rows * 5  # the sensitivities: n_gamma = 5 columns


def test_tubes_whose_squares_overflow_come_from_the_rescaled_radius(kernels):
    """Bounds of 1e154 (W = 1e308): the kernel's sums of squares overflow, and the run goes through
    tube_radius's rescaled rows instead of returning inf."""
    system, q0, p, reference = kernels
    huge = st.Uncertainty([1e154] * 3, [1e154] * 2)
    tubes = system.tubes(q0, p, reference, DT, 20, huge)
    trajectory = system.propagate(q0, p, reference, DT, 20)
    with np.errstate(over="ignore"):  # what the kernel's sums of squares do
        squares = ((np.concatenate([trajectory.Pi, trajectory.Psi], axis=-1) * 1e154) ** 2)
        assert not np.isfinite(squares.sum(axis=-1)).all()
    assert np.isfinite(tubes.state).all() and tubes.state.max() > 1e154
    np.testing.assert_allclose(tubes.state, huge.state_tubes(trajectory), rtol=1e-12)
    np.testing.assert_allclose(tubes.input, huge.input_tubes(trajectory), rtol=1e-12)
