r"""The MPC study (``sensitube mpc``): perturbed robots fly the whole receding-horizon loop.

What it does
------------
1. The problem: the robot's closed loop with W_residual as parameters, the nominal
   parameters, the experiment uncertainty with the state estimate as the initial-state
   set (:class:`~sensitube.studies.mpc_config.MPCUncertaintyConfig`), the nominal start,
   the planner's grid ``dt``, the running cost :data:`MPC_COST` (the propeller power of
   Sect. VI, :func:`~sensitube.studies.plan_problem.propeller_power`, for every robot
   the study flies, docs/mpc.md says why), the
   input limits, and the rest-to-rest reference of order 7 with two free shapes per
   coordinate mapped by :meth:`Robot.reference_output`: one
   :class:`~sensitube.RobustTrajectoryProblem`, and on it two
   :class:`~sensitube.planning.mpc.RobustMPC` with the scenario's obstacles and the
   robot's body points: the robust MPC and the nominal MPC (α = 0).
2. ``samples`` perturbed robots, drawn once from the uncertainty set (seeded, as every
   study: :func:`~sensitube.core.campaign.sample_deviations`): the plant's mass and its
   initial position; the truth model (:func:`~sensitube.robots.truths.truth_model`: motor
   lag, drag, a constant wrench) replaces W_residual. Each robot flies the whole loop
   twice, once with each MPC: every ``replan_period`` the planner gets the truth's
   state (:meth:`TruthPlant.measured`) with a position error drawn uniformly in
   ``± state_estimate`` (each run and period its own, seeded) and the controller's state,
   and the robot flies the accepted plan at ``verification_dt``.
3. Counts on the nonlinear runs, at every ``verification_dt``: a *collision* is a run
   with a body point closer to an obstacle that exists (after its ``appears_at``) than
   ``r_obs + r_body``; an *input-limit violation* a run whose commanded inputs leave the
   limits; a run *reaches the goal* when its position ends within ``goal_tolerance``.
   Solve times are those of every in-flight replanning (the first plan, solved before
   take-off, is reported apart).

With a ``scheduler`` the runs go to a dask cluster in batches of ``batch_size``
(:func:`sensitube.core._distributed.iterate_batches`, the other studies' machinery):
each worker builds the problem and compiles (or loads) the kernels once, and results
come back as in-process.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np

from ..core.campaign import Perturbations, sample_deviations
from ..core.uncertainty import Uncertainty
from ..planning.mpc import MovingObstacle, RecedingReference, RobustMPC
from ..planning.polynomial import PolynomialReference
from ..planning.problem import RobustTrajectoryProblem
from .execution import ExecutionOptions, check_robot_argument, execution_options
from .mpc_config import MPCConfig

__all__ = ["MPC_COST", "MPCConfig", "MPCSetup", "Flight", "MPCResult", "run_mpc", "fly", "fly_rows",
           "count_flights", "benchmark_mpc"]

#: Flights kept whole (states, records) for the figures and the replay, per MPC.
KEPT_FLIGHTS = 3


# --------------------------------------------------------------------------- the setup
def _robot_of(config: MPCConfig):
    from ..robots import get_robot

    robot = get_robot(config.robot.as_dict())
    return robot.with_poles(config.controller.position_pole, config.controller.attitude_pole)


#: The running cost of both MPCs, for every robot in :data:`~sensitube.studies.mpc_config.
#: ROBOTS`: the propeller power :math:`\sum_i k_{\tau,i}\,\omega_i^3` (W) of Sect. VI.
#: Not the quadrotor's plan-study cost, the squared speed: a rest-to-rest move of fixed
#: duration minimises :math:`\int\|\dot p\|^2` by accelerating and braking as hard as
#: the constraints allow, so its plans ride the (tightened) input limits through the
#: whole deceleration, where the truth's motor lag, which the tubes do not cover, took
#: 2 of 10 runs below the rotors' lower limit (docs/mpc.md, "The quadrotor").
MPC_COST = "propeller_power"


def _running_cost(robot, system):
    """:data:`MPC_COST` of ``system``, ``robot``'s closed loop
    (:func:`~sensitube.studies.plan_problem.running_cost`)."""
    from .plan_problem import running_cost

    return running_cost(system, robot, MPC_COST)


def _residual_bounds(config: MPCConfig, robot) -> tuple[np.ndarray, str]:
    """The W_residual bounds of the scenario, or those the residual study identifies on
    the robot's truth model (:func:`~sensitube.studies.residual.identified_residual_bounds`;
    the case study's robot's are the plan study's)."""
    if config.uncertainty.residual_wrench is not None:
        return np.array(config.uncertainty.residual_wrench), "scenario"
    from .residual import identified_residual_bounds

    return identified_residual_bounds(config.seed, robot)


def uncertainty_of(config: MPCConfig, robot) -> tuple[Uncertainty, dict]:
    """The experiment set: the mass, W_residual (appended after the robot's parameters,
    the layout of ``make_system(residual=True)``) and the state estimate's bound on each
    initial-position component."""
    preset = {key: 0.0 for key in robot.uncertainty_preset}
    base = robot.uncertainty(**{**preset, "mass": config.uncertainty.mass,
                                "initial_position": config.state_estimate})
    bounds, source = _residual_bounds(config, robot)
    uncertainty = Uncertainty(np.concatenate([base.parameter_bounds, bounds]),
                              base.initial_state_bounds)
    return uncertainty, {"mass_fraction": config.uncertainty.mass,
                         "state_estimate_m": config.state_estimate,
                         "residual_wrench": [float(b) for b in bounds],
                         "residual_wrench_source": source}


@dataclass
class MPCSetup:
    """Everything a flight needs, built from a checked :class:`MPCConfig`: the robot, the
    nominal closed loop (with W_residual), its truth, the uncertainty, the problem and
    the two MPCs. Pickles as its configuration (a dask worker rebuilds the rest, loading
    the kernels from its cache)."""

    config: MPCConfig

    def __post_init__(self):
        config = self.config
        self.robot = robot = _robot_of(config)
        from ..robots.truths import truth_model

        self.truth = truth_model(robot)
        self.system = robot.make_system(residual=True)
        self.truth_system = self.truth.closed_loop(robot)
        self.p = robot.nominal_parameters(residual=True)
        self.p_robot = robot.nominal_parameters()
        self.uncertainty, self.uncertainty_info = uncertainty_of(config, robot)
        self.q0 = robot.initial_state(config.start)
        lower, upper = robot.input_bounds()
        if config.input_limits is not None:
            lower = np.full(self.system.n_u, config.input_limits[0])
            upper = np.full(self.system.n_u, config.input_limits[1])
        self.input_limits = (np.asarray(lower, dtype=float), np.asarray(upper, dtype=float))
        reference = PolynomialReference(config.start, config.goal, config.duration, order=7,
                                        n_free=2, output=robot.reference_output)
        stride = int(round(config.sensitivity_dt / config.dt))
        n_steps = stride * int(round(config.flight_time / config.sensitivity_dt))
        problem = RobustTrajectoryProblem(self.system, reference, self.p, self.q0,
                                          self.uncertainty, dt=config.dt, n_steps=n_steps,
                                          sensitivity_stride=stride,
                                          tube_order=config.tube_order)
        problem.minimise(_running_cost(robot, self.system))
        back_off = config.input_margin * float(np.abs(self.input_limits[1]).max())
        problem.input_constraint(lower=self.input_limits[0] + back_off,
                                 upper=self.input_limits[1] - back_off,
                                 epsilon=1.0 if robot.input_unit == "rad^2/s^2" else 1e-6,
                                 scale=float(np.abs(self.input_limits[1]).max()))
        self.problem = problem
        self.obstacles = tuple(MovingObstacle(o.centre, o.radius, o.velocity, o.appears_at)
                               for o in config.obstacle)
        common = dict(horizon=config.horizon, replan_period=config.replan_period,
                      body_radius=config.body_radius, max_iter=config.solver.max_iter,
                      budget_s=config.solver.budget_s)
        n_robot = self.p_robot.size

        def body_points(q, p):  # the robot's own parameters, without W_residual
            return robot.body_points(q, p[:n_robot])

        self.mpcs = {name: RobustMPC(problem, self.obstacles, body_points,
                                     robust=name == "robust", **common)
                     for name in ("robust", "nominal")}
        q = ca.SX.sym("q", self.system.n_q)
        points = ca.SX(body_points(q, ca.DM(self.p)))
        self._points = ca.Function("body_points", [q], [ca.vec(points)])
        self.n_points = int(points.shape[1])

    def __getstate__(self):
        return {"config": self.config}

    def __setstate__(self, state):
        self.config = state["config"]
        self.__post_init__()

    def body_points(self, q: np.ndarray) -> np.ndarray:
        """World positions ``(K, 3, k)`` of the body points along robot states ``(K, n_q)``."""
        values = np.array(self._points.map(q.shape[0])(q.T)).T
        return values.reshape(q.shape[0], self.n_points, 3).transpose(0, 2, 1)

    def clearances(self, t: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``(K, n_obs)``: the smallest body-point distance to each obstacle minus ``r_obs +
        r_body`` along robot states ``q (K, n_q)`` at ``t``; ``inf`` before it appears."""
        points = self.body_points(q)
        out = np.full((t.size, len(self.obstacles)), np.inf)
        for i, obstacle in enumerate(self.obstacles):
            distance = np.linalg.norm(points - obstacle.centre_at(t)[:, :, None], axis=1).min(axis=1)
            exists = t >= obstacle.appears_at - 1e-12
            out[exists, i] = (distance - obstacle.radius - self.config.body_radius)[exists]
        return out

    def position(self, q: np.ndarray) -> np.ndarray:
        rows = self.robot.position_rows
        return q[..., rows]


_SETUPS: dict = {}


def _setup(config: MPCConfig) -> MPCSetup:
    """One :class:`MPCSetup` per configuration and thread (the kernels and solvers are
    built once; an MPC's solvers and data are not shared between threads, so a dask
    worker with several threads builds one per thread)."""
    import json
    import threading

    key = (json.dumps(config.as_dict(), sort_keys=True), threading.get_ident())
    if key not in _SETUPS:
        _SETUPS[key] = MPCSetup(config)
    return _SETUPS[key]


# --------------------------------------------------------------------------- one flight
@dataclass(frozen=True)
class Flight:
    """One perturbed robot flown by one MPC, on the verification grid ``t (K+1,)``:
    ``position (K+1, 3)``, ``clearance (K+1, n_obs)`` (m; ``inf`` before an obstacle
    exists), the commanded inputs' extremes ``u_min``/``u_max`` over the flight and
    ``input_violation``, ``final_error`` (m from the goal's position at the end), and
    per replanning ``solve_s``, ``solve_cpu_s``, ``failed``, ``accepted`` and ``reason``
    (the first plan left out); ``states (K+1, n_q)`` and the MPC's ``records`` and
    ``reference`` only for the flights kept for the figures."""

    index: int
    t: np.ndarray
    position: np.ndarray
    clearance: np.ndarray
    u_min: float
    u_max: float
    input_violation: bool
    final_error: float
    solve_s: np.ndarray
    solve_cpu_s: np.ndarray
    failed: np.ndarray
    infeasible_flown: int
    states: np.ndarray | None = None
    inputs: np.ndarray | None = None
    records: list | None = None
    reference: RecedingReference | None = None

    @property
    def collided(self) -> bool:
        return bool(np.min(self.clearance) < 0.0)


def _estimate_errors(config: MPCConfig, index: int, count: int, rows: int) -> np.ndarray:
    """The position errors ``(count, rows)`` of run ``index``'s state estimates, uniform
    in ``± state_estimate`` (a stream of its own per run and seed)."""
    rng = np.random.default_rng([config.seed, index, 0x5EED])
    return config.state_estimate * rng.uniform(-1.0, 1.0, (count, rows))


def fly(setup: MPCSetup, name: str, index: int, d_q0: np.ndarray, d_p: np.ndarray,
        keep: bool = False) -> Flight:
    """Run ``index`` (initial-state deviation ``d_q0``, plant-parameter deviation ``d_p``
    of the robot's parameters) flown by the MPC ``name`` (``"robust"`` or
    ``"nominal"``) on the truth model: the module docstring's step 2."""
    config, mpc, truth = setup.config, setup.mpcs[name], setup.truth
    system, plant = setup.system, setup.truth_system
    dt, per = config.verification_dt, int(round(config.replan_period / config.verification_dt))
    periods = config.periods
    state = mpc.start()
    q0 = setup.q0 + d_q0
    x = np.concatenate([truth.initial_state(setup.robot, q0[None])[0], np.zeros(system.n_xi)])
    p_plant = (setup.p_robot + d_p)[None]
    p_control = setup.p_robot[None]
    errors = _estimate_errors(config, index, periods, 3)
    rows = setup.robot.position_rows
    n_truth = plant.n_q
    grid, mid = np.arange(per + 1) * dt, np.arange(per) * dt + dt / 2
    states, inputs = [], []
    for k in range(periods):
        t = k * config.replan_period
        if k > 0 and mpc.replans_at(t):
            measured = truth.measured(x[:n_truth])
            measured = np.array(measured, dtype=float, copy=True)
            measured[rows] += errors[k]
            mpc.replan(state, t, np.concatenate([measured, x[n_truth:]]))
        R = state.reference.sample(np.concatenate([grid + t, mid + t]))
        stages = np.hstack([R[:per], R[per + 1:], R[1:per + 1]])
        xs, us = plant.simulate_stages(x[None], p_plant, p_control, stages, dt, per)
        states.append(xs[0, :-1])
        inputs.append(us[0, :-1])
        x = xs[0, -1]
    states.append(x[None])
    # the input at the last time: the controller at the final state
    last = np.array(plant.control_law(x[:plant.n_x], state.reference.sample(
        [periods * config.replan_period])[0], p_control[0])).reshape(1, -1)
    inputs.append(last)
    X, U = np.vstack(states), np.vstack(inputs)
    q = np.asarray(truth.measured(X[:, :n_truth]))
    t = np.arange(X.shape[0]) * dt
    lower, upper = setup.input_limits
    records = state.records[1:]
    return Flight(
        index=index, t=t, position=setup.position(q), clearance=setup.clearances(t, q),
        u_min=float(U.min()), u_max=float(U.max()),
        input_violation=bool(np.any(U < lower) or np.any(U > upper)),
        final_error=float(np.linalg.norm(setup.position(q[-1]) - np.asarray(config.goal)[:3])),
        solve_s=np.array([r.solve_s for r in records]),
        solve_cpu_s=np.array([r.solve_cpu_s for r in records]),
        failed=np.array([r.failed for r in records], dtype=bool),
        infeasible_flown=int(sum(r.accepted and r.margin < -mpc.feasibility_tol
                                 for r in records)),
        states=q if keep else None, inputs=U if keep else None,
        records=list(state.records) if keep else None,
        reference=state.reference if keep else None)


#: One MPC task at a time in a process: CasADi builds one graph at a time, and IPOPT's
#: MUMPS is not thread-safe (two threads of one dask worker crashed the process). A
#: cluster's parallelism for this study is its worker processes.
_ONE_TASK = threading.Lock()


def fly_rows(setup, q0, p, p_controller, variant, dt, n_steps, offset):
    """A dask task: the runs ``offset ..`` (rows of ``q0`` the initial-state deviations,
    of ``p`` the plant-parameter deviations) flown by the MPC ``variant[0]`` (1: robust,
    0: nominal); the signature of :func:`sensitube.core._distributed.iterate_batches`'
    ``run_batch`` (``p_controller``, ``dt`` and ``n_steps`` unused). The tasks of one
    process run one at a time (:data:`_ONE_TASK`)."""
    name = "robust" if float(np.asarray(variant).reshape(-1)[0]) > 0.5 else "nominal"
    with _ONE_TASK:
        setup = setup if isinstance(setup, MPCSetup) else _setup(setup)
        return [fly(setup, name, offset + i, q0[i], p[i], keep=offset + i < KEPT_FLIGHTS)
                for i in range(len(q0))]


def _campaign(setup: MPCSetup, name: str, d_q0, d_p, scheduler=None,
              advance=lambda n: None) -> list:
    """Every run flown by the MPC ``name``, in run order."""
    count = d_q0.shape[0]
    if not scheduler:
        flights = []
        for i in range(count):
            flights.append(fly(setup, name, i, d_q0[i], d_p[i], keep=i < KEPT_FLIGHTS))
            advance(1)
        return flights
    from ..core._distributed import iterate_batches

    size = setup.config.batch_size
    bounds = [(i, min(i + size, count)) for i in range(0, count, size)]
    runs = Perturbations(d_q0, d_p, d_p)
    flights = []
    variant = np.array([1.0 if name == "robust" else 0.0])
    for _, batch in iterate_batches(fly_rows, setup.config, runs, bounds, variant, 0.0, 0,
                                    advance, scheduler):
        flights.extend(batch)
    return flights


def _times(values: np.ndarray) -> dict:
    values = 1e3 * np.asarray(values, dtype=float)
    if values.size == 0:
        return {"median": None, "p90": None, "p99": None, "max": None}
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90)),
            "p99": float(np.percentile(values, 99)), "max": float(values.max())}


def count_flights(flights: list, goal_tolerance: float) -> dict:
    """The counts of ``summary.json`` for one MPC's flights (module docstring, step 3)."""
    solve = np.concatenate([f.solve_s for f in flights]) if flights else np.zeros(0)
    cpu = np.concatenate([f.solve_cpu_s for f in flights]) if flights else np.zeros(0)
    failed = np.concatenate([f.failed for f in flights]) if flights else np.zeros(0, bool)
    clearance = np.array([f.clearance.min() for f in flights])
    return {
        "runs": len(flights),
        "collisions": int(sum(f.collided for f in flights)),
        "input_limit_violations": int(sum(f.input_violation for f in flights)),
        "min_clearance_m": float(clearance.min()) if clearance.size else None,
        "solve_ms": _times(solve),
        "solve_cpu_ms": _times(cpu),
        "failed_solves": int(failed.sum()),
        "runs_with_failed_solves": int(sum(bool(f.failed.any()) for f in flights)),
        "replannings": int(solve.size),
        "infeasible_plans_flown": int(sum(f.infeasible_flown for f in flights)),
        "reached_goal": int(sum(f.final_error <= goal_tolerance for f in flights)),
        "max_final_error_m": float(max(f.final_error for f in flights)) if flights else None,
        "input_min": float(min(f.u_min for f in flights)) if flights else None,
        "input_max": float(max(f.u_max for f in flights)) if flights else None,
    }


# --------------------------------------------------------------------------- the study
@dataclass(frozen=True)
class MPCResult:
    """The outcome of :func:`run_mpc`: the configuration, the setup, the flights of each
    MPC (``flights["robust"]``, ``flights["nominal"]``, run order; the first
    :data:`KEPT_FLIGHTS` with their states and records), the first plans' records and
    the counts (``entries``). :meth:`summary` is ``summary.json``."""

    config: MPCConfig
    setup: MPCSetup
    flights: dict
    first_plans: dict
    entries: dict
    timing_s: dict

    def summary(self) -> dict:
        """The content of ``summary.json``: each MPC's counts, the problem, the
        uncertainty, the controller, the truth model and
        :func:`~sensitube.report.output.run_metadata`."""
        from ..report.output import run_metadata, to_jsonable

        config, setup = self.config, self.setup
        summary = {"horizon": config.horizon, "replan_period": config.replan_period,
                   **{name: dict(entry) for name, entry in self.entries.items()}}
        for name, record in self.first_plans.items():
            summary[name]["first_plan"] = {
                "solve_s": record.solve_s, "iterations": record.iterations,
                "status": record.status, "margin": record.margin}
        summary["robot"] = setup.robot.name
        summary["tube_order"] = config.tube_order
        summary["problem"] = {
            "start": list(config.start), "goal": list(config.goal),
            "duration_s": config.duration, "hold_s": config.hold, "dt_s": config.dt,
            "verification_dt_s": config.verification_dt, "horizon_steps":
                setup.mpcs["robust"].n_steps,
            "free_coefficients": setup.mpcs["robust"].n_z, "cost": MPC_COST,
            "obstacles": [o.as_dict() for o in config.obstacle],
            "body_radius_m": config.body_radius, "body_points": setup.n_points,
            "input_limits": [float(setup.input_limits[0].min()),
                             float(setup.input_limits[1].max())],
            "input_limits_unit": setup.robot.input_unit,
            "kept_sensitivity_columns": int(setup.problem.columns.size),
            "solver": {"max_iter": config.solver.max_iter,
                       "budget_s": setup.mpcs["robust"].budget_s,
                       "budget_clock": "CPU time of the replanning thread"},
        }
        summary["uncertainty"] = setup.uncertainty_info
        summary["controller"] = {**config.controller.as_dict(),
                                 "gains": asdict(setup.robot.gains)}
        summary["truth_model"] = setup.truth.as_dict()
        summary.update(run_metadata(config.as_dict(), config.seed, self.timing_s))
        return to_jsonable(summary)

    def headline_rows(self) -> list[tuple[str, str]]:
        """``(MPC, result)`` for each MPC: collisions, input-limit violations and the runs
        that reached the goal."""
        return [(name, f"collisions {e['collisions']}/{e['runs']}, input-limit violations "
                       f"{e['input_limit_violations']}/{e['runs']}, reached the goal "
                       f"{e['reached_goal']}/{e['runs']}")
                for name, e in ((name, self.entries[name]) for name in ("robust", "nominal"))]


def run_mpc(config: MPCConfig | None = None, robot=None, out=None, *,
            execution: ExecutionOptions | None = None, quiet: bool = False,
            scheduler=None) -> MPCResult:
    """The study of the module docstring for a :class:`MPCConfig` (checked for its
    robot). ``robot``, when given, must be the robot of ``config.robot`` (the flights are
    rebuilt from the configuration, on a dask worker too): it is checked, not flown as
    such. With ``out`` (a folder) it writes the figures, ``report.html`` and
    ``summary.json`` through a staged folder. ``execution`` holds the run options
    (:class:`~sensitube.studies.execution.ExecutionOptions`; ``quiet=`` and
    ``scheduler=`` are still taken, with a :class:`DeprecationWarning`). Returns the
    :class:`MPCResult`."""
    from ..report.output import Stopwatch, staged_output, write_json
    from .progress import progress

    execution = execution_options(execution, "mpc", quiet=quiet, scheduler=scheduler)
    check_robot_argument(robot, "mpc")
    quiet, scheduler = execution.silent, execution.scheduler
    config = execution.applied_to(MPCConfig() if config is None else config)
    own = _robot_of(config)
    if robot is not None and robot.name != own.name:
        raise ValueError(f"robot: run_mpc flies the robot of config.robot ({own.name!r}), "
                         f"not {robot.name!r}: name it in the configuration's [robot] table")
    config = config.checked(own)
    watch = Stopwatch()
    with watch("build"):
        setup = _setup(config)
    first_plans = {}
    with watch("first_plans"):
        for name, mpc in setup.mpcs.items():
            first_plans[name] = mpc.start().records[0]
    d_p, d_q0 = sample_deviations(setup.uncertainty, np.random.default_rng(config.seed),
                                  config.samples)
    d_p = d_p[:, :setup.p_robot.size]  # the truth has its own residual
    flights = {}
    for name in ("robust", "nominal"):
        with progress(f"mpc: {name} MPC, flights", config.samples, quiet) as advance, \
                watch(f"{name}_flights"):
            flights[name] = _campaign(setup, name, d_q0, d_p, scheduler, advance)
    entries = {name: count_flights(flights[name], config.goal_tolerance)
               for name in flights}
    result = MPCResult(config=config, setup=setup, flights=flights, first_plans=first_plans,
                       entries=entries, timing_s=watch.times)
    if out is not None:
        from ..report.mpc import write_mpc_report

        with staged_output(out) as folder:
            with watch("figures"):
                write_mpc_report(result, folder)
            write_json(folder / "summary.json", result.summary())
    return result


def benchmark_mpc(config: MPCConfig | None = None, flights: int = 3) -> dict:
    """Solve times of the robust MPC (and the nominal one) on ``flights`` perturbed runs
    of a configuration (default: the study's default scenario): every in-flight
    replanning's wall and CPU time, ``{median, p90, p99, max}`` in ms, with the machine's
    load. ``sensitube bench`` reports it."""
    import os

    config = (MPCConfig() if config is None else config)
    config = config.checked(_robot_of(config))
    began = time.perf_counter()
    setup = _setup(config)
    for mpc in setup.mpcs.values():
        mpc.start()
    build_s = time.perf_counter() - began
    d_p, d_q0 = sample_deviations(setup.uncertainty, np.random.default_rng(config.seed), flights)
    d_p = d_p[:, :setup.p_robot.size]
    figures = {"build_s": build_s, "flights": flights, "horizon_s": config.horizon,
               "replan_period_s": config.replan_period, "robot": setup.robot.name}
    for name in ("robust", "nominal"):
        runs = [fly(setup, name, i, d_q0[i], d_p[i]) for i in range(flights)]
        entry = count_flights(runs, config.goal_tolerance)
        figures[name] = {"solve_ms": entry["solve_ms"], "solve_cpu_ms": entry["solve_cpu_ms"],
                         "replannings": entry["replannings"],
                         "failed_solves": entry["failed_solves"],
                         "collisions": entry["collisions"]}
    if hasattr(os, "getloadavg"):
        figures["load_average_1min"] = round(os.getloadavg()[0], 2)
    return figures
