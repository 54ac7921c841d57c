"""RobustMPC (sensitube.planning.mpc) on a point mass with PID: the first plan against the
offline robust plan, the receding reference, the obstacles as data, the kernels against
CasADi, and a solver failure in flight.

The point mass m v' = u - c v in 3-D tracks a polynomial reference over its position
with a PID at the nominal (m, c); its body is the point itself. Small enough that its
kernels compile in seconds, and every check here is structural: it holds for any
closed loop.
"""

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from sensitube.planning.horizon_nlp import _CasadiRecursion
from sensitube.planning.mpc import MovingObstacle, RecedingReference, ReferencePiece, RobustMPC

P = np.array([1.0, 0.4])          # m (kg), c (N s/m)
START, GOAL = [0.0, 0.0, 1.0], [2.0, 0.0, 1.0]
DURATION, DT, HOLD = 2.0, 0.05, 0.5
OBSTACLE = np.array([1.0, 0.12, 1.0]), 0.2
U_MAX = 6.0


def dynamics(q, u, p):
    return ca.vertcat(q[3:6], (u - p[1] * q[3:6]) / p[0])


def control(q, xi, r, p):
    error, rate = r[0:3] - q[0:3], r[3:6] - q[3:6]
    return p[0] * (r[6:9] + 12.0 * error + 7.0 * rate + 9.0 * xi) + p[1] * q[3:6]


def integral(q, xi, r, p):
    return r[0:3] - q[0:3]


def body(q, p):
    return ca.reshape(q[0:3], 3, 1)


@pytest.fixture(scope="module")
def system():
    return st.ClosedLoopSystem(dynamics, control, n_q=6, n_u=3, n_p=2, n_r=9,
                               controller_dynamics=integral, n_xi=3)


def uncertainty():
    return st.Uncertainty(np.array([0.1, 0.05]), np.array([0.02, 0.02, 0.02, 0, 0, 0]))


def make_problem(system, obstacle=None, stride=1):
    reference = st.PolynomialReference(START, GOAL, DURATION, order=7, n_free=2)
    dt = DT / stride
    n_steps = int(round((DURATION + HOLD) / dt))
    problem = st.RobustTrajectoryProblem(system, reference, P, np.r_[START, 0, 0, 0],
                                         uncertainty(), dt=dt, n_steps=n_steps,
                                         sensitivity_stride=stride)
    problem.minimise(lambda q, u, p: ca.sumsqr(u))
    if obstacle is not None:
        centre, radius = obstacle
        problem.output_constraint(lambda q, p: ca.norm_2(q[0:3] - ca.DM(centre)),
                                  lower=radius, scale=0.1, name="d")
    problem.input_constraint(lower=-U_MAX, upper=U_MAX)
    return problem


def make_mpc(system, obstacles, horizon=1.0, compile=None, stride=1, **options):
    return RobustMPC(make_problem(system, stride=stride), obstacles, body, horizon=horizon,
                     replan_period=0.1, compile=compile, **options)


def fly(system, mpc, state, periods, start=1, p_plant=P):
    """Fly the nominal closed loop (plant at ``p_plant``) ``periods`` periods of 0.1 s at
    0.01 s, replanning from the exact state; returns the states at the period ends."""
    x = np.r_[START, 0, 0, 0, 0, 0, 0] if not hasattr(state, "x") else state.x
    for k in range(start, start + periods):
        t = (k - 1) * 0.1
        grid = t + np.arange(11) * 0.01
        R = state.reference.sample(np.concatenate([grid, grid[:-1] + 0.005]))
        stages = np.hstack([R[:10], R[11:], R[1:11]])
        xs, _ = system.simulate_stages(x[None], p_plant[None], P[None], stages, 0.01, 10)
        x = xs[0, -1]
        mpc.replan(state, k * 0.1, x)
    state.x = x
    return x


def test_the_first_plan_with_the_full_horizon_is_the_offline_robust_plan(system):
    """A static obstacle known at take-off and a horizon of the whole flight: the MPC's
    first plan is the robust plan of RobustTrajectoryProblem (same NLP, same solution),
    and likewise for the nominal MPC and the nominal plan."""
    offline = make_problem(system, OBSTACLE)
    horizon = offline.n_steps * DT
    for robust in (True, False):
        plan = offline.solve(robust=robust)
        mpc = RobustMPC(make_problem(system), [MovingObstacle(*OBSTACLE)], body,
                        horizon=horizon, replan_period=0.1, free=(0, 1, 2), robust=robust)
        first = mpc.start().records[0]
        assert plan.converged and first.status == "Solve_Succeeded"
        np.testing.assert_allclose(first.coefficients, plan.coefficients, atol=1e-7)
        assert first.margin >= -1e-7
    assert plan.nominal_margin > -1e-7


def test_the_first_plan_is_the_offline_reference(system):
    """Anchored at 0 from rest, a plan is the PolynomialReference with its coefficients."""
    mpc = make_mpc(system, [MovingObstacle(*OBSTACLE)])
    state = mpc.start()
    piece = state.reference.pieces[0]
    offline = mpc.problem.reference.with_coefficients(piece.free)
    times = np.linspace(-0.2, DURATION + 0.3, 57)
    np.testing.assert_allclose(state.reference.sample(times), offline.sample(times), atol=1e-12)


def test_replanning_keeps_the_reference_smooth_and_warm_starts_exactly(system):
    """Every accepted plan takes over the flown reference's value, rate and acceleration
    at its anchor, ends at the goal at rest, and the warm start re-expresses the flown
    plan exactly (the same polynomial on the new interval)."""
    mpc = make_mpc(system, [MovingObstacle(*OBSTACLE)])
    state = mpc.start()
    fly(system, mpc, state, 6)
    pieces = state.reference.pieces
    assert len(pieces) == 7
    for before, after in zip(pieces[:-1], pieces[1:]):
        at = after.start_time
        np.testing.assert_allclose(after.pose([at]), before.pose([at]), atol=1e-9)
        np.testing.assert_allclose(after.pose([after.arrival])[0, :3], GOAL, atol=1e-12)
        np.testing.assert_allclose(after.pose([after.arrival])[0, 3:], 0.0, atol=1e-9)
    last = pieces[-1]
    anchor = last.start_time + 0.1
    boundary = state.reference.pose([anchor])[0]
    warm = mpc._piece(boundary, anchor, last.arrival,
                      mpc._warm_coefficients(state.reference, boundary, anchor, last.arrival))
    times = np.linspace(anchor, last.arrival + 0.2, 31)
    np.testing.assert_allclose(warm.pose(times), last.pose(times), atol=1e-9)


@pytest.mark.parametrize("stride", [1, 2])
def test_the_kernels_give_the_casadi_values_and_jacobians(system, stride):
    """The horizon NLP with the state, the reference and the obstacle centres as data:
    the compiled tangent kernels and the CasADi recursion, both of the traced step (the
    horizon's steps are small: the RK4-stage kernels of the offline planner would only
    change the flights' rounding), agree to rounding (also with the sensitivities on a
    grid twice as coarse as the constraints')."""
    obstacle = MovingObstacle([1.2, 0.6, 1.0], 0.2, velocity=[0.0, -0.3, 0.1])
    results = []
    for compile in (True, False):
        mpc = make_mpc(system, [obstacle], compile=compile, stride=stride)
        state = mpc.start()
        fly(system, mpc, state, 3)
        nlp = mpc.nlp()
        assert isinstance(nlp._sensitivities[1], _CasadiRecursion) != compile
        if compile:  # the traced step in the kernels too (the offline planner stages it)
            assert not nlp._sensitivities[1].staged and not nlp._nominal[1].staged
        z = state.z + 0.01
        results.append(nlp.evaluate(z))
    for key in ("cost", "gradient", "slacks", "jacobian", "radii"):
        np.testing.assert_allclose(results[0][key], results[1][key], rtol=1e-9, atol=1e-9)


def test_obstacle_rows_follow_the_moving_centre_and_appear_when_known(system):
    """The NLP's obstacle rows are the distance to the centre predicted along the
    velocity minus the radius and the tube; before ``appears_at`` they are parked far."""
    obstacle = MovingObstacle([1.2, 0.8, 1.0], 0.2, velocity=[0.0, -0.5, 0.0], appears_at=0.25)
    mpc = make_mpc(system, [obstacle])
    state = mpc.start()
    assert state.records[0].known_obstacles == 0
    x = fly(system, mpc, state, 2)          # replans at 0.1 and 0.2: unknown
    assert [r.known_obstacles for r in state.records] == [0, 0, 0]
    nlp = mpc.nlp()
    assert nlp.evaluate(state.z)["slacks"][-1].min() > 100.0
    x = fly(system, mpc, state, 1, start=3)  # at 0.3 s: known
    assert state.records[-1].known_obstacles == 1
    evaluation = nlp.evaluate(state.z)
    prediction = mpc.predict(0.3, state.records[-1].measured_state,
                             mpc.reference_at(state, state.records[-1]))
    centres = obstacle.centre_at(prediction["t"])
    distance = np.linalg.norm(prediction["x"][:, :3] - centres, axis=1)
    rows = evaluation["slacks"][-1] + evaluation["radii"][-1]  # without the tube
    assert state.records[-1].accepted  # so the prediction flies the NLP's plan at state.z
    np.testing.assert_allclose(rows, distance - obstacle.radius, atol=1e-9)


def test_an_injected_solver_failure_keeps_the_robot_on_the_previous_plan(system, monkeypatch):
    """A solve that errs is counted and changes nothing: the flown reference is the
    previous plan, which the robot keeps flying to the goal; the next period replans."""
    mpc = make_mpc(system, [MovingObstacle(*OBSTACLE)])
    state = mpc.start()
    fly(system, mpc, state, 3)
    pieces = state.reference.pieces
    times = np.linspace(0.3, DURATION + HOLD, 41)
    before = state.reference.sample(times)

    def broken(*args, **kwargs):
        raise RuntimeError("Error in Function::call for 'mpc_rti_robust' [IpoptInterface]")

    monkeypatch.setattr(mpc, "_run", broken)
    fly(system, mpc, state, 1, start=4)
    record = state.records[-1]
    assert record.failed and not record.accepted and record.reason == "solver"
    assert state.failed_solves == 1
    assert state.reference.pieces == pieces
    np.testing.assert_array_equal(state.reference.sample(times), before)
    monkeypatch.undo()
    x = fly(system, mpc, state, 2, start=5)
    assert state.records[-1].accepted and state.failed_solves == 1
    assert len(state.reference.pieces) == len(pieces) + 2


def test_an_overrun_counts_as_failed(system):
    """A replanning over its CPU budget is not flown."""
    mpc = make_mpc(system, [MovingObstacle(*OBSTACLE)], budget_s=1e-6)
    state = mpc.start()
    fly(system, mpc, state, 2)
    assert [r.reason for r in state.records[1:]] == ["overrun", "overrun"]
    assert state.failed_solves == 2 and len(state.reference.pieces) == 1


def test_bad_arguments_are_named(system):
    problem = make_problem(system)
    with pytest.raises(ValueError, match="horizon"):
        RobustMPC(problem, [], body, horizon=0.33, replan_period=0.1)
    with pytest.raises(ValueError, match="replan_period"):
        RobustMPC(problem, [], body, horizon=0.5, replan_period=1.0)
    with pytest.raises(ValueError, match="free"):
        RobustMPC(problem, [], body, horizon=0.5, replan_period=0.1, free=(5,))
    with pytest.raises(TypeError, match="MovingObstacle"):
        RobustMPC(problem, [(1, 2, 3)], body, horizon=0.5, replan_period=0.1)
    with pytest.raises(ValueError, match="appears_at"):
        MovingObstacle([0, 0, 0], 1.0, appears_at=-1.0)
    strided = st.RobustTrajectoryProblem(system, problem.reference, P, problem.q0,
                                         uncertainty(), dt=DT, n_steps=50, sensitivity_stride=2)
    with pytest.raises(ValueError, match="sensitivity steps"):
        RobustMPC(strided, [MovingObstacle(*OBSTACLE)], body, horizon=0.55, replan_period=0.1)


def test_a_receding_reference_flies_each_piece_from_its_start():
    A = np.zeros((1, 8))
    first = ReferencePiece(0.0, 1.0, A + np.eye(1, 8, 0), np.zeros((1, 2)))
    second = ReferencePiece(0.5, 1.0, A + 2 * np.eye(1, 8, 0), np.zeros((1, 2)))
    reference = RecedingReference([first], None, 3).with_piece(second)
    np.testing.assert_array_equal(reference.pose([0.0, 0.49, 0.5, 3.0])[:, 0], [1, 1, 2, 2])


def test_order_two_offsets_are_the_second_order_tubes_of_the_library(system):
    """With tube_order = 2 the first plan iterates the offsets to their fixed point, and
    they are the order-2 term of Uncertainty's tubes (inputs and the obstacle distance)
    along it, from propagate(order=2); in flight each solve takes one more step."""
    base = make_problem(system)
    problem = st.RobustTrajectoryProblem(system, base.reference, P, base.q0, uncertainty(),
                                         dt=DT, n_steps=base.n_steps, tube_order=2)
    problem.minimise(lambda q, u, p: ca.sumsqr(u))
    problem.input_constraint(lower=-U_MAX, upper=U_MAX)
    obstacle = MovingObstacle(*OBSTACLE)
    mpc = RobustMPC(problem, [obstacle], body, horizon=1.0, replan_period=0.1)
    state = mpc.start()
    assert state.records[0].margin > -1e-6
    N = mpc.n_steps
    reference = base.reference.with_coefficients(state.reference.pieces[0].free)
    trajectory = system.propagate(base.q0, P, reference, DT, N, order=2, parameters=[0, 1],
                                  initial_states=[0, 1, 2])
    u = uncertainty()
    inputs = u.input_tubes(trajectory, order=2) - u.input_tubes(trajectory)
    distance = st.output_sensitivity(trajectory,
                                     lambda q, p: ca.norm_2(q[0:3] - ca.DM(obstacle.centre)))
    distances = u.output_tubes(distance, order=2) - u.output_tubes(distance)
    offsets = state.offsets.reshape(N, -1)  # rows: u >= lower (3), u <= upper (3), d (1)
    np.testing.assert_allclose(offsets[:, 0:3], inputs[1:], atol=1e-12)
    np.testing.assert_allclose(offsets[:, 3:6], inputs[1:], atol=1e-12)
    np.testing.assert_allclose(offsets[:, 6], distances[1:, 0], atol=1e-12)
    assert inputs.max() > 1e-4 and distances.max() > 1e-6
    fly(system, mpc, state, 2)
    assert all(r.accepted for r in state.records)
    assert not np.array_equal(state.offsets, offsets.reshape(-1))


def test_order_two_hessians_through_the_kernel_are_casadis(system):
    """The horizon's signal Hessians (inputs, obstacle distance) from the pair kernel and
    each node's chain rule equal CasADi's forward-over-forward AD of the horizon."""
    base = make_problem(system)
    problem = st.RobustTrajectoryProblem(system, base.reference, P, base.q0, uncertainty(),
                                         dt=DT, n_steps=base.n_steps, tube_order=2)
    problem.minimise(lambda q, u, p: ca.sumsqr(u))
    problem.input_constraint(lower=-U_MAX, upper=U_MAX)
    obstacle = MovingObstacle(OBSTACLE[0], OBSTACLE[1], velocity=[0.0, -0.3, 0.0])
    mpc = RobustMPC(problem, [obstacle], body, horizon=1.0, replan_period=0.1)
    state = mpc.start()
    z = state.reference.pieces[0].free[mpc.free].reshape(-1)
    kernel, casadi = (mpc._horizon_hessians(z, kernel=k) for k in (True, False))
    assert kernel.shape == casadi.shape and np.abs(casadi).max() > 1e-3
    np.testing.assert_allclose(kernel, casadi, rtol=1e-9, atol=1e-12 * np.abs(casadi).max())
