r"""The plan study of ``sensitube plan`` for every robot (paper Sect. VI, eqs. 25-27,
Fig. 5): :func:`run_plan` takes a configuration and a robot and returns its result.

Both plans of the study, the nominal TO (``robust=False``) and the robust one (its
constraints tightened by the tubes), solve problem (25) of
:mod:`sensitube.studies.plan_problem` for the robot; each is then re-evaluated with its
tubes, flown by perturbed closed loops drawn from the uncertainty set, and checked at the
adversarial worst case of its tightest distance rows
(:func:`sensitube.planning.worst_case.adversarial_check`). A run *violates* when a body
point ever comes closer to the obstacle's centre than :math:`r_{obs} + r_{body}`.

The configuration picks the study's shape:

* a :class:`~sensitube.studies.plan_config.PlanConfig` (the robot whose plan cost is the
  propeller power, :func:`~sensitube.studies.plan_problem.plan_cost`; by default the
  case study's): the energy-optimal plan with its constraints on ``dt`` and its
  sensitivities on ``sensitivity_dt``, re-evaluated and flown on ``verification_dt``,
  also on the robot's truth model when it has one (``mc_truth``), and optionally the
  plans of other uncertainty sets (``by_set``,
  :func:`~sensitube.studies.plan_problem.plans_by_set`): :class:`PlanResult`;
* a :class:`~sensitube.studies.plan_config.RobotPlanConfig` (any other robot, whose
  defaults are its :class:`~sensitube.studies.plan_config.PlanSetting`): the plan of the
  squared pose speed, checked on its grid and, when asked (``verification_dt``,
  ``truth_runs``), on a second, fine grid and on the robot's truth model
  (:mod:`sensitube.studies.plan_verification`): :class:`SpherePlanResult`, whose two
  plans are :class:`SpherePlan`.

The maths, the grids and the history are in ``docs/concepts.md`` and ``docs/robots.md``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np

from ..core.campaign import Perturbations, sample_deviations, simulate_batches
from ..core.trajectory import Trajectory, output_sensitivity
from ..core.uncertainty import Uncertainty
from ..planning.problem import Plan, RobustTrajectoryProblem
from ..planning.worst_case import adversarial_check
from .execution import ExecutionOptions, check_robot_argument, execution_options
from .input_limits import input_limit_report
from .plan_config import CHECKS_OFF, PlanConfig, PlanSetting, RobotPlanConfig
from .plan_failures import api_warnings_silenced, check_endpoints, failed_plans
from .plan_problem import (Obstacle, PlanEvaluation, PlanningProblem, count_violations,
                           default_robot, evaluate_plan, perturbed_distances, plan_cost,
                           plans_by_set, problem_from, running_cost, steps_of,
                           trajectory_problem, uncertainty_from)
from .plan_verification import (closest_approach, fine_grid_check, flown_clearance, run_counts,
                                truth_perturbations)

__all__ = ["PlanResult", "SpherePlan", "SpherePlanResult", "benchmark_solve", "plan_robot",
           "plan_config_for", "plan_views", "run_plan", "uses_energy_study"]

_STRAIGHT_LINE = "straight line (free = 0)"


def uses_energy_study(robot) -> bool:
    """Whether ``robot``'s plan study is the energy study of a :class:`PlanConfig` (its
    plan cost is the propeller power), else that of a :class:`RobotPlanConfig`."""
    return plan_cost(robot) == "propeller_power"


def _solver_options(config) -> dict:
    return {"tol": config.solver.tol, "max_iter": config.solver.max_iter}


def _truth_model(robot):
    """The truth model of ``robot`` (:func:`sensitube.robots.truths.truth_model`), or
    ``None`` when it has none or it is not installed."""
    try:
        from ..robots.truths import truth_model

        return truth_model(robot)
    except (ImportError, ValueError):
        return None


def _study_systems(config: PlanConfig, robot):
    """``(robot, system, truth, truth_system)`` of a :class:`PlanConfig`: ``robot`` with
    the controller of its ``[controller]`` table, in the nominal closed loop with
    W_residual (the planner, the evaluation and the Monte Carlo runs) and in the truth
    model (``None`` when the robot has none)."""
    robot = config.controller.apply_to(robot)
    system = robot.make_system(residual=True)
    truth = _truth_model(robot)
    return robot, system, truth, None if truth is None else truth.closed_loop(robot)


def _hover_power(robot, system) -> float:
    """The running cost (W) of the robot at rest, level, at the nominal parameters: the
    cost of hovering, by which the summary's ``objective`` divides the energy."""
    pose = np.zeros(robot.pose_size)
    p = robot.nominal_parameters(residual=True)
    rest = system.simulate(robot.initial_state(pose), p, robot.reference(pose, pose, 1.0),
                           0.01, 1)
    q, u, w = ca.SX.sym("q", system.n_q), ca.SX.sym("u", system.n_u), ca.SX.sym("p", system.n_p)
    power = ca.Function("power", [q, u, w], [running_cost(system, robot)(q, u, w)])
    return float(power(rest.q[0], rest.u[0], p))


def _plan_summary(name: str, plan: Plan, evaluation: PlanEvaluation,
                  planner: RobustTrajectoryProblem, initial_guess: str, robot,
                  hover_power: float) -> dict:
    """A plan's entry of ``summary.json``: the solve, the evaluation on the verification
    grid, the input limits and the NLP's own distance margin (with the repair offsets)."""
    u_min, u_max = robot.input_bounds()
    trajectory = evaluation.trajectory
    rows = evaluation.distances.shape[1]
    c = plan.coefficients.reshape(-1)
    g = planner.constraint_function(plan.robust, offsets=True)(c, plan.tube_offsets.reshape(-1))
    distance_rows = np.array(g).reshape(planner.n_steps, -1)[:, :rows]
    return {
        "converged": plan.converged,
        "failed": not plan.converged,
        "status": plan.status,
        "setup_s": plan.setup_s,
        "solve_time_s": plan.solve_time_s,
        "iterations": plan.iterations,
        "initial_guess": initial_guess,
        "objective": plan.cost / (planner.reference.duration * hover_power),
        **evaluation.summary,
        **input_limit_report(f"plan {name}", trajectory.t, trajectory.u, u_min, u_max,
                             tube=evaluation.input_tubes),
        "min_margin_nlp_m": float(distance_rows.min()),
        "fine_grid_repair_rounds": plan.repair_rounds,
        "offset_change": plan.offset_change, "offsets_converged": plan.offsets_converged,
        "max_fine_grid_offset_m": float(plan.tube_offsets[:, :rows].max()),
        "free": plan.coefficients,
    }


def _say(message: str, quiet: bool) -> None:
    if not quiet:
        import sys

        print(f"plan: {message}", file=sys.stderr, flush=True)


def _headline(summary: dict) -> list[tuple[str, str]]:
    """``(plan, result)`` per plan of a plan summary: clearance, tube, violations."""
    rows = []
    for name in ("robust", "nominal"):
        entry = summary[name]
        truth = entry.get("mc_truth")
        rows.append((name, f"clearance {100 * entry['clearance_m']:.2f} cm (tube "
                           f"{100 * entry['tube_radius_at_closest_m']:.2f} cm), violations "
                           f"{entry['mc']['violations']}/{entry['mc']['samples']}"
                           + (f" (truth {truth['violations']}/{truth['samples']})"
                              if truth else "")))
    return rows


# --------------------------------------------------------------------------- energy study
@dataclass(frozen=True)
class PlanResult:
    """The outcome of :func:`run_plan` for a :class:`PlanConfig`, with what its figures draw.

    ``plans`` and ``evaluations`` hold the ``"robust"`` and ``"nominal"``
    :class:`~sensitube.Plan` and its :class:`PlanEvaluation` on the verification grid;
    ``straight_line`` the evaluation of the minimum-jerk straight line (free = 0);
    ``distances[name][simulator]`` the body-point distances ``(B, N+1, k)`` of the
    perturbed runs flown with each plan (``"mc"``: the nominal simulator, ``"mc_truth"``:
    the truth model, when the robot has one, whose module ``truth_model`` names); ``views`` the 3-D view of each plan
    (:func:`plan_views`). ``entries`` are the plans' keys of ``summary.json``,
    ``uncertainty_summary`` its ``uncertainty`` (the bounds and where W_residual's come
    from), ``kept_columns`` the uncertain quantities the planner propagates, ``by_set``
    the result of :func:`~sensitube.studies.plan_problem.plans_by_set` (``None`` when not
    run). :meth:`summary` is ``summary.json``."""

    config: PlanConfig
    problem: PlanningProblem
    plans: dict
    evaluations: dict
    straight_line: PlanEvaluation
    distances: dict
    views: dict
    entries: dict
    uncertainty_summary: dict
    kept_columns: tuple
    gains: object
    truth_model: str | None
    by_set: dict | None
    timing_s: dict

    def summary(self) -> dict:
        """The content of ``summary.json``: each plan's entry with its Monte Carlo counts,
        the problem, the uncertainty, the controller, the input limits and
        :func:`~sensitube.report.output.run_metadata` (the configuration as a mapping)."""
        from ..report.output import run_metadata, to_jsonable

        problem, config = self.problem, self.config
        summary = {name: dict(entry) for name, entry in self.entries.items()}
        summary["problem"] = {
            "start": problem.start, "goal": problem.goal, "duration_s": problem.duration,
            "dt_s": problem.dt, "sensitivity_dt_s": problem.sensitivity_dt,
            "verification_dt_s": config.verification_dt,
            "obstacle": {"centre": problem.obstacle.centre, "radius_m": problem.obstacle.radius},
            "propeller_radius_m": problem.propeller_radius,
            "safe_distance_m": problem.safe_distance,
            "hessian": "IPOPT limited-memory BFGS (history 30)",
            "kept_sensitivity_columns": list(self.kept_columns),
        }
        summary["tube_order"] = config.tube_order
        summary["failed_plans"] = [name for name, plan in self.plans.items()
                                   if not plan.converged]
        summary["uncertainty"] = self.uncertainty_summary
        summary["controller"] = {**config.controller.as_dict(), "gains": asdict(self.gains)}
        summary["input_limits"] = [float(b[0]) for b in problem.robot.input_bounds()]
        summary["truth_model"] = self.truth_model or "not installed: mc_truth not run"
        if self.by_set is not None:
            summary["by_set"] = self.by_set
        summary.update(run_metadata(config.as_dict(), config.seed, self.timing_s))
        return to_jsonable(summary)

    def headline_rows(self) -> list[tuple[str, str]]:
        """``(plan, result)`` for each plan: its clearance without tubes, the tube at the
        closest approach and the violations of its perturbed runs (and the truth's)."""
        return _headline(self.summary())


def _energy_study(config: PlanConfig, robot, out, execution: ExecutionOptions,
                  by_set) -> PlanResult:
    """:func:`run_plan` for a :class:`PlanConfig` (see :func:`run_plan`)."""
    from ..report.output import Stopwatch, staged_output, write_json
    from ..report.planning import plot_distances, plot_inputs, plot_paths
    from .progress import progress

    quiet, silent = execution.quiet, execution.silent
    config = execution.applied_to(config.checked())
    watch = Stopwatch()
    with watch("uncertainty"):
        uncertainty, uncertainty_info = uncertainty_from(config, robot)
    options = _solver_options(config)
    with watch("build"):
        robot, system, truth, truth_system = _study_systems(config, robot)
    problem = problem_from(config, robot)

    iterations = options["max_iter"]
    with watch("nominal_solve"):
        planner = trajectory_problem(problem, uncertainty, system, tube_order=config.tube_order)
        check_endpoints(planner, problem.reference())  # before IPOPT
        _say(f"nominal TO ({problem.n_steps} steps of {problem.dt} s)", quiet)
        with progress("plan: nominal TO, IPOPT iterations", iterations, silent,
                      at_most=True) as advance, api_warnings_silenced():
            nominal = planner.solve(robust=False, options=options, advance=advance)
    warm = config.solver.warm_start == "nominal"
    _say(f"robust TO (from the {'nominal plan' if warm else 'straight line'})", quiet)
    with watch("robust_solve"):
        with progress("plan: robust TO, IPOPT iterations", iterations, silent,
                      at_most=True) as advance, api_warnings_silenced():
            robust = planner.solve(robust=True, start=nominal if warm else None, options=options,
                                   advance=advance)
    guesses = {"robust": "nominal plan" if warm else _STRAIGHT_LINE, "nominal": _STRAIGHT_LINE}
    plans = {"robust": robust, "nominal": nominal}
    failed_plans(plans)  # one warning line per plan that did not converge

    dt = config.verification_dt
    with watch("evaluate"):
        evaluations = {name: evaluate_plan(problem, plan.reference, uncertainty, dt, system=system,
                                           tube_order=config.tube_order, adversarial=True)
                       for name, plan in plans.items()}
        straight = evaluate_plan(problem, problem.reference(), uncertainty, dt, system=system,
                                 tube_order=config.tube_order)
        views = plan_views(evaluations, uncertainty, config.tube_order, robot)

    rng = np.random.default_rng(config.seed)
    samples = config.samples
    d_p, d_q0 = sample_deviations(uncertainty, rng, samples)  # sample i: its own stream
    p = robot.nominal_parameters(residual=True)
    q0 = problem.initial_state
    runs = {"mc": (system, Perturbations.around(q0, p, d_q0, d_p))}
    if truth_system is not None:
        n_p = robot.nominal_parameters().size
        p_robot = p[:n_p]
        runs["mc_truth"] = (truth_system, Perturbations(
            truth.initial_state(robot, q0 + d_q0), p_robot + d_p[:, :n_p],
            np.broadcast_to(p_robot, (samples, n_p)).copy()))
    distances = {name: {} for name in plans}
    with progress("plan: Monte Carlo runs", samples * len(plans) * len(runs), silent) \
            as advance, watch("monte_carlo"):
        for name, plan in plans.items():
            for key, (plant, perturbations) in runs.items():
                distances[name][key] = perturbed_distances(
                    plant, perturbations, plan.reference, problem, dt,
                    scheduler=execution.scheduler, batch_size=config.batch_size,
                    advance=advance)

    hover = _hover_power(robot, system)
    entries = {}
    for name, plan in plans.items():
        entry = _plan_summary(name, plan, evaluations[name], planner, guesses[name], robot,
                              hover)
        for key in ("mc", "mc_truth"):
            entry[key] = (count_violations(distances[name][key], evaluations[name], problem)
                          if key in distances[name] else None)
        entries[name] = entry
    by_set_summary = None
    if by_set is None and config.by_set:
        by_set = plans_by_set
    if by_set is not None:
        with api_warnings_silenced():
            by_set_summary = by_set(config, problem, system, uncertainty, robust, runs["mc"][1],
                                    options=options, scheduler=execution.scheduler)
    result = PlanResult(
        config=config, problem=problem, plans=plans, evaluations=evaluations,
        straight_line=straight, distances=distances, views=views, entries=entries,
        uncertainty_summary=uncertainty_info,
        kept_columns=tuple(system.parameter_names[c] if c < system.n_p
                           else f"q0:{system.state_names[c - system.n_p]}"
                           for c in planner.columns),
        gains=robot.gains, by_set=by_set_summary,
        truth_model=None if truth is None else type(truth).__module__,
        timing_s=watch.times)

    if out is not None:
        with staged_output(out) as folder:
            with watch("figures"):
                plot_distances(problem, evaluations, distances, entries, folder / "distances.png")
                plot_paths(problem, evaluations, folder / "paths.png", straight_line=straight)
                plot_inputs(problem, evaluations, folder / "inputs.png")
            write_json(folder / "summary.json", result.summary())
    return result


def plan_views(evaluations: dict, uncertainty: Uncertainty, tube_order: int = 1,
               robot=None) -> dict:
    """Per plan (``"robust plan"``, ``"nominal plan"``): the position's path, its per-axis
    tube (the robust plan's, of ``tube_order`` but at most 2: its evaluation's trajectory
    must have the second-order sensitivities; the third-order term of ``tube_order=3``
    is in the distances' tubes, not drawn here) and the body points along its evaluation
    on the verification grid (the 3-D view of the demo report); ``robot`` the flying robot
    (default: the registry's default robot), whose position is three state rows."""
    robot = default_robot() if robot is None else robot
    rows = robot.position_rows
    views = {}
    for name in ("robust", "nominal"):
        trajectory = evaluations[name].trajectory
        q = trajectory.q
        views[f"{name} plan"] = {
            "position": q[:, rows],
            "tube": (uncertainty.state_tubes(trajectory, order=min(tube_order, 2))[:, rows]
                     if name == "robust" else None),
            "propellers": np.stack([robot.body_points(state) for state in q]),
        }
    return views


def benchmark_solve(scenario: PlanConfig, compile: bool | None = None) -> dict:
    """The robust problem of a :class:`PlanConfig` (``sensitube bench`` passes the
    defaults, ``PlanConfig()``), solved cold and warm.

    Cold: from the straight line, nothing built before (``setup_s``, ``solve_time_s``,
    ``converged``, ``iterations``, ``fine_grid_repair_rounds``). Warm: the nominal TO
    is solved, then the robust TO again from the nominal plan (its point and
    multipliers), with the solver already built (``warm_solve_time_s``,
    ``warm_iterations``, ``warm_converged``, ``nominal_solve_time_s``). Resolving the
    uncertainty set (identifying the residual-wrench bounds) happens before the clock
    starts and is reported as ``uncertainty_s``. ``compile`` as in
    :func:`trajectory_problem` (``False``: the CasADi graph, the baseline); ``setup_s``
    includes compiling the planner's kernels, or loading them from the cache.
    """
    began = time.perf_counter()
    robot = default_robot()
    uncertainty, _ = uncertainty_from(scenario, robot)
    uncertainty_s = time.perf_counter() - began
    robot, system, _, _ = _study_systems(scenario, robot)
    problem = problem_from(scenario, robot)
    options = _solver_options(scenario)
    planner = trajectory_problem(problem, uncertainty, system, compile=compile)
    cold = planner.solve(robust=True, options=options)
    nominal = planner.solve(robust=False, options=options)
    planner.solve(robust=True, start=nominal, options=options)  # builds the warm solver
    warm = planner.solve(robust=True, start=nominal, options=options)
    return {"setup_s": cold.setup_s, "solve_time_s": cold.solve_time_s,
            "converged": cold.converged, "iterations": cold.iterations,
            "fine_grid_repair_rounds": cold.repair_rounds, "cold_margin_m": cold.margin,
            "warm_solve_time_s": warm.solve_time_s, "warm_iterations": warm.iterations,
            "warm_converged": warm.converged, "warm_margin_m": warm.margin,
            "nominal_solve_time_s": nominal.solve_time_s,
            "kernels": planner.compiled_nlp(True) is not None, "cost_J": cold.cost,
            "warm_cost_J": warm.cost, "warm_coefficients": warm.coefficients.tolist(),
            "uncertainty_s": uncertainty_s, "dt": problem.dt, "n_steps": problem.n_steps}


# --------------------------------------------------------------------------- sphere study
@dataclass(frozen=True)
class SpherePlan:
    """A solved plan with its re-evaluation and its Monte Carlo check (:meth:`summary`);
    ``fine_grid`` and ``mc_truth`` the checks on the fine grid and the truth model
    (:mod:`sensitube.studies.plan_verification`), ``None`` when not run."""

    plan: object
    distances: np.ndarray       # (N+1, k) nominal body-point distances to the centre
    tubes: np.ndarray           # (N+1, k) their tubes (eq. 17)
    safe_distance: float
    runs_closest: np.ndarray    # (B, N+1) clearance of each perturbed run's closest point
    path: np.ndarray            # (N+1, 3) the nominal position (Robot.position)
    obstacle: np.ndarray        # (4,) centre (m) and radius (m)
    input_report: dict
    adversarial: dict | None = None
    fine_grid: dict | None = None
    mc_truth: dict | None = None

    @property
    def runs_clearance(self) -> np.ndarray:
        """The smallest clearance of each perturbed run ``(B,)`` (< 0: a violation)."""
        return self.runs_closest.min(axis=1)

    def summary(self) -> dict:
        """The keys of the energy study's plan entries that apply, and the solve's; with
        ``fine_grid`` and ``mc_truth`` only for the checks that were run."""
        plan = self.plan
        checks = {key: value for key, value in (("fine_grid", self.fine_grid),
                                                ("mc_truth", self.mc_truth))
                  if value is not None}
        return {
            "converged": bool(plan.converged), "failed": not plan.converged,
            "iterations": int(plan.iterations),
            "status": plan.status, "setup_s": float(plan.setup_s),
            "solve_time_s": float(plan.solve_time_s), "cost": float(plan.cost),
            **closest_approach(self.distances, self.tubes, plan.trajectory.t,
                               self.safe_distance),
            "margin": float(plan.margin), "binding_row": plan.binding[0],
            "coefficients": plan.coefficients.tolist(),
            **self.input_report,
            "mc": run_counts(self.runs_closest),
            "repair_rounds": int(plan.repair_rounds), "offset_change": float(plan.offset_change),
            "offsets_converged": bool(plan.offsets_converged), "adversarial": self.adversarial,
            **checks,
        }


def plan_robot(robot, setting: PlanSetting, *, samples: int, seed: int, tol: float = 1e-5,
               max_iter: int = 200, compile: bool | None = None, scheduler=None,
               batch_size: int = 250, tube_order: int = 1, verification_dt: float | None = None,
               truth=None) -> tuple[SpherePlan, SpherePlan, dict]:
    """Solve the nominal and the robust problem of ``setting`` for ``robot`` (tubes of
    ``tube_order``) and fly both ``samples`` times and at their adversarial worst cases;
    returns ``(nominal, robust, problem description)``.

    With ``verification_dt`` (s) each plan is also checked on that grid, and with
    ``truth`` (a :class:`~sensitube.robots.base.TruthPlant` of ``robot``) the same draws
    are flown on the truth model, on the ``verification_dt`` grid when given, else on
    ``setting.dt`` (:mod:`sensitube.studies.plan_verification`)."""
    system = robot.make_system(compile=compile)
    p = robot.nominal_parameters()
    uncertainty = robot.uncertainty(**setting.uncertainty)
    centre = np.asarray(setting.obstacle_centre, dtype=float)
    posed = PlanningProblem(start=setting.start, goal=setting.goal,
                            obstacle=Obstacle(centre, setting.obstacle_radius),
                            duration=setting.duration, dt=setting.dt,
                            propeller_radius=setting.body_radius, robot=robot)
    q0, n_steps, safe = posed.initial_state, posed.n_steps, posed.safe_distance
    reference = posed.reference()
    shape = dict(tube_order=tube_order, cost="pose_speed", epsilon_input=1e-6,
                 distance_scale=setting.obstacle_radius, distance_name="distance",
                 geometry_of_p=True)
    problem = trajectory_problem(posed, uncertainty, system, **shape)
    fine = None if verification_dt is None else \
        trajectory_problem(posed, uncertainty, system, dt=verification_dt, **shape)
    lower, upper = robot.input_bounds()
    options = {"tol": tol, "max_iter": max_iter}
    check_endpoints(problem, reference)  # before IPOPT
    with api_warnings_silenced():
        nominal = problem.solve(robust=False, options=options)
        robust = problem.solve(robust=True, start=nominal, options=options)
    failed_plans({"robust": robust, "nominal": nominal}, prefix=f"plan {robot.name}")

    d_p, d_q0 = sample_deviations(uncertainty, np.random.default_rng(seed), samples)
    runs = Perturbations.around(q0, p, d_q0, d_p)
    batches = dict(scheduler=scheduler, batch_size=batch_size)
    if truth is not None:
        truth_system = truth.closed_loop(robot, compile=compile)
        truth_runs = truth_perturbations(truth, robot, runs)
        truth_dt = setting.dt if verification_dt is None else verification_dt
    results = []
    for name, plan in (("nominal", nominal), ("robust", robust)):
        q, _ = simulate_batches(system, runs, plan.reference, setting.dt, n_steps, **batches)
        closest = flown_clearance(robot, q, runs.p, centre, safe)
        report = input_limit_report(f"plan {robot.name} {name}", plan.trajectory.t,
                                    plan.trajectory.u, lower, upper, tube=plan.input_tubes)
        path = output_sensitivity(plan.trajectory, robot.position).y
        worst = adversarial_check(problem, plan.reference, evaluation={
            "margins": plan.margins, "trajectory": plan.trajectory})
        checks = {}
        if fine is not None:
            checks["fine_grid"] = fine_grid_check(fine, plan.reference, system, runs, robot,
                                                  centre, safe, **batches)
        if truth is not None:
            q_truth, _ = simulate_batches(truth_system, truth_runs, plan.reference, truth_dt,
                                          steps_of(setting.duration, truth_dt), **batches)
            checks["mc_truth"] = {"dt_s": truth_dt, **run_counts(flown_clearance(
                robot, truth.measured(q_truth), runs.p, centre, safe))}
        results.append(SpherePlan(plan, plan.outputs[0], plan.output_tubes[0], safe,
                                  closest, path, np.append(centre, setting.obstacle_radius),
                                  report, worst, **checks))
    description = {"start": list(setting.start), "goal": list(setting.goal),
                   "duration": setting.duration, "dt": setting.dt,
                   "obstacle": {"centre": centre.tolist(), "radius": setting.obstacle_radius},
                   "body_radius": setting.body_radius, "safe_distance_m": safe,
                   "body_points": int(results[0].distances.shape[1]),
                   "uncertainty": {**robot.uncertainty_preset, **setting.uncertainty},
                   "n_uncertain": int(np.count_nonzero(uncertainty.semi_axes))}
    return results[0], results[1], description


@dataclass(frozen=True)
class SpherePlanResult:
    """The outcome of :func:`run_plan` for a :class:`RobotPlanConfig`: the configuration
    (checked for the robot), the robot's name, the ``nominal`` and ``robust``
    :class:`SpherePlan` (each with its flown runs' clearances and the nominal path, what
    ``plan.png`` draws), the problem's description, the controller's gains, the input limits ``(lower, upper)`` in
    ``input_unit``, the wall-clock times and the module of the truth model the runs were
    also flown on (``None``: no truth runs). :meth:`summary` is ``summary.json``."""

    config: RobotPlanConfig
    robot: str
    nominal: SpherePlan
    robust: SpherePlan
    problem: dict
    gains: object
    input_limits: tuple[float, float]
    input_unit: str
    timing_s: dict
    truth_model: str | None = None

    def summary(self) -> dict:
        """The content of ``summary.json``: ``robot``, ``robust``, ``nominal``,
        ``problem``, ``controller``, the input limits, ``truth_model`` (with truth runs)
        and :func:`~sensitube.report.output.run_metadata`. The keys of the checks that
        are off (:data:`~sensitube.studies.plan_config.CHECKS_OFF`) are left out, the
        scenario's included, so a scenario without them has the summary it had before
        they existed."""
        from ..report.output import run_metadata, to_jsonable

        config = self.config
        scenario = {key: value for key, value in config.as_dict().items()
                    if key not in CHECKS_OFF or CHECKS_OFF[key] != value}
        truth = {} if self.truth_model is None else {"truth_model": self.truth_model}
        return to_jsonable({**truth,
            "robot": self.robot, "tube_order": config.tube_order,
            "failed_plans": [name for name, plan in (("robust", self.robust),
                                                     ("nominal", self.nominal))
                             if not plan.plan.converged],
            "robust": self.robust.summary(),
            "nominal": self.nominal.summary(), "problem": self.problem,
            "controller": {**config.controller.as_dict(), "gains": asdict(self.gains)},
            "input_limits": list(self.input_limits), "input_limits_unit": self.input_unit,
            **run_metadata(scenario, config.seed, self.timing_s)})

    def headline_rows(self) -> list[tuple[str, str]]:
        """``(plan, result)`` for each plan: its clearance without tubes, the tube at the
        closest approach and the violations of its perturbed runs."""
        return _headline(self.summary())


def _sphere_study(config: RobotPlanConfig, robot, out,
                  execution: ExecutionOptions) -> SpherePlanResult:
    """:func:`run_plan` for a :class:`RobotPlanConfig` (see :func:`run_plan`)."""
    from ..report.output import Stopwatch, staged_output, write_json
    from ..report.planning import plot_sphere_plan
    from ..robots.truths import truth_model

    config = execution.applied_to(config.checked(robot))
    robot = config.controller.apply_to(robot)
    truth = truth_model(robot) if config.truth_runs else None  # checked: it has one
    watch = Stopwatch()
    with watch("plan"):
        nominal, robust, description = plan_robot(
            robot, config.plan_setting(), samples=config.samples, seed=config.seed,
            tol=config.solver.tol, max_iter=config.solver.max_iter,
            compile=config.compile, scheduler=execution.scheduler,
            batch_size=config.batch_size, tube_order=config.tube_order,
            verification_dt=config.verification_dt, truth=truth)
    lower, upper = robot.input_bounds()
    result = SpherePlanResult(config=config, robot=robot.name, nominal=nominal, robust=robust,
                              problem=description, gains=robot.gains,
                              input_limits=(float(lower.min()), float(upper.max())),
                              input_unit=robot.input_unit, timing_s=watch.times,
                              truth_model=None if truth is None else type(truth).__module__)
    if out is not None:
        with staged_output(out) as folder:
            plot_sphere_plan(robot.name, nominal, robust, folder / "plan.png")
            write_json(folder / "summary.json", result.summary())
    return result


# --------------------------------------------------------------------------- the study
def plan_config_for(robot):
    """The configuration class of ``robot``'s plan study: :class:`PlanConfig` for the
    energy study (:func:`uses_energy_study`), else :class:`RobotPlanConfig`."""
    return PlanConfig if uses_energy_study(robot) else RobotPlanConfig


def run_plan(config: PlanConfig | RobotPlanConfig | None = None, robot=None, out=None, *,
             execution: ExecutionOptions | None = None, by_set=None, quiet: bool = False,
             scheduler: str | None = None) -> PlanResult | SpherePlanResult:
    """The plan study of Sect. VI for ``config`` on ``robot`` (a
    :class:`~sensitube.robots.base.Robot`; default: that of ``config.robot``, else the
    registry's default robot); ``config`` ``None``: the defaults of the robot's study
    (:func:`plan_config_for`). ``execution`` holds the run options
    (:class:`~sensitube.studies.execution.ExecutionOptions`); ``quiet=`` and
    ``scheduler=`` are still taken, with a :class:`DeprecationWarning`.

    For a :class:`PlanConfig` (the energy study):

    1. The nominal TO (Fig. 5b) from the straight line, then the robust TO (Fig. 5a)
       from the nominal plan or the straight line (``solver.warm_start``).
    2. Both plans on the verification grid (``verification_dt``): distances, tubes
       (eq. 17 on the full set, or of order ``tube_order``), margins, cost, the
       adversarial check; and the 3-D views (:func:`plan_views`).
    3. ``samples`` perturbations drawn once from the uncertainty set (seeded), flown with
       each plan on the nominal simulator and, when the robot has a truth model, on it
       (mass and initial position from the same draws; the truth's own unmodelled
       dynamics replace W_residual).
    4. With ``by_set`` (a function of the study's pieces, default
       :func:`~sensitube.studies.plan_problem.plans_by_set` when ``config.by_set``), its
       result under ``by_set``.
    5. With ``out`` (a folder), the figures and ``out/summary.json``
       (:meth:`PlanResult.summary`), written whole.

    For a :class:`RobotPlanConfig`: the configuration is checked for the robot (the
    fields left ``None`` take its setting), its controller is that of
    ``config.controller`` (the quadrotor's sampled-data INDI is propagated one step per
    sample period), both plans are solved, flown and checked by :func:`plan_robot`, and
    ``out`` gets ``summary.json`` and ``plan.png``.

    A start or goal inside the obstacle with its tube (at the straight line's nominal
    closed loop) is refused before IPOPT runs
    (:func:`~sensitube.studies.plan_failures.check_endpoints`); a plan IPOPT did not
    solve is said in one warning line, ``failed: true`` in its entry and listed in
    ``failed_plans``.
    """
    execution = execution_options(execution, "plan", quiet=quiet, scheduler=scheduler)
    check_robot_argument(robot, "plan")
    if robot is None:
        from ..robots import get_robot

        robot = get_robot(None if config is None else config.robot.as_dict())
    if config is None:
        config = plan_config_for(robot)()
    if isinstance(config, RobotPlanConfig):
        return _sphere_study(config, robot, out, execution)
    if not isinstance(config, PlanConfig):
        raise TypeError(f"config must be a PlanConfig or a RobotPlanConfig, got "
                        f"{type(config).__name__}")
    return _energy_study(config, robot, out, execution, by_set)
