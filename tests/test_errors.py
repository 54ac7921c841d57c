"""Bad input raises errors that name the argument; divergence names the step."""

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from conftest import msd_control, msd_dynamics, msd_integrator


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(q0=[0.0, 0.0, 0.0]), ValueError, "q0 must have length 2"),
        (dict(p=[1.0, 2.0]), ValueError, "p must have length 3"),
        (dict(q0=[np.nan, 0.0]), ValueError, "q0 must be finite"),
        (dict(dt=0.0), ValueError, "dt must be a finite number > 0"),
        (dict(dt=-0.1), ValueError, "dt must be"),
        (dict(n_steps=0), ValueError, "n_steps must be an integer >= 1"),
        (dict(n_steps=2.5), TypeError, "n_steps must be an integer"),
        (dict(reference=np.zeros((11, 2))), ValueError, r"reference samples must have shape"),
        (dict(reference=lambda t: ca.vertcat(t, t)), ValueError, "reference must return a vector of length 3"),
        (dict(reference=lambda t: ca.vertcat(t, 1 / (t - 0.05), t)), ValueError, "not finite at t = 0.05"),
    ],
)
def test_propagate_rejects_bad_arguments(msd, kwargs, error, message):
    system, q0, p, reference = msd
    arguments = dict(q0=q0, p=p, reference=reference, dt=0.01, n_steps=10) | kwargs
    with pytest.raises(error, match=message):
        system.propagate(**arguments)


def test_simulate_rejects_mismatched_batches(msd):
    system, q0, p, reference = msd
    with pytest.raises(ValueError, match="batch sizes"):
        system.simulate(np.zeros((3, 2)), np.ones((2, 3)), reference, 0.01, 5)
    with pytest.raises(ValueError, match=r"p_controller must have shape \(3,\) or \(B, 3\)"):
        system.simulate(q0, p, reference, 0.01, 5, p_controller=np.ones((2, 2)))


def test_construction_rejects_wrong_sizes():
    with pytest.raises(ValueError, match="dynamics must return a vector of length 3"):
        st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=3, n_u=1, n_p=3, n_r=3,
                            controller_dynamics=msd_integrator, n_xi=1)
    with pytest.raises(ValueError, match="controller_dynamics is required"):
        st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=2, n_u=1, n_p=3, n_r=3, n_xi=1)
    with pytest.raises(ValueError, match="state_names must be 2 strings"):
        st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=2, n_u=1, n_p=3, n_r=3,
                            controller_dynamics=msd_integrator, n_xi=1, state_names=["x"])


def test_uncertainty_rejects_negative_bounds_and_wrong_sizes(msd):
    system, q0, p, reference = msd
    with pytest.raises(ValueError, match="parameter_bounds must be >= 0"):
        st.Uncertainty([0.1, -0.1, 0.0], [0.0, 0.0])
    trajectory = system.propagate(q0, p, reference, 0.01, 5)
    with pytest.raises(ValueError, match="n_p = 3"):
        st.Uncertainty([0.1], [0.0, 0.0]).state_tubes(trajectory)
    with pytest.raises(ValueError, match="system.propagate"):
        st.Uncertainty(0.1 * p, [0.0, 0.0]).state_tubes(system.simulate(q0, p, reference, 0.01, 5))


def test_a_diverging_closed_loop_names_the_step():
    # q' = q^2 from q0 = 1 blows up at t = 1: the error names the first non-finite step.
    system = st.ClosedLoopSystem(lambda q, u, p: q**2 + u, lambda q, xi, r, p: 0 * q,
                                 n_q=1, n_u=1, n_p=0, n_r=0)
    with pytest.raises(st.DivergenceError, match=r"non-finite state at step \d+ \(t = 1\.\d+ s\)") as info:
        system.propagate([1.0], [], np.zeros((301, 0)), 0.01, 300)
    assert 95 <= info.value.step <= 130
    with pytest.raises(st.DivergenceError, match="for sample 1"):
        system.simulate([[0.1], [1.0]], np.zeros((2, 0)), np.zeros((301, 0)), 0.01, 300)
